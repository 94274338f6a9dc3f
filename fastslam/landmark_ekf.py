"""The per-landmark EKF of FastSLAM 1.0, broadcasting over leading dimensions.

Every function here wraps the project's one measurement model
(:mod:`estimators.models.measurement`); nothing re-derives h or its Jacobians.

Shapes (leading dimensions ``...`` broadcast, e.g. particles x landmarks):
    pose          (..., 3)     robot centre (x, y, theta)
    landmark      (..., 2)     landmark mean mu
    landmark_cov  (..., 2, 2)  landmark covariance Sigma
    Q             (2, 2)       measurement noise diag(sigma_r^2, sigma_bearing^2) (or (..., 2, 2))
    z             (..., 2)     measurement (range, bearing)
    H             (..., 2, 2)  dh/dlandmark
    Ql            (..., 2, 2)  innovation covariance H Sigma H^T + Q
"""

from __future__ import annotations

import numpy as np

from estimators.models import measurement as mm


def expected_measurement(pose: np.ndarray, landmark: np.ndarray, sensor_offset: float
                         ) -> np.ndarray:
    """z_hat = h(pose, landmark): expected (range, bearing), (..., 2)."""
    return mm.expected_measurement(pose, landmark, sensor_offset)


def jacobian_and_measurement_covariance(pose: np.ndarray, landmark: np.ndarray,
                                        landmark_cov: np.ndarray, Q: np.ndarray,
                                        sensor_offset: float) -> tuple[np.ndarray, np.ndarray]:
    """(H, Ql): H = dh/dlandmark (..., 2, 2) and Ql = H Sigma H^T + Q (..., 2, 2)."""
    H = mm.jacobian_landmark(pose, landmark, sensor_offset)
    return H, sandwich(H, landmark_cov) + np.asarray(Q)


def correspondence_log_likelihood(z: np.ndarray, pose: np.ndarray, landmark: np.ndarray,
                                  landmark_cov: np.ndarray, Q: np.ndarray, sensor_offset: float
                                  ) -> np.ndarray:
    """log N(z - h(pose, landmark); 0, Ql), bearing residual wrapped, (...)."""
    z_hat = expected_measurement(pose, landmark, sensor_offset)
    _, Ql = jacobian_and_measurement_covariance(pose, landmark, landmark_cov, Q, sensor_offset)
    return mm.gaussian_log_likelihood(mm.measurement_residual(z, z_hat), Ql)


def correspondence_likelihood(z: np.ndarray, pose: np.ndarray, landmark: np.ndarray,
                              landmark_cov: np.ndarray, Q: np.ndarray, sensor_offset: float
                              ) -> np.ndarray:
    """w = 1 / (2 pi sqrt(det Ql)) exp(-dz^T Ql^-1 dz / 2) with dz = z - h (bearing wrapped), (...).

    A density in 1 / (length unit * rad); compare it with ``EstimatorParams.min_likelihood``.
    """
    return np.exp(correspondence_log_likelihood(z, pose, landmark, landmark_cov, Q,
                                                sensor_offset))


# Closed-form 2x2 products on the four entries: numpy's batched matmul on (..., 2, 2) stacks is
# several times slower than elementwise arithmetic, and these run over particles x landmarks.
def _entries(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    A = np.asarray(A, dtype=float)
    return A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]


