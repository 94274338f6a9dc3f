"""Estimators behind one interface, and the models they share."""

from .base import NO_LANDMARK, Estimate, Estimator, FinalEstimate, StepAssociations
from .params import (
    DeadReckoningParams,
    EKFParams,
    EstimatorParams,
    FastSLAM2Params,
    FastSLAMParams,
    GtsamParams,
    equivalent_min_likelihood,
)
from .registry import (
    ESTIMATORS,
    REGISTRY,
    estimator_class,
    is_stochastic,
    make_estimator,
    nis_includes_pose,
    params_class,
    uses_particles,
)

__all__ = [
    "ESTIMATORS",
    "NO_LANDMARK",
    "REGISTRY",
    "DeadReckoningParams",
    "EKFParams",
    "Estimate",
    "Estimator",
    "EstimatorParams",
    "FastSLAM2Params",
    "FastSLAMParams",
    "FinalEstimate",
    "GtsamParams",
    "StepAssociations",
    "equivalent_min_likelihood",
    "estimator_class",
    "is_stochastic",
    "make_estimator",
    "nis_includes_pose",
    "params_class",
    "uses_particles",
]
