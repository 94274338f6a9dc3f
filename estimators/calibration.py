"""Self-calibration: constant parameters of the motion and sensor models, estimated with the
path and the map.

Parameters (all dimensionless factors or offsets on the log's constants; nominal = the log's
constants as written, i.e. 1 for a scale, 0 for an offset)::

    differential drive, control u = (l, r):
        travel_scale   k   both wheels' travel      l' = k s_l l,  r' = k s_r r
        left_scale     s_l the left wheel's travel
        right_scale    s_r the right wheel's travel
        wheel_gauge    g   the gauge is g w         alpha = (r' - l') / (g w)
    odometry increment, control u = (dx, dy, dtheta):
        translation_scale  t   (t dx, t dy)
        yaw_rate_scale     y   y dtheta
    sensor (any motion model), z = (range, bearing):
        range_scale    s_r   z_range   = s_r r(x, m) + o_r
        range_offset   o_r   (the log's length unit)
        bearing_offset o_b   z_bearing = b(x, m) + o_b    (rad)

The calibrated motion model is the log's motion model g applied to a calibrated control,
g(x, a(u, c)), where a is linear in u (a gauge scale redistributes the wheel travels so that the
mean travel is unchanged and the turn is divided by g). The calibrated measurement model is the
log's h with the range scaled and offset and the bearing offset. Neither is a second model: both
call :mod:`estimators.models`.

Each parameter has a Gaussian prior N(nominal, sigma^2); the default sigmas
(:func:`default_sigmas`) follow the log's constants: 10 % for a scale, the sensor's range sigma
for the range offset, its bearing sigma for the bearing offset.

Observability (:func:`check_observability`, the rule). A uniform scaling of the world by lambda
about the start pose (path and map; headings unchanged) changes every predicted translation and
range by lambda and no bearing or turn. It is absorbed exactly (up to the small sensor offset d,
a known length) by the calibration when

* differential drive: every wheel travel factor (``travel_scale``, or both ``left_scale`` and
  ``right_scale``) x lambda, ``wheel_gauge`` x lambda (so that the turn is unchanged) and
  ``range_scale`` / lambda;
* odometry increment: ``translation_scale`` x lambda and ``range_scale`` / lambda.

With no external reference (known landmarks, a position sensor) such a set has a null direction:
the data cannot tell the scale, the prior alone decides it. A set that contains one is refused
unless ``calibration_sigmas`` gives one of its members an explicit anchoring prior of at most
:data:`ANCHOR_SIGMA_MAX` (a length scale known from elsewhere to 1 %). Note that on a
differential drive ``travel_scale`` with the gauge fixed is observable together with
``range_scale``: it scales the turn too (alpha = k (r - l) / w), and the turn is seen in the
bearings. ``travel_scale`` together with ``left_scale`` and ``right_scale`` is redundant (the
product is all that enters) and refused too.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from .models import (
    DifferentialDrive,
    MotionModel,
    OdometryIncrement,
    RangeBearingSensor,
    expected_measurement,
    inverse_jacobian_measurement,
    inverse_jacobian_pose,
    inverse_measurement,
    measurement_with_jacobians,
    wrap_angle,
)

MOTION_PARAMETERS: dict[str, tuple[str, ...]] = {
    DifferentialDrive.name: ("travel_scale", "left_scale", "right_scale", "wheel_gauge"),
    OdometryIncrement.name: ("translation_scale", "yaw_rate_scale"),
}
SENSOR_PARAMETERS: tuple[str, ...] = ("range_scale", "range_offset", "bearing_offset")
# Every parameter name, in the order a calibration vector holds them.
PARAMETERS: tuple[str, ...] = (*MOTION_PARAMETERS[DifferentialDrive.name],
                               *MOTION_PARAMETERS[OdometryIncrement.name], *SENSOR_PARAMETERS)
OFFSETS = ("range_offset", "bearing_offset")
# An explicit prior sigma at most this (on a scale factor) anchors a scale-null set.
ANCHOR_SIGMA_MAX = 0.01
DEFAULT_SCALE_SIGMA = 0.1


class CalibrationError(ValueError):
    """A requested calibration set that is unknown, redundant or not observable; ``key`` is the
    configuration key to name (``calibrate`` or ``calibration_sigmas``)."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(message)


def nominal(name: str) -> float:
    """The nominal value of a parameter: 0 for an offset, 1 for a scale."""
    return 0.0 if name in OFFSETS else 1.0


