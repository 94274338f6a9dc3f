"""Estimators behind one interface, and the models they share."""

from .base import NO_LANDMARK, Estimate, Estimator, FinalEstimate, StepAssociations
from .params import SlamParams, equivalent_min_likelihood
from .registry import ESTIMATORS, estimator_class, make_estimator

__all__ = [
    "ESTIMATORS",
    "NO_LANDMARK",
    "Estimate",
    "Estimator",
    "FinalEstimate",
    "SlamParams",
    "StepAssociations",
    "equivalent_min_likelihood",
    "estimator_class",
    "make_estimator",
]
