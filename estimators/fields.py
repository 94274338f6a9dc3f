"""Constrained value types shared by every schema (estimator parameters, sensor and motion
constants, run and sweep configurations, scenarios, the native manifest).

Each alias carries its allowed range, so a field declared with it documents and checks itself.
Non-finite numbers (NaN, inf) are refused everywhere unless a type says otherwise; integers are
accepted where a float is expected (TOML writes ``200`` for ``200.0``); booleans and strings are
never numbers, and a float is never an integer.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, BeforeValidator, ConfigDict, Field, PlainValidator, Strict
from pydantic_core import PydanticCustomError, PydanticKnownError

# Every schema of the project: unknown keys are errors, values are not silently converted
# between kinds (a string is not a number), a validated object never changes.
STRICT = ConfigDict(extra="forbid", frozen=True, strict=False, allow_inf_nan=False,
                    arbitrary_types_allowed=True, validate_default=True)
# The same for a pydantic dataclass (frozen is the decorator's argument there).
STRICT_DATACLASS = ConfigDict(extra="forbid", strict=False, allow_inf_nan=False,
                              arbitrary_types_allowed=True, validate_default=True)

# Standard deviations and similar scales, in the unit of the quantity they describe: outside
# [1e-9, 1e9] of the unit a value is a typo or an overflow waiting to happen, not a noise level.
SIGMA_MIN, SIGMA_MAX = 1e-9, 1e9
# Lengths and coordinates (in the log's unit) and controls: beyond 1e9 of the unit (a million km
# in metres) a value is a unit mix-up or garbage, and squaring it approaches float overflow.
MAGNITUDE_MAX = 1e9

# The error type that carries the key of a problem found by a validator of the enclosing object
# (for example ``fov_min`` when the field of view's edges are swapped);
# ``comparisons.schema`` appends ``at`` to the error's location.
AT_KEY = "at_key"


# Pydantic's error types for a key the schema does not know (models, dataclasses).
UNKNOWN_KEY = ("extra_forbidden", "unexpected_keyword_argument")


def _plain(value: Any) -> str:
    if isinstance(value, float):
        return repr(float(value))
    if isinstance(value, dict):
        return "a table"
    return repr(value)


def _bound(value: Any) -> str:
    """A bound as written in a message: 1e+09 rather than 1000000000.0, pi in full."""
    if isinstance(value, float) and value and not 1e-4 <= abs(value) < 1e6:
        return f"{value:g}"
    return repr(value)


def describe(error: dict[str, Any]) -> str:
    """A short sentence for one of pydantic's error entries."""
    kind, ctx, value = error["type"], error.get("ctx") or {}, error.get("input")
    got = f", got {_plain(value)}"
    bounds = {"greater_than": ("> ", "gt"), "greater_than_equal": (">= ", "ge"),
              "less_than": ("< ", "lt"), "less_than_equal": ("<= ", "le")}
    if kind in bounds:
        word, key = bounds[kind]
        return f"must be {word}{_bound(ctx[key])}{got}"
    if kind == AT_KEY:
        return str(ctx["reason"])
    if kind in UNKNOWN_KEY:
        return "unknown key"
    if kind in ("missing", "missing_argument"):
        return "required key is missing"
    if kind == "string_too_short":
        return f"must be a non-empty string{got}"
    if kind == "too_short":
        return f"must have at least {ctx.get('min_length')} item(s){got}"
    if kind == "too_long":
        return f"must have at most {ctx.get('max_length')} item(s){got}"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')}{got}"
    if kind in ("float_type", "float_parsing", "int_type", "int_parsing", "int_from_float"):
        what = "an integer" if kind.startswith("int") else "a number"
        return f"expected {what}{got}"
    if kind in ("bool_type", "bool_parsing"):
        return f"expected true or false{got}"
    if kind in ("string_type",):
        return f"expected a string{got}"
    if kind in ("dict_type", "model_type", "model_attributes_type", "dataclass_type",
                "dataclass_args_type"):
        return f"must be a table{got}"
    if kind in ("list_type", "tuple_type"):
        return f"must be a list{got}"
    if kind == "finite_number":
        return f"must be finite{got}"
    message = str(error.get("msg", kind))
    for prefix in ("Value error, ", "Assertion failed, "):
        if message.startswith(prefix):
            message = message[len(prefix):]
    return message


def error_at(key: str | Sequence[str | int], message: str) -> PydanticCustomError:
    """A validation error of the object being validated, located at its field ``key``."""
    at = (key,) if isinstance(key, str) else tuple(key)
    return PydanticCustomError(AT_KEY, "{reason}", {"reason": message, "at": at})


def _number(value: object) -> object:
    if isinstance(value, bool):
        raise ValueError("expected a number, got a boolean")
    if isinstance(value, str | bytes):
        raise PydanticKnownError("float_type")
    return value


def _integer(value: object) -> object:
    if isinstance(value, bool | float | str | bytes | np.floating):
        raise PydanticKnownError("int_type")
    return value


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"must be finite, got {value}")
    return value


def _not_nan(value: float) -> float:
    if math.isnan(value):
        raise ValueError("must be a number, got nan")
    return value


