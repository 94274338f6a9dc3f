"""The shared models: one motion model family, one measurement model, one sensor description."""

from .angles import circular_mean, wrap_angle
from .measurement import (
    expected_measurement,
    gaussian_likelihood,
    gaussian_log_likelihood,
    inverse_jacobian_measurement,
    inverse_jacobian_pose,
    inverse_measurement,
    jacobian_landmark,
    jacobian_pose,
    mahalanobis_squared,
    measurement_residual,
    measurement_with_jacobians,
    sensor_position,
)
from .motion import (
    DifferentialDrive,
    MotionModel,
    OdometryIncrement,
    motion_model_from_dict,
)
from .sensor import RangeBearingSensor

__all__ = [
    "DifferentialDrive",
    "MotionModel",
    "OdometryIncrement",
    "RangeBearingSensor",
    "circular_mean",
    "expected_measurement",
    "gaussian_likelihood",
    "gaussian_log_likelihood",
    "inverse_jacobian_measurement",
    "inverse_jacobian_pose",
    "inverse_measurement",
    "jacobian_landmark",
    "jacobian_pose",
    "mahalanobis_squared",
    "measurement_residual",
    "measurement_with_jacobians",
    "motion_model_from_dict",
    "sensor_position",
    "wrap_angle",
]
