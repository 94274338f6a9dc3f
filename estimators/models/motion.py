"""Motion models: the state transition g(x, u), its Jacobians and the control noise.

Every estimator and the simulator use these classes; none writes its own motion model.
All functions broadcast over leading dimensions: ``pose`` is (..., 3) = (x, y, theta) of the
robot centre, ``control`` is (..., k) with k = ``control_dim``; the leading dimensions of the two
broadcast against each other (for example particles (P, 3) with one control (2,)).

Two models are provided:

* :class:`DifferentialDrive` -- control u = (l, r), the travel of the left and right wheel in the
  log's length unit (the IKG Lego robot). Control covariance (Probabilistic Robotics / IKG
  lecture)::

      sigma_l^2 = (a l)^2 + (b (l - r))^2,   sigma_r^2 = (a r)^2 + (b (l - r))^2

* :class:`OdometryIncrement` -- control u = (dx, dy, dtheta), the robot's own motion over the
  step expressed in the frame of the pose at the step's start (integrated velocity odometry, as
  in MRCLAM). g(x, u) = x (+) u, the SE(2) composition. Control covariance is diagonal::

      var_dx     = (k_along  d)^2 + s_xy^2
      var_dy     = (k_across d)^2 + s_xy^2
      var_dtheta = (k_turn |dtheta|)^2 + (k_yaw_per_travel d)^2 + s_theta^2,   d = hypot(dx, dy)
"""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import PlainValidator, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass
from pydantic_core import PydanticKnownError

from ..fields import (
    STRICT_DATACLASS,
    UNKNOWN_KEY,
    Length,
    NonNegative,
    dataclass_keywords,
    describe,
    error_at,
)
from .angles import wrap_angle


def _sinc_half(alpha: np.ndarray, derivative: bool = True
               ) -> tuple[np.ndarray, np.ndarray | None]:
    """f(alpha) = sin(alpha/2) / (alpha/2) and its derivative df/dalpha (None unless
    ``derivative``), stable at alpha = 0."""
    half = 0.5 * alpha
    f = np.sinc(half / np.pi)
    if not derivative:
        return f, None
    small = np.abs(half) < 1e-4
    safe = np.where(small, 1.0, half)
    df_exact = (np.cos(safe) * safe - np.sin(safe)) / (safe * safe) * 0.5
    df_series = -half / 6.0  # d/dalpha of 1 - (alpha/2)^2 / 6
    return f, np.where(small, df_series, df_exact)