Number = Annotated[float, BeforeValidator(_number), AfterValidator(_finite)]
"""Any finite number."""
Positive = Annotated[float, BeforeValidator(_number), AfterValidator(_finite), Field(gt=0)]
"""A finite number > 0."""
NonNegative = Annotated[float, BeforeValidator(_number), AfterValidator(_finite), Field(ge=0)]
"""A finite number >= 0."""
Magnitude = Annotated[float, BeforeValidator(_number), AfterValidator(_finite),
                      Field(ge=-MAGNITUDE_MAX, le=MAGNITUDE_MAX)]
"""A length, coordinate or control value: finite, |value| <= 1e9 of its unit."""
Length = Annotated[float, BeforeValidator(_number), AfterValidator(_finite),
                   Field(gt=0, le=MAGNITUDE_MAX)]
"""A length > 0 and <= 1e9 of its unit."""
MaxRange = Annotated[float, Field(gt=0, allow_inf_nan=True), BeforeValidator(_number),
                     AfterValidator(_not_nan)]
"""A largest range: > 0, inf for none."""
Sigma = Annotated[float, BeforeValidator(_number), Field(ge=SIGMA_MIN, le=SIGMA_MAX)]
"""A standard deviation (or a scale like it) in [1e-9, 1e9] of its unit."""
OpenProbability = Annotated[float, BeforeValidator(_number), Field(gt=0, lt=1)]
"""A probability strictly between 0 and 1 (a chi-square gate's)."""
Probability = Annotated[float, BeforeValidator(_number), Field(ge=0, le=1)]
"""A probability in [0, 1]."""
Angle = Annotated[float, BeforeValidator(_number), Field(ge=-math.pi, le=math.pi)]
"""An angle in radians within [-pi, pi]."""
Count = Annotated[int, BeforeValidator(_integer), Field(ge=1)]
"""A whole number >= 1."""
NonNegativeInt = Annotated[int, BeforeValidator(_integer), Field(ge=0)]
"""A whole number >= 0."""
Integer = Annotated[int, BeforeValidator(_integer)]
"""Any whole number."""
Seed = Annotated[int, BeforeValidator(_integer), Field(ge=0, lt=2**63)]
"""A seed of numpy's SeedSequence: a non-negative integer."""
Flag = Annotated[bool, Strict()]
"""true or false (not 1 or "yes")."""
Name = Annotated[str, Field(min_length=1)]
"""A non-empty text."""


def dataclass_keywords(cls: type) -> type:
    """Make a pydantic dataclass refuse unknown keyword arguments with a TypeError, as a
    standard dataclass does (``dataclasses.replace`` with a wrong name, callers that catch it);
    values are still validated by pydantic. Apply it above ``@pydantic.dataclasses.dataclass``."""
    init = cls.__init__
    names = {f.name for f in dataclasses.fields(cls)}

    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        for key in kwargs:
            if key not in names:
                raise TypeError(f"{cls.__name__}() got an unexpected keyword argument {key!r}")
        init(self, *args, **kwargs)

    cls.__init__ = __init__  # type: ignore[misc]
    return cls


def ordered(low_key: str, low: float, high_key: str, high: float) -> None:
    """The rule ``low < high`` of two fields of one object, as an error at ``low_key``."""
    if not low < high:
        raise error_at(low_key, f"need {low_key} < {high_key}, got {low!r} and {high!r}")


def _array(shape: tuple[int | None, ...], min_rows: int) -> Any:
    text = " x ".join("n" if n is None else str(n) for n in shape)

    def validate(value: Any) -> np.ndarray:
        def numeric(v: Any) -> bool:
            if isinstance(v, list | tuple):
                return all(numeric(x) for x in v)
            return isinstance(v, int | float | np.integer | np.floating) and not isinstance(
                v, bool | np.bool_)

        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "iuf":
                raise ValueError(f"must be an array of numbers of shape ({text})")
        elif not isinstance(value, list | tuple) or not numeric(value):
            raise ValueError(f"must be a list of numbers of shape ({text}), got {value!r}")
        try:
            arr = np.array(value, dtype=float)
        except ValueError:
            raise ValueError(f"rows must all have the same length (shape {text})") from None
        if arr.ndim != len(shape) or any(n is not None and n != m
                                         for n, m in zip(shape, arr.shape, strict=True)):
            if len(shape) == 1 and shape[0] is not None:
                raise ValueError(f"must be a list of {shape[0]} numbers, got {value!r}")
            if shape == (None, 2):
                raise ValueError("must be a list of [x, y] pairs")
            raise ValueError(f"must have shape ({text}), got {arr.shape}")
        if len(arr) < min_rows:
            raise ValueError(f"must have at least {min_rows} row(s)")
        if not np.all(np.isfinite(arr)):
            raise ValueError("values must be finite")
        if np.any(np.abs(arr) > MAGNITUDE_MAX):
            raise ValueError(f"values must be within +-{MAGNITUDE_MAX:g}")
        return arr

    return Annotated[np.ndarray, PlainValidator(validate)]


def FloatArray(*shape: int | None, min_rows: int = 0) -> Any:
    """A float array of ``shape`` (None: any length) from nested lists, finite, |x| <= 1e9."""
    return _array(tuple(shape), min_rows)
