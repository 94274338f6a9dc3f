"""FastSLAM's landmark EKF: the reference table, broadcasting, Jacobians, filterpy agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators.models import measurement as mm
from fastslam import (
    correspondence_likelihood,
    expected_measurement,
    jacobian_and_measurement_covariance,
)
from fastslam.landmark_ekf import (
    ekf_update,
    inverse_2x2,
    matmul_2x2,
    new_landmark,
    sandwich,
)

OFFSET = 30.0
Q = np.diag([200.0**2, math.radians(15.0) ** 2])
POSE = np.array([-30.0, 0.0, 0.0])  # the scanner sits at the origin
LANDMARKS = np.array([[500.0, -500.0], [1000.0, 0.0], [2000.0, 0.0]])
COVS = np.array([np.diag([100.0**2, 100.0**2]), np.diag([100.0**2, 100.0**2]),
                 [[200.0**2, -(100.0**2)], [-(100.0**2), 200.0**2]]])


def sig(x: float, digits: int = 4) -> float:
    """x rounded to ``digits`` significant digits."""
    return float(f"{x:.{digits - 1}e}")


def assert_sig(actual: np.ndarray, expected: np.ndarray, digits: int = 4) -> None:
    for a, e in zip(np.ravel(actual), np.ravel(expected), strict=True):
        assert sig(a, digits) == sig(e, digits), (a, e)


def test_reference_expected_measurements() -> None:
    z_hat = expected_measurement(POSE, LANDMARKS, OFFSET)
    assert_sig(z_hat[:, 0], [707.10678, 1000.0, 2000.0])
    np.testing.assert_allclose(np.degrees(z_hat[:, 1]), [-45.0, 0.0, 0.0], atol=1e-9)


def test_reference_measurement_covariances() -> None:
    _, Ql = jacobian_and_measurement_covariance(POSE, LANDMARKS, COVS, Q, OFFSET)
    expected = np.array([[[50000.0, 0.0], [0.0, 0.0885389]],
                         [[50000.0, 0.0], [0.0, 0.0785389]],
                         [[80000.0, -5.0], [-5.0, 0.0785389]]])
    np.testing.assert_allclose(Ql[:2, 0, 1], 0.0, atol=1e-9)
    mask = np.abs(expected) > 0
    assert_sig(Ql[mask], expected[mask])


@pytest.mark.parametrize(("z", "expected"), [
    ((500.0 * math.sqrt(2.0), math.radians(-45.0)), (2.3920e-3, 2.1220e-5, 4.8263e-10)),
    ((1500.0, 0.0), (1.3664e-7, 2.0848e-4, 4.1909e-4)),
])
def test_reference_likelihoods(z: tuple[float, float], expected: tuple[float, ...]) -> None:
    w = correspondence_likelihood(np.array(z), POSE, LANDMARKS, COVS, Q, OFFSET)
    assert w.shape == (3,)
    assert_sig(w, expected)


def test_functions_broadcast_over_particles_and_landmarks() -> None:
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.normal(0, 50, 4), rng.normal(0, 50, 4), rng.uniform(-3, 3, 4)])
    lms = rng.normal(0, 1000, (4, 3, 2))
    covs = np.broadcast_to(np.diag([900.0, 400.0]), (4, 3, 2, 2))
    z = np.array([800.0, 0.4])
    w = correspondence_likelihood(z, poses[:, None, :], lms, covs, Q, OFFSET)
    H, Ql = jacobian_and_measurement_covariance(poses[:, None, :], lms, covs, Q, OFFSET)
    assert w.shape == (4, 3) and H.shape == Ql.shape == (4, 3, 2, 2)
    for p in range(4):
        for m in range(3):
            w1 = correspondence_likelihood(z, poses[p], lms[p, m], covs[p, m], Q, OFFSET)
            H1, Ql1 = jacobian_and_measurement_covariance(poses[p], lms[p, m], covs[p, m], Q,
                                                          OFFSET)
            assert w[p, m] == pytest.approx(float(w1), rel=1e-12)
            np.testing.assert_allclose(Ql[p, m], H1 @ covs[p, m] @ H1.T + Q, rtol=1e-12)
            np.testing.assert_allclose(Ql[p, m], Ql1, rtol=1e-12)


def test_likelihood_is_the_gaussian_density_with_wrapped_bearing() -> None:
    # A measured bearing just below +pi and an expected one just above -pi are close.
    pose = np.array([0.0, 0.0, 0.0])
    lm = np.array([-1000.0, -1.0])  # expected bearing about -pi + 0.001
    cov = np.diag([100.0, 100.0])
    z = np.array([1000.0, math.pi - 0.001])
    w = correspondence_likelihood(z, pose, lm, cov, Q, 0.0)
    _, Ql = jacobian_and_measurement_covariance(pose, lm, cov, Q, 0.0)
    dz = z - expected_measurement(pose, lm, 0.0)
    dz[1] = (dz[1] + math.pi) % (2 * math.pi) - math.pi
    ref = math.exp(-0.5 * dz @ np.linalg.solve(Ql, dz)) / (2 * math.pi * math.sqrt(np.linalg.det(Ql)))
    assert abs(dz[1]) < 0.01
    assert float(w) == pytest.approx(ref, rel=1e-10)


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        pose = np.array([rng.normal(0, 500), rng.normal(0, 500), rng.uniform(-math.pi, math.pi)])
        lm = pose[:2] + rng.uniform(200, 3000) * np.array(
            [math.cos(a := rng.uniform(-math.pi, math.pi)), math.sin(a)])
        H, _ = jacobian_and_measurement_covariance(pose, lm, np.eye(2), Q, OFFSET)
        eps = 1e-4
        num = np.zeros((2, 2))
        for j in range(2):
            d = np.zeros(2)
            d[j] = eps
            num[:, j] = mm.measurement_residual(expected_measurement(pose, lm + d, OFFSET),
                                                expected_measurement(pose, lm - d, OFFSET)) / (2 * eps)
        np.testing.assert_allclose(H, num, rtol=1e-6, atol=1e-10)


def test_new_landmark_inverts_the_measurement_and_its_jacobian() -> None:
    rng = np.random.default_rng(2)
    poses = np.column_stack([rng.normal(0, 500, 6), rng.normal(0, 500, 6),
                             rng.uniform(-3, 3, 6)])
    z = np.column_stack([rng.uniform(100, 3000, 6), rng.uniform(-2, 2, 6)])
    mean, cov = new_landmark(poses, z, Q, OFFSET)
    np.testing.assert_allclose(expected_measurement(poses, mean, OFFSET), z, rtol=1e-10)
    H, _ = jacobian_and_measurement_covariance(poses, mean, np.eye(2), Q, OFFSET)
    Hinv = np.linalg.inv(H)
    np.testing.assert_allclose(cov, Hinv @ Q @ np.swapaxes(Hinv, -1, -2), rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_2x2_helpers_match_numpy() -> None:
    rng = np.random.default_rng(3)
    A, B = rng.normal(size=(5, 4, 2, 2)), rng.normal(size=(5, 4, 2, 2))
    np.testing.assert_allclose(matmul_2x2(A, B), A @ B, rtol=1e-12)
    np.testing.assert_allclose(sandwich(A, B), A @ B @ np.swapaxes(A, -1, -2), rtol=1e-12)
    np.testing.assert_allclose(inverse_2x2(A), np.linalg.inv(A), rtol=1e-9)
    # broadcasting a single matrix against a stack
    np.testing.assert_allclose(sandwich(A, Q), A @ Q @ np.swapaxes(A, -1, -2), rtol=1e-12)


def _filterpy_update(pose: np.ndarray, mu: np.ndarray, cov: np.ndarray, z: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    ekf = ExtendedKalmanFilter(dim_x=2, dim_z=2)
    ekf.x = mu.reshape(2, 1).copy()
    ekf.P = cov.copy()
    ekf.R = Q.copy()
    ekf.update(z.reshape(2, 1),
               HJacobian=lambda x: mm.jacobian_landmark(pose, x.ravel(), OFFSET),
               Hx=lambda x: mm.expected_measurement(pose, x.ravel(), OFFSET).reshape(2, 1),
               residual=lambda a, b: mm.measurement_residual(a.ravel(), b.ravel()).reshape(2, 1))
    return ekf.x.ravel(), ekf.P


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-2000, 2000), y=st.floats(-2000, 2000), th=st.floats(-3.14, 3.14),
       rng_=st.floats(150, 3000), bearing=st.floats(-3.1, 3.1), sx=st.floats(10, 400),
       sy=st.floats(10, 400), rho=st.floats(-0.9, 0.9), dr=st.floats(-300, 300),
       db=st.floats(-0.4, 0.4))
def test_ekf_update_matches_filterpy_and_stays_pd(x: float, y: float, th: float, rng_: float,
                                                   bearing: float, sx: float, sy: float,
                                                   rho: float, dr: float, db: float) -> None:
    pose = np.array([x, y, th])
    mu = mm.inverse_measurement(pose, np.array([rng_, bearing]), OFFSET)
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    z_hat = expected_measurement(pose, mu, OFFSET)
    z = np.array([max(z_hat[0] + dr, 1.0), mm.wrap_angle(z_hat[1] + db)])
    H, Ql = jacobian_and_measurement_covariance(pose, mu, cov, Q, OFFSET)
    new_mu, new_cov = ekf_update(mu, cov, H, Ql, mm.measurement_residual(z, z_hat))
    ref_mu, ref_cov = _filterpy_update(pose, mu, cov, z)
    np.testing.assert_allclose(new_mu, ref_mu, rtol=1e-9, atol=1e-9 * np.abs(ref_mu).max())
    np.testing.assert_allclose(new_cov, ref_cov, rtol=1e-7, atol=1e-9 * np.abs(ref_cov).max())
    assert np.array_equal(new_cov, new_cov.T)
    assert np.all(np.linalg.eigvalsh(new_cov) > 0)
    assert np.all(np.diag(new_cov) <= np.diag(cov) * (1 + 1e-9))  # an update never adds doubt
