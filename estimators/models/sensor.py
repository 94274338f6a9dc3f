"""The range-bearing sensor's constants: mounting, noise, field of view and range."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .angles import wrap_angle


@dataclass(frozen=True)
class RangeBearingSensor:
    """A range-bearing sensor mounted ``offset`` ahead of the robot centre, looking forward.

    sigma_range: range noise standard deviation (log's length unit).
    sigma_bearing: bearing noise standard deviation (rad).
    fov_min, fov_max: bearings of the field of view's edges (rad, sensor frame).
    max_range: largest range the sensor reports (inf when unknown).
    """

    offset: float
    sigma_range: float
    sigma_bearing: float
    fov_min: float = -math.pi
    fov_max: float = math.pi
    max_range: float = math.inf

    @property
    def Q(self) -> np.ndarray:
        """Measurement noise covariance diag(sigma_r^2, sigma_bearing^2), (2, 2)."""
        return np.diag([self.sigma_range**2, self.sigma_bearing**2])

    def in_field_of_view(self, z_hat: np.ndarray) -> np.ndarray:
        """Whether expected measurements (..., 2) fall inside the field of view and range."""
        z_hat = np.asarray(z_hat, dtype=float)
        return self.sees(z_hat[..., 0], z_hat[..., 1])

    def sees(self, z_range: np.ndarray, z_bearing: np.ndarray) -> np.ndarray:
        """:meth:`in_field_of_view` for ranges and bearings given apart, each (...)."""
        b = wrap_angle(z_bearing)
        return (b >= self.fov_min) & (b <= self.fov_max) & (np.asarray(z_range) <= self.max_range)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
