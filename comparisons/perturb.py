"""Perturbations of any log: more measurement noise, missed detections and clutter.

``perturb(log, rng, clutter_rate, detection_probability, noise_scale)`` returns a new log; the
three mechanisms are applied in this order, with all randomness from ``rng``:

1. noise scale k >= 1: every observation gets extra Gaussian noise with standard deviations
   sqrt(k^2 - 1) * (sigma_range, sigma_bearing) of the log's sensor, so that where the log's noise
   has the sensor's sigmas, the total has k times them (variances add: 1 + (k^2 - 1) = k^2).
   Bearings are wrapped; a range pushed below 0 is discarded (a sensor reports none) and counted.
   The log's sensor constants are *not* changed: the estimators keep assuming the original
   sigmas, so k > 1 tests how they cope with noise larger than they assume.
2. detection probability p: every observation (already there, including a log's own clutter) is
   kept with probability p.
3. clutter rate lambda: each step gets Poisson(lambda) false detections, uniform in measurement
   space: bearing ~ U[fov_min, fov_max] of the sensor, range ~ U[r_lo, r_hi] where (r_lo, r_hi)
   is ``range_limits`` if given, else from the smallest observed range to the sensor's
   max_range (or, when that is infinite, the largest observed range). They are inserted at
   random places among the step's observations. Where the log has ground-truth associations
   they are marked CLUTTER; a log without them (Lego) stays without.

What was done is recorded in ``log.info["perturbations"]`` (a list, one entry per call). The
settings' allowed values are :class:`PerturbSettings`, shared by the run configuration and sweeps.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, Field

from comparisons.errors import ConfigError
from comparisons.logs.log import CLUTTER, Log
from comparisons.schema import check
from estimators.fields import STRICT, NonNegative, Number, Probability
from estimators.models import wrap_angle

SOURCE = "perturbation"
# Above 1e4 false detections per step a run measures the association's cost, not its robustness;
# above a noise factor of 1e6 the measurements carry no information.
CLUTTER_RATE_MAX = 1e4
NOISE_SCALE_MAX = 1e6


class PerturbSettings(BaseModel):
    """The three perturbations (module docstring), as ``[perturb]`` of a run configuration and
    the perturbation keys of a sweep grid give them.

    clutter_rate: mean false detections per step, in [0, 1e4].
    detection_probability: chance that each observation is kept, in [0, 1].
    noise_scale: factor k on the measurement noise, in [1, 1e6] (noise can only be added).
    """

    model_config = STRICT
    clutter_rate: Annotated[NonNegative, Field(le=CLUTTER_RATE_MAX)] = 0.0
    detection_probability: Probability = 1.0
    noise_scale: Annotated[Number, Field(ge=1.0, le=NOISE_SCALE_MAX)] = 1.0


PERTURB_KEYS = tuple(PerturbSettings.model_fields)


def changes_the_log(settings: PerturbSettings | dict[str, float]) -> bool:
    """Whether these perturbations change a log: any of them away from its default (no clutter,
    every detection kept, the log's own noise); the keys a dict leaves out take the default."""
    given = settings.model_dump() if isinstance(settings, PerturbSettings) else settings
    return any(float(given.get(k, f.default)) != f.default
               for k, f in PerturbSettings.model_fields.items())


def clutter_range_limits(log: Log, range_limits: tuple[float, float] | None = None
                         ) -> tuple[float, float]:
    """(r_lo, r_hi) of the clutter's uniform range distribution (see the module docstring)."""
    if range_limits is not None:
        lo, hi = float(range_limits[0]), float(range_limits[1])
    else:
        ranges = log.obs_z[:, 0]
        lo = float(ranges.min()) if len(ranges) else 0.0
        hi = log.sensor.max_range
        if not math.isfinite(hi):
            if not len(ranges):
                raise ConfigError(SOURCE, "range_limits", "the log has no observations and its "
                                  "sensor no max_range: give range_limits for the clutter")
            hi = float(ranges.max())
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
        raise ConfigError(SOURCE, "range_limits", f"need 0 <= low <= high, got ({lo}, {hi})")
    return lo, hi


def perturb(log: Log, rng: np.random.Generator, clutter_rate: float = 0.0,
            detection_probability: float = 1.0, noise_scale: float = 1.0, *,
            range_limits: tuple[float, float] | None = None) -> Log:
    """A copy of ``log`` with scaled noise, dropped detections and added clutter (module doc)."""
    settings = check(PerturbSettings, {"clutter_rate": clutter_rate,
                                       "detection_probability": detection_probability,
                                       "noise_scale": noise_scale}, SOURCE)
    if not changes_the_log(settings):
        return log
    clutter_rate, detection_probability = settings.clutter_rate, settings.detection_probability
    noise_scale = settings.noise_scale
    T = log.num_steps
    steps = log.obs_step
    z = log.obs_z.copy()
    ids = None if log.truth_ids is None else log.truth_ids.copy()
    record: dict[str, Any] = {"clutter_rate": float(clutter_rate),
                              "detection_probability": float(detection_probability),
                              "noise_scale": float(noise_scale)}

    keep = np.ones(len(z), dtype=bool)
    if noise_scale > 1:
        extra = math.sqrt(noise_scale**2 - 1.0)
        sigma = extra * np.array([log.sensor.sigma_range, log.sensor.sigma_bearing])
        z = z + rng.standard_normal(z.shape) * sigma
        z[:, 1] = wrap_angle(z[:, 1])
        keep &= z[:, 0] >= 0.0
        record["discarded_negative_ranges"] = int((~keep).sum())
    if detection_probability < 1:
        dropped = rng.random(len(z)) >= detection_probability
        record["dropped_detections"] = int((dropped & keep).sum())
        keep &= ~dropped
    steps, z = steps[keep], z[keep]
    ids = None if ids is None else ids[keep]

    if clutter_rate > 0:
        lo, hi = clutter_range_limits(log, range_limits)
        counts = rng.poisson(clutter_rate, T)
        C = int(counts.sum())
        cz = np.column_stack([rng.uniform(lo, hi, C),
                              rng.uniform(log.sensor.fov_min, log.sensor.fov_max, C)])
        c_steps = np.repeat(np.arange(T), counts)
        # Insert each false detection at a uniformly random place among its step's observations:
        # kept observations sit at keys 0.5, 1.5, ..., clutter at U(0, n_kept_of_step).
        kept_per_step = np.bincount(steps, minlength=T)
        first = np.concatenate([[0], np.cumsum(kept_per_step)[:-1]])
        key_obs = np.arange(len(steps)) - first[steps] + 0.5
        key_clutter = rng.random(C) * kept_per_step[c_steps]
        all_steps = np.concatenate([steps, c_steps])
        order = np.lexsort((np.concatenate([key_obs, key_clutter]), all_steps))
        steps = all_steps[order]
        z = np.concatenate([z, cz])[order]
        if ids is not None:
            ids = np.concatenate([ids, np.full(C, CLUTTER, dtype=ids.dtype)])[order]
        record["added_clutter"] = C
        record["clutter_range"] = [lo, hi]

    obs_start = np.concatenate([[0], np.cumsum(np.bincount(steps, minlength=T))]).astype(
        log.obs_start.dtype)
    history = [*log.info.get("perturbations", []), record]
    return log.with_observations(obs_start, z.reshape(-1, 2), ids, perturbations=history)