def default_sigmas(sensor: RangeBearingSensor) -> dict[str, float]:
    """The default prior sigma of every parameter from the log's constants."""
    out = {name: DEFAULT_SCALE_SIGMA for name in PARAMETERS}
    out["range_offset"] = float(sensor.sigma_range)
    out["bearing_offset"] = float(sensor.sigma_bearing)
    return out


def scale_null_direction(names: Iterable[str], motion: MotionModel) -> tuple[str, ...] | None:
    """The members of the world-scale null direction if ``names`` contains one, else None."""
    free = set(names)
    if "range_scale" not in free:
        return None
    if motion.name == DifferentialDrive.name:
        wheels = (("travel_scale",) if "travel_scale" in free
                  else ("left_scale", "right_scale") if {"left_scale", "right_scale"} <= free
                  else None)
        if wheels is None or "wheel_gauge" not in free:
            return None
        return (*wheels, "wheel_gauge", "range_scale")
    if motion.name == OdometryIncrement.name and "translation_scale" in free:
        return ("translation_scale", "range_scale")
    return None


def check_observability(names: Iterable[str], motion: MotionModel,
                        sigmas: Mapping[str, float] | None = None) -> dict[str, str]:
    """For a requested set: why each parameter is observable, {name: reason}.

    Raises :class:`CalibrationError` naming the key for an unknown name, a name of another motion
    model, a duplicate, a redundant set, or a set with a null direction (module docstring) that
    no explicit anchoring prior in ``sigmas`` makes well posed."""
    names = list(names)
    sigmas = dict(sigmas or {})
    allowed = (*MOTION_PARAMETERS.get(motion.name, ()), *SENSOR_PARAMETERS)
    seen: set[str] = set()
    for name in names:
        if name not in PARAMETERS:
            raise CalibrationError("calibrate", f"unknown calibration parameter {name!r}; "
                                   f"known: {', '.join(PARAMETERS)}")
        if name not in allowed:
            raise CalibrationError("calibrate", f"{name!r} is not a parameter of the "
                                   f"{motion.name} model; its parameters: {', '.join(allowed)}")
        if name in seen:
            raise CalibrationError("calibrate", f"{name!r} is listed twice")
        seen.add(name)
    for name in sigmas:
        if name not in seen:
            raise CalibrationError("calibration_sigmas", f"{name!r} is not in calibrate")
    if {"travel_scale", "left_scale", "right_scale"} <= seen:
        raise CalibrationError("calibrate", "travel_scale with both left_scale and right_scale "
                               "is redundant (only the products enter the model)")
    null = scale_null_direction(seen, motion)
    if null is not None:
        anchored = [n for n in null if n in sigmas and sigmas[n] <= ANCHOR_SIGMA_MAX]
        if not anchored:
            raise CalibrationError(
                "calibrate", f"{' + '.join(null)} are not observable together without an "
                f"external reference (path and map scale with them); drop one or anchor one with "
                f"calibration_sigmas <= {ANCHOR_SIGMA_MAX}")
    why = {
        "travel_scale": "wheel travel against the ranges and, through the turn it scales, "
                        "against the bearings",
        "left_scale": "the left wheel's travel against the turn seen in the bearings and the "
                      "ranges",
        "right_scale": "the right wheel's travel against the turn seen in the bearings and the "
                       "ranges",
        "wheel_gauge": "the odometry's turn against the heading change seen in the bearings",
        "translation_scale": "odometry translation against the ranges",
        "yaw_rate_scale": "odometry turn against the heading change seen in the bearings",
        "range_scale": "ranges against the odometry's translation (the metric reference)",
        "range_offset": "ranges against the odometry at different distances",
        "bearing_offset": "bearings of one landmark from several poses (parallax with the "
                          "odometry)",
    }
    out = {name: why[name] for name in names}
    if null is not None:
        for name in null:
            out[name] += "; the world scale is fixed by the anchoring prior"
    return out


