"""The range-bearing sensor's constants: mounting, noise, field of view and range."""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

import numpy as np
from pydantic import model_validator
from pydantic.dataclasses import dataclass

from ..fields import STRICT_DATACLASS, Angle, Magnitude, MaxRange, Sigma, dataclass_keywords, ordered
from .angles import wrap_angle


@dataclass_keywords
@dataclass(frozen=True, config=STRICT_DATACLASS)
class RangeBearingSensor:
    """A range-bearing sensor mounted ``offset`` ahead of the robot centre, looking forward.

    offset: distance of the sensor ahead of the robot centre (log's length unit, |offset| <= 1e9).
    sigma_range: range noise standard deviation (log's length unit, in [1e-9, 1e9]).
    sigma_bearing: bearing noise standard deviation (rad, in [1e-9, 1e9]).
    fov_min, fov_max: bearings of the field of view's edges (rad, sensor frame),
        -pi <= fov_min < fov_max <= pi.
    max_range: largest range the sensor reports (> 0; inf when unknown).

    Every construction (including ``dataclasses.replace``) validates the constants; a bad one is
    a pydantic ``ValidationError`` located at its field, which ``comparisons.schema`` reports as
    ``source: sensor.<field>: message``.
    """

    offset: Magnitude
    sigma_range: Sigma
    sigma_bearing: Sigma
    fov_min: Angle = -math.pi
    fov_max: Angle = math.pi
    max_range: MaxRange = math.inf

    @model_validator(mode="after")
    def _field_of_view(self) -> RangeBearingSensor:
        ordered("fov_min", self.fov_min, "fov_max", self.fov_max)
        return self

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
