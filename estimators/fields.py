"""Constrained value types shared by every schema (estimator parameters, sensor and motion
constants, run and sweep configurations, scenarios, the native manifest).

Each alias carries its allowed range, so a field declared with it documents and checks itself.
Non-finite numbers (NaN, inf) are refused everywhere unless a type says otherwise; integers are
accepted where a float is expected (TOML writes ``200`` for ``200.0``); booleans are never
numbers.
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import AfterValidator, BeforeValidator, ConfigDict, Field

# Every schema of the project: unknown keys are errors, values are not silently converted
# between kinds (a string is not a number), a validated object never changes.
STRICT = ConfigDict(extra="forbid", frozen=True, strict=False, allow_inf_nan=False,
                    arbitrary_types_allowed=True, validate_default=True)

# Standard deviations and similar scales, in the unit of the quantity they describe: outside
# [1e-9, 1e9] of the unit a value is a typo or an overflow waiting to happen, not a noise level.
SIGMA_MIN, SIGMA_MAX = 1e-9, 1e9


def _not_bool(value: object) -> object:
    if isinstance(value, bool):
        raise ValueError("expected a number, got a boolean")
    return value


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"must be finite, got {value}")
    return value


Number = Annotated[float, BeforeValidator(_not_bool), AfterValidator(_finite)]
"""Any finite number."""
Positive = Annotated[float, BeforeValidator(_not_bool), AfterValidator(_finite), Field(gt=0)]
"""A finite number > 0."""
NonNegative = Annotated[float, BeforeValidator(_not_bool), AfterValidator(_finite), Field(ge=0)]
"""A finite number >= 0."""
Sigma = Annotated[float, BeforeValidator(_not_bool), Field(ge=SIGMA_MIN, le=SIGMA_MAX)]
"""A standard deviation (or a scale like it) in [1e-9, 1e9] of its unit."""
OpenProbability = Annotated[float, BeforeValidator(_not_bool), Field(gt=0, lt=1)]
"""A probability strictly between 0 and 1 (a chi-square gate's)."""
Probability = Annotated[float, BeforeValidator(_not_bool), Field(ge=0, le=1)]
"""A probability in [0, 1]."""
Angle = Annotated[float, BeforeValidator(_not_bool), Field(ge=-math.pi, le=math.pi)]
"""An angle in radians within [-pi, pi]."""
Count = Annotated[int, BeforeValidator(_not_bool), Field(ge=1)]
"""A whole number >= 1."""
Seed = Annotated[int, BeforeValidator(_not_bool), Field(ge=0, lt=2**63)]
"""A seed of numpy's SeedSequence: a non-negative integer."""
