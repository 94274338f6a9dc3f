"""Estimators by name. The harness builds every estimator through ``make_estimator``.

Entries are import paths so that an estimator's heavy dependencies (gtsam) load only when used.
"""

from __future__ import annotations

import importlib

import numpy as np

from .base import Estimator
from .params import SlamParams

ESTIMATORS: dict[str, str] = {
    "deadreckoning": "estimators.deadreckoning:DeadReckoning",
    "fastslam": "fastslam.estimator:FastSLAM",
    "fastslam2": "fastslam.fastslam2:FastSLAM2",
    "ekf": "estimators.ekf_slam:EKFSLAM",
    "gtsam": "estimators.gtsam_smoother:GtsamSmoother",
}


def estimator_class(name: str) -> type[Estimator]:
    if name not in ESTIMATORS:
        raise KeyError(f"unknown estimator {name!r}; known: {', '.join(ESTIMATORS)}")
    module, cls = ESTIMATORS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make_estimator(name: str, params: SlamParams, rng: np.random.Generator) -> Estimator:
    """A fresh estimator of the given name with the given parameters and random generator."""
    return estimator_class(name)(params, rng)
