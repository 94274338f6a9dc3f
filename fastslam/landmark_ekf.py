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

    A density in 1 / (length unit * rad); compare it with ``SlamParams.min_likelihood``.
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


def measurement_covariance_entries(H: np.ndarray, landmark_cov: np.ndarray, Q: np.ndarray
                                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The entries (q00, q01, q10, q11), each (...), of Ql = H Sigma H^T + Q, unpacked: the
    filter's per-step scores need only these, not a stacked (..., 2, 2) array."""
    Q = np.asarray(Q, dtype=float)
    e = _sandwich(*_entries(H), *_entries(landmark_cov))
    return e[0] + Q[..., 0, 0], e[1] + Q[..., 0, 1], e[2] + Q[..., 1, 0], e[3] + Q[..., 1, 1]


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
               Q: np.ndarray, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One EKF update of landmarks, batched.

    mean (..., 2), cov (..., 2, 2): prior mu and Sigma; H (..., 2, 2); Ql (..., 2, 2) = H Sigma H^T
    + Q; Q (2, 2); dz (..., 2) = z - h(mu) with the bearing wrapped.
    Returns the posterior (mean (..., 2), cov (..., 2, 2)) with K = Sigma H^T Ql^-1,
    mu + K dz and the Joseph form (I - K H) Sigma (I - K H)^T + K Q K^T (the same as filterpy's
    ExtendedKalmanFilter; it equals (I - K H) Sigma in exact arithmetic but stays symmetric PD).
    """
    s = _entries(cov)
    h00, h01, h10, h11 = _entries(H)
    q00, q01, q10, q11 = _entries(Ql)
    det = q00 * q11 - q01 * q10
    pht = _mul(*s, h00, h10, h01, h11)  # Sigma H^T
    k00, k01, k10, k11 = _mul(*pht, q11 / det, -q01 / det, -q10 / det, q00 / det)
    dz = np.asarray(dz, dtype=float)
    dz0, dz1 = dz[..., 0], dz[..., 1]
    new_mean = np.asarray(mean, dtype=float) + np.stack(
        [k00 * dz0 + k01 * dz1, k10 * dz0 + k11 * dz1], axis=-1)
    m00, m01, m10, m11 = _mul(k00, k01, k10, k11, h00, h01, h10, h11)
    c = _sandwich(1.0 - m00, -m01, -m10, 1.0 - m11, *s)
    Qe = np.asarray(Q, dtype=float)
    n = _sandwich(k00, k01, k10, k11, Qe[..., 0, 0], Qe[..., 0, 1], Qe[..., 1, 0], Qe[..., 1, 1])
    off = 0.5 * (c[1] + n[1] + c[2] + n[2])  # symmetric by construction
    return new_mean, _pack(c[0] + n[0], off, off, c[3] + n[3])


def new_landmark(pose: np.ndarray, z: np.ndarray, Q: np.ndarray, sensor_offset: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Initialise landmarks from measurements: mean h^-1(pose, z) (..., 2) and covariance
    Hinv Q Hinv^T (..., 2, 2), where Hinv = dh^-1/dz = (dh/dlandmark)^-1 at the new landmark."""
    mean = mm.inverse_measurement(pose, z, sensor_offset)
    Hinv = mm.inverse_jacobian_measurement(pose, z, sensor_offset)
    cov = sandwich(Hinv, Q)
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))
