"""Frames shared by the GTSAM smoother (``estimators/gtsam_smoother.py``) and the calibration
factors (``estimators/gtsam_calibration.py``): the sensor mounting, the conversions between a
Pose2's tangent space and world-frame perturbations, and the odometry floor.

Both modules use these, and the smoother builds its graph from the calibration factors when it
estimates a calibration: the helpers live here so that neither module imports the other's
internals (the smoother's docstring, "Frames of the covariances" and "Odometry floor", explains
them).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from .models import wrap_angle

ODOMETRY_FLOOR = 1e-3  # odometry sigma floor, as a fraction of the sensor's sigmas


def body_to_world(theta: float) -> np.ndarray:
    """W (3, 3) = blockdiag(R(theta), 1): a pose's tangent perturbation xi (body x, y, theta)
    as a world-frame perturbation delta = W xi of (x, y, theta), to first order."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mount(offset: float) -> gtsam.Pose2:
    """M: the sensor's pose in the robot frame (offset ahead along the heading)."""
    return gtsam.Pose2(offset, 0.0, 0.0)


def sensor_pose(pose: np.ndarray, offset: float) -> gtsam.Pose2:
    """S = X * M for a robot-centre pose (3,)."""
    return gtsam.Pose2(float(pose[0]), float(pose[1]), float(pose[2])).compose(mount(offset))


def robot_pose(S: gtsam.Pose2, offset: float) -> np.ndarray:
    """The robot-centre pose (3,) of a sensor pose, X = S * M^-1, heading wrapped."""
    x = S.compose(mount(offset).inverse())
    return np.array([x.x(), x.y(), float(wrap_angle(x.theta()))])


def robot_world_to_sensor_tangent(theta: float, offset: float) -> np.ndarray:
    """J (3, 3): a world-frame perturbation delta of the robot-centre pose (heading theta) as the
    tangent perturbation xi of the sensor pose, xi = J delta (S' = S Exp(xi))."""
    return mount(offset).inverse().AdjointMap() @ body_to_world(theta).T


def sensor_tangent_to_robot_world(theta: float, offset: float) -> np.ndarray:
    """J (3, 3): a tangent perturbation eta of the sensor pose (heading theta) as the world-frame
    perturbation delta = J eta of the robot-centre pose."""
    return body_to_world(theta) @ mount(offset).AdjointMap()


__all__ = ["ODOMETRY_FLOOR", "body_to_world", "mount", "robot_pose",
           "robot_world_to_sensor_tangent", "sensor_pose", "sensor_tangent_to_robot_world"]
