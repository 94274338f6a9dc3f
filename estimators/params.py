"""One parameter object for every estimator, built from a log's constants plus overrides."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from .models import MotionModel, RangeBearingSensor

# The lecture's minimum correspondence likelihood (IKG Lego log; range sigma 200 mm, bearing sigma
# 15 deg). It is the density of N(0, Q) at a squared Mahalanobis distance of 2.2, i.e. on the 67 %
# contour: it rejects a third of the true matches when the noise model is accurate, and works on the
# Lego log because the real noise there is far below the assumed one.
LECTURE_MIN_LIKELIHOOD = 0.001
DEFAULT_GATE_PROBABILITY = 0.99


def equivalent_min_likelihood(sensor: RangeBearingSensor,
                              probability: float = DEFAULT_GATE_PROBABILITY) -> float:
    """The minimum correspondence likelihood for logs that bring none: the density of N(0, Q) on
    its ``probability`` contour. For 2 degrees of freedom exp(-d^2 / 2) = 1 - p on that contour,
    so the threshold is (1 - p) / (2 pi sigma_r sigma_b), in 1 / (length unit * rad) whatever the
    unit; with p = 0.99 a measurement is taken as a new landmark only where the chi-square gate of
    the same probability would reject it (for S = Q)."""
    return (1.0 - probability) / (2.0 * math.pi * sensor.sigma_range * sensor.sigma_bearing)


@dataclass(frozen=True)
class SlamParams:
    """Everything an estimator is configured with. Built once (``from_log``), never mutated.

    motion, sensor: the shared models with the noise constants the estimator assumes.
    start_pose (3,), start_cov (3, 3): the prior on the first pose (robot centre).
    association: "likelihood" (maximum likelihood above ``min_likelihood``) or "mahalanobis"
        (nearest landmark in Mahalanobis distance inside the chi-square gate ``gate_probability``).
    min_likelihood: minimum correspondence likelihood (density, in 1 / (length unit * rad)).
    existence_counters: prune landmarks whose existence counter falls below 0.
    particles, resampling, resample_threshold: FastSLAM's particle set (threshold on N_eff / N;
        1.0 means resample every step).
    robust_kernel: Huber threshold (in sigmas) for GTSAM's observation factors, None for none.
    options: estimator-specific extras, by key.
    """

    motion: MotionModel
    sensor: RangeBearingSensor
    start_pose: np.ndarray
    start_cov: np.ndarray
    association: str = "likelihood"
    min_likelihood: float = LECTURE_MIN_LIKELIHOOD
    gate_probability: float = DEFAULT_GATE_PROBABILITY
    existence_counters: bool = True
    particles: int = 25
    resampling: str = "systematic"
    resample_threshold: float = 1.0
    robust_kernel: float | None = None
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_log(cls, log: Any, **overrides: Any) -> SlamParams:
        """Parameters from a :class:`comparisons.logs.Log`'s constants, then ``overrides``."""
        start_pose = log.start_pose if log.start_pose is not None else np.zeros(3)
        start_cov = log.start_cov if log.start_cov is not None else np.diag([1e-9, 1e-9, 1e-12])
        min_lik = log.min_likelihood
        if min_lik is None:
            min_lik = equivalent_min_likelihood(log.sensor)
        base = cls(motion=log.motion, sensor=log.sensor,
                   start_pose=np.asarray(start_pose, dtype=float),
                   start_cov=np.asarray(start_cov, dtype=float), min_likelihood=min_lik)
        return base.replace(**overrides)

    def replace(self, **overrides: Any) -> SlamParams:
        known = {f.name for f in fields(self)}
        unknown = set(overrides) - known
        if unknown:
            raise KeyError(f"unknown estimator parameter(s): {sorted(unknown)}")
        return replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """A plain view (models as their dicts, arrays as lists) for the effective configuration
        written with results; the result writer converts whatever ``options`` hold."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if hasattr(v, "to_dict"):
                v = v.to_dict()
            elif isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, dict):
                v = dict(v)
            out[f.name] = v
        return out

