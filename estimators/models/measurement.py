"""Range-bearing measurement of a point landmark by a sensor mounted ahead of the robot centre.

The one measurement model of the project. The sensor sits ``offset`` ahead of the robot centre
along the heading (30 mm for the Lego robot's scanner) and looks along the heading.

Shapes (all functions broadcast over leading dimensions, e.g. particles x landmarks):
    pose      (..., 3)  robot centre (x, y, theta)
    landmark  (..., 2)  point landmark (x, y)
    z         (..., 2)  measurement (range, bearing); bearing in the sensor frame, wrapped
    H_pose    (..., 2, 3)  dh/dpose
    H_lm      (..., 2, 2)  dh/dlandmark

Notation (Probabilistic Robotics, ch. 10): with the sensor at s = (x + d cos theta, y + d sin theta),
delta = m - s and q = |delta|^2::

    h(x, m) = ( sqrt(q),  atan2(delta_y, delta_x) - theta )
"""

from __future__ import annotations

import numpy as np

from .angles import wrap_angle


def sensor_position(pose: np.ndarray, offset: float) -> np.ndarray:
    """Position of the sensor for robot-centre poses, (..., 2)."""
    pose = np.asarray(pose, dtype=float)
    s = np.empty((*pose.shape[:-1], 2))
    s[..., 0] = pose[..., 0] + offset * np.cos(pose[..., 2])
    s[..., 1] = pose[..., 1] + offset * np.sin(pose[..., 2])
    return s


def _delta(pose: np.ndarray, landmark: np.ndarray, offset: float) -> np.ndarray:
    return np.asarray(landmark, dtype=float) - sensor_position(pose, offset)


def expected_measurement(pose: np.ndarray, landmark: np.ndarray, offset: float) -> np.ndarray:
    """h(x, m): expected (range, bearing), (..., 2)."""
    pose = np.asarray(pose, dtype=float)
    d = _delta(pose, landmark, offset)
    # sqrt(dx^2 + dy^2) rather than np.hypot: the same to an ulp, and several times faster
    out = np.empty(d.shape)
    out[..., 0] = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    out[..., 1] = wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - pose[..., 2])
    return out


