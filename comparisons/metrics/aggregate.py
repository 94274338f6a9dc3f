"""Repeated runs: the mean of a metric over n runs with its 95 % t-interval.

For values x_1 .. x_n of one metric (one per run, e.g. per estimator seed on one log), with the
sample mean x_bar and the sample standard deviation s (ddof = 1)::

    x_bar +- t(0.975, n - 1) s / sqrt(n)

the two-sided 95 % confidence interval of the mean under a normal model of the runs (Student's t
quantile from ``scipy.stats.t``). n = 1 gives the value and no interval (null); values that are
None or not finite are left out of n.

:func:`aggregate_runs` applies this to the metrics dicts of the runs of one estimator: each
numeric key keeps its name and becomes the mean, ``<key>_ci95`` is its interval [lo, hi] (null
for n < 2), and ``per_seed`` lists the runs' own dicts. The keys are the same whatever n is, so a
deterministic estimator (one run) and a stochastic one (several) share one table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

CI_SUFFIX = "_ci95"
PER_SEED = "per_seed"
# The metrics of an estimator's uncalibrated twin, in its metrics beside per_seed
# (comparisons/harness.py, "Uncalibrated twins").
UNCALIBRATED = "uncalibrated"
CI_LEVEL = 0.95


@dataclass(frozen=True)
class Stat:
    """Mean of n values with the half-width of its t-interval (NaN for n < 2; mean NaN for 0)."""

    mean: float
    half_width: float
    n: int

    @property
    def interval(self) -> tuple[float, float] | None:
        """[lo, hi] of the interval, None where there is none (n < 2)."""
        if self.n < 2 or not math.isfinite(self.half_width):
            return None
        return (self.mean - self.half_width, self.mean + self.half_width)

    def text(self, digits: int = 3) -> str:
        if self.n == 0:
            return "–"
        if not math.isfinite(self.half_width):
            return f"{self.mean:.{digits}g}"
        return f"{self.mean:.{digits}g} ± {self.half_width:.2g}"


def mean_ci(values: Sequence[float | None], level: float = CI_LEVEL) -> Stat:
    """The mean of the finite values and the half-width t(0.5 + level / 2, n - 1) s / sqrt(n)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    n = len(v)
    if n == 0:
        return Stat(math.nan, math.nan, 0)
    if n == 1:
        return Stat(float(v[0]), math.nan, 1)
    sem = float(v.std(ddof=1)) / math.sqrt(n)
    return Stat(float(v.mean()), float(stats.t.ppf(0.5 + level / 2, n - 1)) * sem, n)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _status(runs: Sequence[dict[str, Any]]) -> str:
    bad = [r.get("status") for r in runs if r.get("status", "ok") != "ok"]
    if not bad:
        return "ok"
    if len(runs) == 1:
        return str(bad[0])
    return f"failed in {len(bad)} of {len(runs)} runs: {bad[0]}"


def aggregate_runs(runs: Sequence[dict[str, Any]], level: float = CI_LEVEL) -> dict[str, Any]:
    """One metrics dict from the metrics dicts of n >= 1 runs (see the module docstring).

    A numeric key (int, float or None in every run; None where a run has it undefined) becomes
    the mean of its defined values (None when no run defines it) and gets ``<key>_ci95``:
    [lo, hi], or None for fewer than two defined values. ``status`` is "ok" when every run is,
    else "failed in k of n runs: " and the first failure. Other keys keep the first run's value.
    ``per_seed``: the runs' dicts, in run order.
    """
    if not runs:
        raise ValueError("aggregate_runs needs at least one run")
    keys: list[str] = []
    for r in runs:
        keys.extend(k for k in r if k not in keys)
    out: dict[str, Any] = {}
    for key in keys:
        if key == PER_SEED or key.endswith(CI_SUFFIX):
            continue
        values = [r.get(key) for r in runs]
        if key == "status":
            out[key] = _status(runs)
        elif all(v is None or _is_number(v) for v in values):
            s = mean_ci([float(v) for v in values if v is not None], level)
            out[key] = None if s.n == 0 else s.mean
            out[key + CI_SUFFIX] = None if s.interval is None else list(s.interval)
        else:
            out[key] = values[0]
    out[PER_SEED] = [dict(r) for r in runs]
    return out