@dataclass(frozen=True)
class Calibration:
    """The calibrated motion and measurement models for a free set of p parameters.

    names (p,): the free parameters, in :data:`PARAMETERS` order; the others stay nominal.
    prior_mean (p,), prior_sigma (p,): the Gaussian prior of each.
    motion, sensor: the log's models.

    A calibration vector c (p,) holds the free parameters' values. Shapes: pose (3,) or (..., 3),
    control (k,), landmark (..., 2), z (..., 2); Jacobians w.r.t. c are (..., rows, p).
    """

    names: tuple[str, ...]
    prior_mean: np.ndarray
    prior_sigma: np.ndarray
    motion: MotionModel
    sensor: RangeBearingSensor

    @classmethod
    def build(cls, names: Iterable[str], motion: MotionModel, sensor: RangeBearingSensor,
              sigmas: Mapping[str, float] | None = None) -> Calibration:
        """A checked calibration (:func:`check_observability`) with default or given sigmas."""
        names = list(names)
        check_observability(names, motion, sigmas)
        ordered = tuple(n for n in PARAMETERS if n in names)
        sig = {**default_sigmas(sensor), **dict(sigmas or {})}
        return cls(ordered, np.array([nominal(n) for n in ordered]),
                   np.array([sig[n] for n in ordered], dtype=float), motion, sensor)

    @property
    def dim(self) -> int:
        return len(self.names)

    @property
    def prior_cov(self) -> np.ndarray:
        """diag(sigma^2), (p, p)."""
        return np.diag(self.prior_sigma**2)

    def index(self, name: str) -> int | None:
        return self.names.index(name) if name in self.names else None

    def value(self, c: np.ndarray, name: str) -> float:
        """The value of ``name`` in c (its nominal value when it is not free)."""
        i = self.index(name)
        return nominal(name) if i is None else float(c[i])

    def report(self, c: np.ndarray, cov: np.ndarray) -> dict[str, dict[str, float]]:
        """{name: {"estimate", "sigma", "nominal"}} from c (p,) and its covariance (p, p)."""
        return {n: {"estimate": float(c[i]), "sigma": float(math.sqrt(max(cov[i, i], 0.0))),
                    "nominal": nominal(n)} for i, n in enumerate(self.names)}

    # --- motion -------------------------------------------------------------------------
    def control(self, u: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The calibrated control u' = a(u, c) (k,), A = du'/du (k, k) and B = du'/dc (k, p)."""
        u = np.asarray(u, dtype=float)
        k, p = len(u), self.dim
        B = np.zeros((k, p))
        if self.motion.name == DifferentialDrive.name:
            t = self.value(c, "travel_scale")
            sl, sr = self.value(c, "left_scale"), self.value(c, "right_scale")
            g = self.value(c, "wheel_gauge")
            a, b = t * sl, t * sr
            # l' = a l (1 + 1/g)/2 + b r (1 - 1/g)/2,  r' = a l (1 - 1/g)/2 + b r (1 + 1/g)/2
            plus, minus = 0.5 * (1 + 1 / g), 0.5 * (1 - 1 / g)
            l, r = u
            up = np.array([a * l * plus + b * r * minus, a * l * minus + b * r * plus])
            A = np.array([[a * plus, b * minus], [a * minus, b * plus]])
            d_da = np.array([l * plus, l * minus])
            d_db = np.array([r * minus, r * plus])
            d_dg = (b * r - a * l) / (2 * g * g) * np.array([1.0, -1.0])
            for name, col in (("travel_scale", sl * d_da + sr * d_db),
                              ("left_scale", t * d_da), ("right_scale", t * d_db),
                              ("wheel_gauge", d_dg)):
                i = self.index(name)
                if i is not None:
                    B[:, i] = col
            return up, A, B
        if self.motion.name == OdometryIncrement.name:
            ts, ys = self.value(c, "translation_scale"), self.value(c, "yaw_rate_scale")
            scale = np.array([ts, ts, ys])
            i, j = self.index("translation_scale"), self.index("yaw_rate_scale")
            if i is not None:
                B[:2, i] = u[:2]
            if j is not None:
                B[2, j] = u[2]
            return u * scale, np.diag(scale), B
        return u, np.eye(k), B

    def true_controls(self, controls: np.ndarray, c: np.ndarray) -> np.ndarray:
        """The calibrated controls a(u_k, c) of logged controls (T, k): the controls a robot with
        calibration c would have to log for the nominal model to be right."""
        return np.array([self.control(u, c)[0] for u in np.asarray(controls, dtype=float)]
                        ).reshape(np.shape(controls))

    def true_observations(self, z: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Observations (N, 2) with the calibration c removed, ((z_r - o_r) / s_r, z_b - o_b),
        bearing wrapped: what a sensor with nominal calibration would have reported."""
        s, o, ob = self._sensor_values(c)
        z = np.asarray(z, dtype=float)
        return np.stack([(z[..., 0] - o) / s, wrap_angle(z[..., 1] - ob)], axis=-1)

    def move(self, pose: np.ndarray, u: np.ndarray, c: np.ndarray) -> np.ndarray:
        """g(x, a(u, c)): the calibrated motion model, (3,)."""
        return self.motion.move(pose, self.control(u, c)[0])

    def motion_jacobians(self, pose: np.ndarray, u: np.ndarray, c: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """G = dg/dx (3, 3), V = dg/du (3, k) w.r.t. the logged control, C = dg/dc (3, p)."""
        up, A, B = self.control(u, c)
        Vp = self.motion.jacobian_control(pose, up)
        return self.motion.jacobian_state(pose, up), Vp @ A, Vp @ B

    # --- measurement ----------------------------------------------------------------------
    def _sensor_values(self, c: np.ndarray) -> tuple[float, float, float]:
        return (self.value(c, "range_scale"), self.value(c, "range_offset"),
                self.value(c, "bearing_offset"))

    def measure(self, pose: np.ndarray, landmark: np.ndarray, c: np.ndarray) -> np.ndarray:
        """h_c(x, m) = (s_r r + o_r, b + o_b), bearing wrapped, (..., 2)."""
        s, o, ob = self._sensor_values(c)
        z = expected_measurement(pose, landmark, self.sensor.offset)
        return np.stack([s * z[..., 0] + o, wrap_angle(z[..., 1] + ob)], axis=-1)

    def measurement_jacobians(self, pose: np.ndarray, landmark: np.ndarray, c: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """H_x (..., 2, 3), H_m (..., 2, 2) and H_c (..., 2, p) of :meth:`measure`."""
        s, _, _ = self._sensor_values(c)
        off = self.sensor.offset
        row = np.array([s, 1.0])[:, None]
        z, Hx0, Hm0 = measurement_with_jacobians(pose, landmark, off)
        Hx, Hm = row * Hx0, row * Hm0
        shape = Hm.shape[:-2]
        Hc = np.zeros((*shape, 2, self.dim))
        for name, r, val in (("range_scale", 0, None), ("range_offset", 0, 1.0),
                             ("bearing_offset", 1, 1.0)):
            i = self.index(name)
            if i is None:
                continue
            if val is None:
                Hc[..., 0, i] = z[..., 0]
            else:
                Hc[..., r, i] = val
        return Hx, Hm, Hc

    def pair_innovations(self, pose: np.ndarray, landmarks: np.ndarray, z: np.ndarray,
                         c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`estimators.jcbb.pair_innovations` with the calibrated model: the state is
        (pose, c, m_0, ..., m_{n-1}), d = 3 + p + 2 n. Returns nu (m, n, 2) and H (n, 2, d)."""
        landmarks = np.asarray(landmarks, dtype=float).reshape(-1, 2)
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        n, r = len(landmarks), 3 + self.dim
        z_hat = self.measure(pose, landmarks, c)                              # (n, 2)
        dz = z[:, None, :] - z_hat[None, :, :]
        dz[..., 1] = wrap_angle(dz[..., 1])
        Hx, Hm, Hc = self.measurement_jacobians(pose, landmarks, c)
        H = np.zeros((n, 2, r + 2 * n))
        H[:, :, :3] = Hx
        H[:, :, 3:r] = Hc
        for j in range(n):
            H[j, :, r + 2 * j:r + 2 * j + 2] = Hm[j]
        return dz, H

    def inverse(self, pose: np.ndarray, z: np.ndarray, c: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The landmark m = h^-1(x, z') with z' = ((z_r - o_r) / s_r, z_b - o_b) (2,) and its
        Jacobians J_x (2, 3), J_z (2, 2), J_c (2, p)."""
        s, o, ob = self._sensor_values(c)
        z = np.asarray(z, dtype=float)
        zc = np.array([(z[0] - o) / s, z[1] - ob])
        off = self.sensor.offset
        Jz0 = inverse_jacobian_measurement(pose, zc, off)
        dzc_dc = np.zeros((2, self.dim))
        for name, r, val in (("range_scale", 0, -(z[0] - o) / (s * s)),
                             ("range_offset", 0, -1.0 / s), ("bearing_offset", 1, -1.0)):
            i = self.index(name)
            if i is not None:
                dzc_dc[r, i] = val
        return (inverse_measurement(pose, zc, off), inverse_jacobian_pose(pose, zc, off),
                Jz0 @ np.diag([1.0 / s, 1.0]), Jz0 @ dzc_dc)


def calibration_of(params: object) -> Calibration | None:
    """The calibration an estimator's parameters ask for (``calibrate``), or None for none."""
    names = getattr(params, "calibrate", ())
    if not names:
        return None
    return Calibration.build(names, params.motion, params.sensor,  # type: ignore[attr-defined]
                             getattr(params, "calibration_sigmas", None))


__all__ = ["ANCHOR_SIGMA_MAX", "PARAMETERS", "Calibration", "CalibrationError",
           "calibration_of", "check_observability", "default_sigmas", "nominal",
           "scale_null_direction"]
