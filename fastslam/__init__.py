"""FastSLAM 1.0 with per-particle data association, vectorised over particles."""

from .estimator import FastSLAM
from .landmark_ekf import (
    correspondence_likelihood,
    correspondence_log_likelihood,
    expected_measurement,
    jacobian_and_measurement_covariance,
)

__all__ = [
    "FastSLAM",
    "correspondence_likelihood",
    "correspondence_log_likelihood",
    "expected_measurement",
    "jacobian_and_measurement_covariance",
]