def measurement_with_jacobians(pose: np.ndarray, landmark: np.ndarray, offset: float
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h(x, m) (..., 2), H_x = dh/dx (..., 2, 3) and H_m = dh/dm (..., 2, 2) together: the
    values of :func:`expected_measurement`, :func:`jacobian_pose` and
    :func:`jacobian_landmark`, from one evaluation of delta (what a filter's update needs)."""
    pose = np.asarray(pose, dtype=float)
    d = _delta(pose, landmark, offset)
    dx, dy = d[..., 0], d[..., 1]
    q = dx * dx + dy * dy
    sq = np.sqrt(q)
    z = np.empty(d.shape)
    z[..., 0] = sq
    z[..., 1] = wrap_angle(np.arctan2(dy, dx) - pose[..., 2])
    Hm = np.empty((*d.shape[:-1], 2, 2))
    Hm[..., 0, 0] = dx / sq
    Hm[..., 0, 1] = dy / sq
    Hm[..., 1, 0] = -dy / q
    Hm[..., 1, 1] = dx / q
    # dh/ds = -H_m and ds/dtheta = offset * (-sin theta, cos theta)
    c, s = offset * np.cos(pose[..., 2]), offset * np.sin(pose[..., 2])
    Hx = np.empty((*d.shape[:-1], 2, 3))
    Hx[..., :, :2] = -Hm
    Hx[..., 0, 2] = Hm[..., 0, 0] * s - Hm[..., 0, 1] * c
    Hx[..., 1, 2] = Hm[..., 1, 0] * s - Hm[..., 1, 1] * c - 1.0
    return z, Hx, Hm


def jacobian_landmark(pose: np.ndarray, landmark: np.ndarray, offset: float) -> np.ndarray:
    """H_m = dh/dm, (..., 2, 2)."""
    d = _delta(pose, landmark, offset)
    q = d[..., 0] ** 2 + d[..., 1] ** 2
    sq = np.sqrt(q)
    H = np.empty((*d.shape[:-1], 2, 2))
    H[..., 0, 0] = d[..., 0] / sq
    H[..., 0, 1] = d[..., 1] / sq
    H[..., 1, 0] = -d[..., 1] / q
    H[..., 1, 1] = d[..., 0] / q
    return H


def measurement_entries(sensor_x: np.ndarray, sensor_y: np.ndarray, theta: np.ndarray,
                        landmark_x: np.ndarray, landmark_y: np.ndarray,
                        out: np.ndarray | None = None) -> np.ndarray:
    """h(x, m) and H_m = dh/dm unpacked, from a sensor position computed once.

    The arithmetic of :func:`expected_measurement` and :func:`jacobian_landmark` (bitwise the same
    results) for callers that evaluate many (pose, landmark) pairs and use the entries, not stacked
    (..., 2) / (..., 2, 2) arrays (FastSLAM: particles x landmarks). Inputs broadcast: sensor
    position (sensor_x, sensor_y) from :func:`sensor_position`, robot heading theta, landmark
    (landmark_x, landmark_y). Returns (6, ...): range, bearing, H00, H01, H10, H11, written into
    ``out`` if given.
    """
    dx = np.subtract(landmark_x, sensor_x)
    dy = np.subtract(landmark_y, sensor_y)
    if out is None:
        out = np.empty((6, *np.broadcast_shapes(dx.shape, dy.shape, np.shape(theta))))
    q = dx * dx + dy * dy
    sq = np.sqrt(q, out=out[0, ...])
    b = np.arctan2(dy, dx, out=out[1, ...])
    wrap_angle(np.subtract(b, theta, out=b), out=b)
    np.divide(dx, sq, out=out[2, ...])
    np.divide(dy, sq, out=out[3, ...])
    np.divide(-dy, q, out=out[4, ...])
    np.divide(dx, q, out=out[5, ...])
    return out


def landmark_covariance_entries(
        z_range: np.ndarray, H00: np.ndarray, H01: np.ndarray, s00: np.ndarray, s01: np.ndarray,
        s11: np.ndarray, Q: np.ndarray, out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H_m Sigma H_m^T + Q from entries, for a symmetric landmark covariance Sigma.

    H_m has the structure of this model: with c, s = delta / sqrt(q) (= H00, H01) and
    r = sqrt(q) (the expected range), H_m = [[c, s], [-s / r, c / r]], so

        (H Sigma H^T)00 = c^2 s00 + 2 c s s01 + s^2 s11
        (H Sigma H^T)01 = (c s (s11 - s00) + (c^2 - s^2) s01) / r
        (H Sigma H^T)11 = (s^2 s00 - 2 c s s01 + c^2 s11) / r^2

    which takes about half the arithmetic of the general product (FastSLAM evaluates it for every
    particle and landmark each step); equal to it up to round-off. Inputs broadcast; Q (2, 2) is
    the measurement noise. Returns the entries 00, 01 (= 10) and 11, each (...), written into
    the three arrays ``out`` if given.
    """
    Q = np.asarray(Q, dtype=float)
    cc, ss, cs = H00 * H00, H01 * H01, H00 * H01
    if out is None:
        shape = np.broadcast_shapes(cc.shape, np.shape(s00))
        out = (np.empty(shape), np.empty(shape), np.empty(shape))
    t = cs * s01
    t += t  # 2 c s s01
    q00, q01, q11 = out
    np.multiply(cc, s00, out=q00)
    q00 += ss * s11
    q00 += t
    q00 += Q[0, 0]
    np.multiply(ss, s00, out=q11)
    q11 += cc * s11
    q11 -= t
    q11 /= z_range * z_range
    q11 += Q[1, 1]
    np.subtract(s11, s00, out=q01)
    q01 *= cs
    q01 += (cc - ss) * s01
    q01 /= z_range
    q01 += 0.5 * (Q[0, 1] + Q[1, 0])
    return q00, q01, q11


def inverse_measurement_entries(sensor_x: np.ndarray, sensor_y: np.ndarray, theta: np.ndarray,
                                z_range: np.ndarray, z_bearing: np.ndarray
                                ) -> tuple[np.ndarray, ...]:
    """h^-1(x, z) and J = dh^-1/dz unpacked, from a sensor position computed once.

    The arithmetic of :func:`inverse_measurement` and :func:`inverse_jacobian_measurement`
    (bitwise the same results); inputs broadcast as in :func:`measurement_entries`.
    Returns (landmark_x, landmark_y, J00, J01, J10, J11), each (...).
    """
    ang = theta + z_bearing
    c, s = np.cos(ang), np.sin(ang)
    return (sensor_x + z_range * c, sensor_y + z_range * s, c, -z_range * s, s, z_range * c)


def jacobian_pose(pose: np.ndarray, landmark: np.ndarray, offset: float) -> np.ndarray:
    """H_x = dh/dx, (..., 2, 3). The sensor offset enters through d(s)/d(theta)."""
    pose = np.asarray(pose, dtype=float)
    Hm = jacobian_landmark(pose, landmark, offset)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    # ds/dtheta = offset * (-sin, cos); dh/ds = -H_m
    ds_dtheta = offset * np.stack([-s, c], axis=-1)
    shape = np.broadcast_shapes(Hm.shape[:-2], pose.shape[:-1])
    H = np.empty((*shape, 2, 3))
    H[..., :, :2] = -Hm
    H[..., :, 2] = -np.einsum("...ij,...j->...i", Hm, ds_dtheta)
    H[..., 1, 2] -= 1.0
    return H


def inverse_measurement(pose: np.ndarray, z: np.ndarray, offset: float) -> np.ndarray:
    """h^-1(x, z): the landmark position that would produce z from pose x, (..., 2)."""
    pose = np.asarray(pose, dtype=float)
    z = np.asarray(z, dtype=float)
    ang = pose[..., 2] + z[..., 1]
    m = np.empty((*np.broadcast_shapes(pose.shape[:-1], z.shape[:-1]), 2))
    m[...] = sensor_position(pose, offset)
    m[..., 0] += z[..., 0] * np.cos(ang)
    m[..., 1] += z[..., 0] * np.sin(ang)
    return m


def inverse_jacobian_pose(pose: np.ndarray, z: np.ndarray, offset: float) -> np.ndarray:
    """d h^-1 / dx, (..., 2, 3)."""
    pose = np.asarray(pose, dtype=float)
    z = np.asarray(z, dtype=float)
    th = pose[..., 2]
    ang = th + z[..., 1]
    shape = np.broadcast_shapes(pose.shape[:-1], z.shape[:-1])
    J = np.zeros((*shape, 2, 3))
    J[..., 0, 0] = 1.0
    J[..., 1, 1] = 1.0
    J[..., 0, 2] = -offset * np.sin(th) - z[..., 0] * np.sin(ang)
    J[..., 1, 2] = offset * np.cos(th) + z[..., 0] * np.cos(ang)
    return J


def inverse_jacobian_measurement(pose: np.ndarray, z: np.ndarray, offset: float) -> np.ndarray:
    """d h^-1 / dz, (..., 2, 2)."""
    pose = np.asarray(pose, dtype=float)
    z = np.asarray(z, dtype=float)
    ang = pose[..., 2] + z[..., 1]
    shape = np.broadcast_shapes(pose.shape[:-1], z.shape[:-1])
    J = np.empty((*shape, 2, 2))
    J[..., 0, 0] = np.cos(ang)
    J[..., 1, 0] = np.sin(ang)
    J[..., 0, 1] = -z[..., 0] * np.sin(ang)
    J[..., 1, 1] = z[..., 0] * np.cos(ang)
    return J


def measurement_residual(z: np.ndarray, z_hat: np.ndarray) -> np.ndarray:
    """z - z_hat with the bearing difference wrapped to [-pi, pi), (..., 2)."""
    dz = np.asarray(z, dtype=float) - np.asarray(z_hat, dtype=float)
    return np.concatenate([dz[..., :1], wrap_angle(dz[..., 1:2])], axis=-1)


def gaussian_likelihood(dz: np.ndarray, S: np.ndarray) -> np.ndarray:
    """N(dz; 0, S) for 2-vectors: 1 / (2 pi sqrt(det S)) exp(-dz^T S^-1 dz / 2), (...)."""
    return np.exp(gaussian_log_likelihood(dz, S))


def gaussian_log_likelihood(dz: np.ndarray, S: np.ndarray) -> np.ndarray:
    """log N(dz; 0, S) for 2-vectors, computed with the closed-form 2x2 inverse, (...)."""
    return -0.5 * mahalanobis_squared(dz, S) - np.log(2.0 * np.pi) - 0.5 * np.log(_det2(S))


def mahalanobis_squared(dz: np.ndarray, S: np.ndarray) -> np.ndarray:
    """dz^T S^-1 dz for 2-vectors and 2x2 covariances, (...)."""
    S = np.asarray(S, dtype=float)
    dz = np.asarray(dz, dtype=float)
    det = _det2(S)
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    x, y = dz[..., 0], dz[..., 1]
    return (d * x * x - (b + c) * x * y + a * y * y) / det


def _det2(S: np.ndarray) -> np.ndarray:
    S = np.asarray(S, dtype=float)
    return S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
