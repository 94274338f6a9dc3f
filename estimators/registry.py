"""Estimators by name: each name maps to its class and its own parameter type.

The harness builds every estimator through ``make_estimator`` and every parameter object through
``params_class(name)``; no other module names a concrete estimator. Entries are import paths so
that an estimator's heavy dependencies (gtsam) load only when it is used; the parameter types are
light and importable without them.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np

from .base import Estimator
from .params import (
    DeadReckoningParams,
    EKFParams,
    EstimatorParams,
    FastSLAM2Params,
    FastSLAMParams,
    GtsamParams,
)


@dataclass(frozen=True)
class Entry:
    """An estimator of the registry: where its class lives and the type of its parameters.

    stochastic: the estimator draws random numbers (its results depend on the generator it is
        given), so a comparison runs it with several seeds; a deterministic one runs once.
    nis_includes_pose: the NIS its ``correct`` returns has the pose uncertainty in the innovation
        covariance (S = H P H^T + Q over pose and landmark). FastSLAM's (1.0 and 2.0) is the best
        particle's, conditional on that particle's pose (S = H_m Sigma_m H_m^T + Q): another
        quantity.
    """

    path: str
    params: type[EstimatorParams]
    summary: str
    stochastic: bool = False
    nis_includes_pose: bool = True


# In comparison order: the floor first, then the particle filters, the filter, the smoother.
REGISTRY: dict[str, Entry] = {
    "deadreckoning": Entry("estimators.deadreckoning:DeadReckoning", DeadReckoningParams,
                           "odometry only, the floor"),
    "fastslam": Entry("fastslam.estimator:FastSLAM", FastSLAMParams,
                      "FastSLAM 1.0, per-particle association", stochastic=True,
                      nis_includes_pose=False),
    "fastslam2": Entry("fastslam.fastslam2:FastSLAM2", FastSLAM2Params,
                       "FastSLAM 2.0, the proposal uses the measurement", stochastic=True,
                       nis_includes_pose=False),
    "ekf": Entry("estimators.ekf_slam:EKFSLAM", EKFParams, "EKF-SLAM on filterpy"),
    "gtsam": Entry("estimators.gtsam_smoother:GtsamSmoother", GtsamParams,
                   "GTSAM smoother: iSAM2 online, batch at the end"),
}
# The names, in comparison order (the registry itself: ``name in ESTIMATORS`` and iteration).
ESTIMATORS = REGISTRY


def _entry(name: str) -> Entry:
    if name not in REGISTRY:
        raise KeyError(f"unknown estimator {name!r}; known: {', '.join(REGISTRY)}")
    return REGISTRY[name]


def estimator_class(name: str) -> type[Estimator]:
    module, cls = _entry(name).path.split(":")
    return getattr(importlib.import_module(module), cls)


def params_class(name: str) -> type[EstimatorParams]:
    """The parameter type of estimator ``name`` (its schema in configuration files)."""
    return _entry(name).params


def uses_particles(name: str) -> bool:
    """Whether the estimator draws particles (sweeps then run one line per particle count)."""
    return params_class(name).uses_particles()


def is_stochastic(name: str) -> bool:
    """Whether the estimator draws random numbers (a comparison then repeats it over seeds)."""
    return _entry(name).stochastic


def nis_includes_pose(name: str) -> bool:
    """Whether the estimator's NIS includes the pose uncertainty in S (see :class:`Entry`)."""
    return _entry(name).nis_includes_pose


def make_estimator(name: str, params: EstimatorParams, rng: np.random.Generator) -> Estimator:
    """A fresh estimator of the given name with its parameters and random generator."""
    expected = params_class(name)
    if not isinstance(params, expected):
        raise TypeError(f"estimator {name!r} takes {expected.__name__}, "
                        f"got {type(params).__name__}")
    return estimator_class(name).build(params, rng)