class MotionModel:
    """Interface of a motion model; see the module docstring for shapes."""

    name: ClassVar[str]
    control_dim: ClassVar[int]

    def move(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        """g(x, u): the pose after applying the control, heading wrapped. (..., 3)."""
        raise NotImplementedError

    def jacobian_state(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        """G = dg/dx, (..., 3, 3)."""
        raise NotImplementedError

    def jacobian_control(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        """V = dg/du, (..., 3, k)."""
        raise NotImplementedError

    def control_covariance(self, control: np.ndarray) -> np.ndarray:
        """M(u), the covariance of the control noise, (..., k, k)."""
        raise NotImplementedError

    def relative_motion(self, control: np.ndarray) -> np.ndarray:
        """The pose increment (dx, dy, dtheta) in the frame of the start pose, (..., 3)."""
        return self.move(np.zeros(3), control)

    def sample_controls(self, control: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """n noisy copies of one control drawn from N(u, M(u)), (n, k)."""
        control = np.asarray(control, dtype=float)
        cov = self.control_covariance(control)
        std = np.sqrt(np.diagonal(cov))
        # the models' covariances are diagonal by construction (exact zeros off the diagonal)
        if not (cov - np.diag(np.diagonal(cov))).any():
            return control + rng.standard_normal((n, control.shape[-1])) * std
        return rng.multivariate_normal(control, cov, size=n)

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.name, **asdict(self)}  # type: ignore[call-overload]


@dataclass_keywords
@dataclass(frozen=True, config=STRICT_DATACLASS)
class DifferentialDrive(MotionModel):
    """Differential drive with wheel travel control (l, r).

    wheel_gauge: distance between the wheels (155 mm for the Lego robot), in (0, 1e9].
    motion_factor a, turn_factor b: control noise factors (0.35 and 0.6 in the lecture), finite
        and >= 0.

    Every construction (``dataclasses.replace`` too) validates the constants (pydantic).
    """

    wheel_gauge: Length
    motion_factor: NonNegative = 0.35
    turn_factor: NonNegative = 0.6

    name: ClassVar[str] = "differential_drive"
    control_dim: ClassVar[int] = 2

    def _parts(self, pose: np.ndarray, control: np.ndarray, derivative: bool = True):
        pose = np.asarray(pose, dtype=float)
        control = np.asarray(control, dtype=float)
        l, r = control[..., 0], control[..., 1]
        travel = 0.5 * (l + r)
        alpha = (r - l) / self.wheel_gauge
        f, df = _sinc_half(alpha, derivative)
        phi = pose[..., 2] + 0.5 * alpha
        return pose, l, r, travel, alpha, f, df, phi

    def move(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        # The lecture's arc model, (rad + w/2)(sin(theta + alpha) - sin(theta)) etc., rewritten with
        # sin(alpha/2)/(alpha/2) so that straight motion (l == r) needs no special case.
        pose, _, _, travel, alpha, f, _, phi = self._parts(pose, control, derivative=False)
        chord = travel * f
        x = pose[..., 0] + chord * np.cos(phi)
        y = pose[..., 1] + chord * np.sin(phi)
        theta = wrap_angle(pose[..., 2] + alpha)
        return np.stack(np.broadcast_arrays(x, y, theta), axis=-1)

    def jacobian_state(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        pose, _, _, travel, _, f, _, phi = self._parts(pose, control, derivative=False)
        chord = travel * f
        shape = np.broadcast_shapes(pose.shape[:-1], np.shape(chord))
        G = np.zeros((*shape, 3, 3))
        G[..., 0, 0] = 1.0
        G[..., 1, 1] = 1.0
        G[..., 2, 2] = 1.0
        G[..., 0, 2] = -chord * np.sin(phi)
        G[..., 1, 2] = chord * np.cos(phi)
        return G

    def jacobian_control(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        pose, _, _, travel, _, f, df, phi = self._parts(pose, control)
        w = self.wheel_gauge
        # d(chord)/dl and d(chord)/dr with chord = travel * f(alpha), alpha = (r - l) / w
        dchord_dl = 0.5 * f - travel * df / w
        dchord_dr = 0.5 * f + travel * df / w
        chord = travel * f
        c, s = np.cos(phi), np.sin(phi)
        shape = np.broadcast_shapes(pose.shape[:-1], np.shape(chord))
        V = np.zeros((*shape, 3, 2))
        # phi = theta + alpha / 2, so dphi/dl = -1/(2w), dphi/dr = +1/(2w)
        V[..., 0, 0] = dchord_dl * c + chord * s / (2 * w)
        V[..., 0, 1] = dchord_dr * c - chord * s / (2 * w)
        V[..., 1, 0] = dchord_dl * s - chord * c / (2 * w)
        V[..., 1, 1] = dchord_dr * s + chord * c / (2 * w)
        V[..., 2, 0] = -1.0 / w
        V[..., 2, 1] = 1.0 / w
        return V

    def control_covariance(self, control: np.ndarray) -> np.ndarray:
        control = np.asarray(control, dtype=float)
        l, r = control[..., 0], control[..., 1]
        a, b = self.motion_factor, self.turn_factor
        M = np.zeros((*control.shape[:-1], 2, 2))
        M[..., 0, 0] = (a * l) ** 2 + (b * (l - r)) ** 2
        M[..., 1, 1] = (a * r) ** 2 + (b * (l - r)) ** 2
        return M


@dataclass_keywords
@dataclass(frozen=True, config=STRICT_DATACLASS)
class OdometryIncrement(MotionModel):
    """Pose-increment odometry: control (dx, dy, dtheta) in the frame of the step's start pose.

    The noise constants are standard deviations: ``k_*`` per unit of travel or turn, ``s_*`` a
    floor per step so that a step without motion still has a positive-definite covariance. All
    are finite and >= 0 (validated at every construction).
    """

    k_along: NonNegative = 0.05
    k_across: NonNegative = 0.02
    k_turn: NonNegative = 0.1
    k_yaw_per_travel: NonNegative = 0.05
    s_xy: NonNegative = 1e-3
    s_theta: NonNegative = 1e-3

    name: ClassVar[str] = "odometry_increment"
    control_dim: ClassVar[int] = 3

    def move(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, dtype=float)
        control = np.asarray(control, dtype=float)
        c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        dx, dy, dt = control[..., 0], control[..., 1], control[..., 2]
        x = pose[..., 0] + c * dx - s * dy
        y = pose[..., 1] + s * dx + c * dy
        theta = wrap_angle(pose[..., 2] + dt)
        return np.stack(np.broadcast_arrays(x, y, theta), axis=-1)

    def relative_motion(self, control: np.ndarray) -> np.ndarray:
        control = np.asarray(control, dtype=float)
        return np.concatenate([control[..., :2], wrap_angle(control[..., 2:3])], axis=-1)

    def jacobian_state(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, dtype=float)
        control = np.asarray(control, dtype=float)
        c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        dx, dy = control[..., 0], control[..., 1]
        shape = np.broadcast_shapes(pose.shape[:-1], control.shape[:-1])
        G = np.broadcast_to(np.eye(3), (*shape, 3, 3)).copy()
        G[..., 0, 2] = -s * dx - c * dy
        G[..., 1, 2] = c * dx - s * dy
        return G

    def jacobian_control(self, pose: np.ndarray, control: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, dtype=float)
        control = np.asarray(control, dtype=float)
        c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        shape = np.broadcast_shapes(pose.shape[:-1], control.shape[:-1])
        V = np.zeros((*shape, 3, 3))
        V[..., 0, 0], V[..., 0, 1] = c, -s
        V[..., 1, 0], V[..., 1, 1] = s, c
        V[..., 2, 2] = 1.0
        return V

    def control_covariance(self, control: np.ndarray) -> np.ndarray:
        control = np.asarray(control, dtype=float)
        d = np.hypot(control[..., 0], control[..., 1])
        turn = np.abs(wrap_angle(control[..., 2]))
        M = np.zeros((*control.shape[:-1], 3, 3))
        M[..., 0, 0] = (self.k_along * d) ** 2 + self.s_xy**2
        M[..., 1, 1] = (self.k_across * d) ** 2 + self.s_xy**2
        M[..., 2, 2] = (self.k_turn * turn) ** 2 + (self.k_yaw_per_travel * d) ** 2 + self.s_theta**2
        return M


MOTION_MODELS: dict[str, type[MotionModel]] = {
    DifferentialDrive.name: DifferentialDrive,
    OdometryIncrement.name: OdometryIncrement,
}


_ADAPTERS = {name: TypeAdapter(cls) for name, cls in MOTION_MODELS.items()}


def _motion_spec(value: Any) -> MotionModel:
    """A motion model from itself or from ``{"model": name, **constants}``; a problem is an error
    located at its key (``model`` or the constant)."""
    if isinstance(value, MotionModel):
        return value
    if not isinstance(value, dict):
        raise PydanticKnownError("dict_type")
    known_models = ", ".join(sorted(MOTION_MODELS))
    if "model" not in value:
        raise error_at("model", f"required key is missing; one of {known_models}")
    name = value["model"]
    if not isinstance(name, str) or name not in MOTION_MODELS:
        raise error_at("model", f"unknown motion model {name!r}; known: {known_models}")
    constants = {k: v for k, v in value.items() if k != "model"}
    try:
        return _ADAPTERS[name].validate_python(constants)
    except ValidationError as exc:
        errors = exc.errors()
        error = next((e for e in errors if e["type"] in UNKNOWN_KEY), errors[0])
        reason = describe(error)
        if error["type"] in UNKNOWN_KEY:
            known = ", ".join(f.name for f in fields(MOTION_MODELS[name]))  # type: ignore[arg-type]
            reason = f"unknown constant of {name}; known: {known}"
        elif error["type"] in ("missing", "missing_argument"):
            reason = f"missing constant of {name}"
        raise error_at([str(p) for p in error["loc"]], reason) from None


MotionSpec = Annotated[MotionModel, PlainValidator(_motion_spec)]
"""A schema field holding a motion model, given as one or as the dict ``to_dict`` writes."""

_SPEC = TypeAdapter(MotionSpec)


def motion_model_from_dict(spec: dict[str, Any]) -> MotionModel:
    """Build a motion model from ``{"model": name, **constants}`` (as written by ``to_dict``).

    A bad spec raises a pydantic ``ValidationError`` whose location names the key."""
    return _SPEC.validate_python(spec)