def _pack(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    parts = [a, b, c, d]
    if len({np.shape(x) for x in parts}) > 1:
        parts = np.broadcast_arrays(*parts)
    return np.stack(parts, axis=-1).reshape(*np.shape(parts[0]), 2, 2)


def _mul(a, b, c, d, e, f, g, h):  # [a b; c d] @ [e f; g h]
    return a * e + b * g, a * f + b * h, c * e + d * g, c * f + d * h


def _sandwich(a, b, c, d, s00, s01, s10, s11):  # A S A^T
    t00, t01, t10, t11 = _mul(a, b, c, d, s00, s01, s10, s11)
    return t00 * a + t01 * b, t00 * c + t01 * d, t10 * a + t11 * b, t10 * c + t11 * d


def matmul_2x2(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B for 2x2 matrices (..., 2, 2), broadcasting."""
    return _pack(*_mul(*_entries(A), *_entries(B)))


def sandwich(A: np.ndarray, S: np.ndarray) -> np.ndarray:
    """A S A^T for 2x2 matrices (..., 2, 2), broadcasting."""
    return _pack(*_sandwich(*_entries(A), *_entries(S)))


def inverse_2x2(S: np.ndarray) -> np.ndarray:
    """Closed-form inverse of 2x2 matrices (..., 2, 2)."""
    a, b, c, d = _entries(S)
    det = a * d - b * c
    return _pack(d / det, -b / det, -c / det, a / det)


def ekf_update(mean: np.ndarray, cov: np.ndarray, H: np.ndarray, Ql: np.ndarray,
               dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One EKF update of landmarks, batched.

    mean (..., 2), cov (..., 2, 2): prior mu and Sigma (symmetric); H (..., 2, 2); Ql (..., 2, 2)
    = H Sigma H^T + Q; dz (..., 2) = z - h(mu) with the bearing wrapped.
    Returns the posterior (mean (..., 2), cov (..., 2, 2)) with K = Sigma H^T Ql^-1: mu + K dz
    and the reference's (I - K H) Sigma, symmetrised. filterpy's ExtendedKalmanFilter uses the
    Joseph form, equal in exact arithmetic; ``slam-compare validate-ekf`` measures the
    difference (about 1e-15 relative on the Lego log).
    """
    arrays = [np.asarray(a, dtype=float) for a in (mean, cov, H, Ql, dz)]
    lead = np.broadcast_shapes(arrays[0].shape[:-1], arrays[4].shape[:-1],
                               *(a.shape[:-2] for a in arrays[1:4]))
    # entries first: vectors (2, ...), matrices (2, 2, ...)
    m, d = (np.moveaxis(np.broadcast_to(a, (*lead, 2)), -1, 0) for a in (arrays[0], arrays[4]))
    S, Hm, Qlm = (np.moveaxis(np.broadcast_to(a, (*lead, 2, 2)), (-2, -1), (0, 1))
                  for a in arrays[1:4])
    new_mean, new_cov = ekf_update_stacked(m, S, Hm, Qlm, d)
    return (np.ascontiguousarray(np.moveaxis(new_mean, 0, -1)),
            np.ascontiguousarray(np.moveaxis(new_cov, (0, 1), (-2, -1))))


def ekf_update_stacked(mean: np.ndarray, cov: np.ndarray, H: np.ndarray, Ql: np.ndarray,
                       dz: np.ndarray, out: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ekf_update` on "entries first" stacks (the filter's hot path).

    mean (2, ...), cov (2, 2, ...), H (2, 2, ...), Ql (2, 2, ...), dz (2, ...) (trailing
    dimensions broadcast). Returns the posterior (mean (2, ...), cov (2, 2, ...)); with ``out``
    (6, ...) the posterior is written into its rows (mean x, mean y, Sigma00, Sigma01, Sigma10,
    Sigma11) and returned as views of it.

    The arithmetic runs on the entries one by one (``_mul``): on the filter's 1-D rows that is
    faster than broadcasting (2, 2, ...) stacks.
    """
    q00, q01, q10, q11 = Ql[0, 0], Ql[0, 1], Ql[1, 0], Ql[1, 1]
    det = q00 * q11 - q01 * q10
    h = (H[0, 0], H[0, 1], H[1, 0], H[1, 1])
    s = (cov[0, 0], cov[0, 1], cov[1, 0], cov[1, 1])
    # K = Sigma H^T Ql^-1
    sht = _mul(*s, h[0], h[2], h[1], h[3])
    k = _mul(*sht, q11 / det, -q01 / det, -q10 / det, q00 / det)
    if out is None:
        out = np.empty((6, *np.broadcast_shapes(mean.shape[1:], k[0].shape)))
    np.add(mean[0], k[0] * dz[0] + k[1] * dz[1], out=out[0, ...])
    np.add(mean[1], k[2] * dz[0] + k[3] * dz[1], out=out[1, ...])
    # (I - K H) Sigma = Sigma - K (Sigma H^T)^T, Sigma symmetric; symmetrised
    np.subtract(s[0], k[0] * sht[0] + k[1] * sht[1], out=out[2, ...])
    off = (s[1] - (k[0] * sht[2] + k[1] * sht[3])) + (s[2] - (k[2] * sht[0] + k[3] * sht[1]))
    np.multiply(off, 0.5, out=out[3, ...])
    out[4, ...] = out[3, ...]
    np.subtract(s[3], k[2] * sht[2] + k[3] * sht[3], out=out[5, ...])
    return out[0:2], out[2:6].reshape(2, 2, *out.shape[1:])


def new_landmark(pose: np.ndarray, z: np.ndarray, Q: np.ndarray, sensor_offset: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Initialise landmarks from measurements: mean h^-1(pose, z) (..., 2) and covariance
    Hinv Q Hinv^T (..., 2, 2), where Hinv = dh^-1/dz = (dh/dlandmark)^-1 at the new landmark."""
    pose = np.asarray(pose, dtype=float)
    z = np.asarray(z, dtype=float)
    s = mm.sensor_position(pose, sensor_offset)
    e = new_landmark_entries(s[..., 0], s[..., 1], pose[..., 2], z[..., 0], z[..., 1], Q)
    parts = np.broadcast_arrays(*e)
    return np.stack(parts[:2], axis=-1), _pack(*parts[2:])


def new_landmark_entries(sensor_x, sensor_y, theta, z_range, z_bearing, Q: np.ndarray
                         ) -> tuple[np.ndarray, ...]:
    """:func:`new_landmark` on unpacked entries, each (...): sensor position (sensor_x,
    sensor_y) (``measurement.sensor_position``), robot heading, measurement (range, bearing).
    Returns the mean and covariance entries (m0, m1, c00, c01, c10, c11)."""
    m0, m1, *J = mm.inverse_measurement_entries(sensor_x, sensor_y, theta, z_range, z_bearing)
    c00, c01, c10, c11 = _sandwich(*J, *_entries(Q))
    return m0, m1, 0.5 * (c00 + c00), 0.5 * (c01 + c10), 0.5 * (c10 + c01), 0.5 * (c11 + c11)
