"""FastSLAM 1.0 and 2.0 with per-particle data association, vectorised over particles."""

from .estimator import FastSLAM
from .fastslam2 import FastSLAM2
from .landmark_ekf import (
    correspondence_likelihood,
    correspondence_log_likelihood,
    expected_measurement,
    jacobian_and_measurement_covariance,
)

__all__ = [
    "FastSLAM",
    "FastSLAM2",
    "correspondence_likelihood",
    "correspondence_log_likelihood",
    "expected_measurement",
    "jacobian_and_measurement_covariance",
]
