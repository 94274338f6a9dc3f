"""NEES / NIS consistency tests and the particle pose moments."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from comparisons.metrics.monte_carlo import (
    monte_carlo_consistency,
    nees_consistency,
    nis_consistency,
    normalised_error_squared,
    particle_pose_moments,
    pose_error,
    pose_nees_consistency,
    single_run_consistency,
    step_nis,
)


def kalman_random_walk(rng: np.random.Generator, runs: int, steps: int, overconfidence: float = 1.0):
    """A 3-D random walk x_k = x_{k-1} + w_k (x, y, theta), w ~ N(0, W), measured directly,
    z_k = x_k + v_k, v ~ N(0, V), tracked by the exact Kalman filter: consistent by
    construction. ``overconfidence`` > 1 divides the covariances the filter reports (not the
    ones it runs with) by that factor. Returns truth, estimates, covariances (R, T, 3[, 3]) and
    the NIS (R, T) of the innovation's position part (x, y) with its 2 x 2 covariance, which is
    chi2(2) distributed like a range-bearing observation's."""
    W = np.diag([0.04, 0.09, 1e-4])
    V = np.diag([0.25, 0.16, 4e-4])
    H = np.eye(3)
    truth = np.zeros((runs, steps, 3))
    est = np.zeros((runs, steps, 3))
    covs = np.zeros((runs, steps, 3, 3))
    nis = np.zeros((runs, steps))
    for r in range(runs):
        x = np.zeros(3)
        x_hat, P = np.zeros(3), np.zeros((3, 3))
        for k in range(steps):
            x = x + rng.multivariate_normal(np.zeros(3), W)
            z = H @ x + rng.multivariate_normal(np.zeros(3), V)
            P = P + W
            S = H @ P @ H.T + V
            nu = z - H @ x_hat
            K = np.linalg.solve(S, H @ P).T
            x_hat = x_hat + K @ nu
            P = (np.eye(3) - K @ H) @ P
            P = 0.5 * (P + P.T)
            truth[r, k], est[r, k], covs[r, k] = x, x_hat, P / overconfidence
            nis[r, k] = nu[:2] @ np.linalg.solve(S[:2, :2] / overconfidence, nu[:2])
    return truth, est, covs, nis


@pytest.fixture(scope="module")
def random_walk():
    return kalman_random_walk(np.random.default_rng(2006), runs=30, steps=150)


@pytest.fixture(scope="module")
def overconfident_walk():
    return kalman_random_walk(np.random.default_rng(2007), runs=30, steps=150, overconfidence=2.0)


def test_normalised_error_squared_matches_the_quadratic_form():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(20, 3, 3))
    P = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(3)
    e = rng.normal(size=(20, 3))
    ref = np.array([ei @ np.linalg.inv(Pi) @ ei for ei, Pi in zip(e, P, strict=True)])
    assert np.allclose(normalised_error_squared(e, P), ref, rtol=1e-10)


def test_singular_or_indefinite_covariance_gives_nan_and_counts_as_outside():
    P = np.stack([np.eye(3), np.diag([1.0, 1.0, 0.0]), np.diag([1.0, -1.0, 1.0]),
                  np.full((3, 3), np.nan)])
    e = np.full((4, 3), 0.5)
    eps = normalised_error_squared(e, P)
    assert eps[0] == pytest.approx(0.75)
    assert np.all(np.isnan(eps[1:]))
    test = single_run_consistency(eps, 3)
    assert test.inside.tolist() == [True, False, False, False]
    assert test.share_inside == 0.25


def test_pose_error_wraps_the_heading():
    e = pose_error(np.array([[1.0, 2.0, np.pi - 0.1]]), np.array([[0.5, 2.5, -np.pi + 0.1]]))
    assert np.allclose(e, [[0.5, -0.5, -0.2]])


def test_bounds_are_those_of_the_run_average():
    test = monte_carlo_consistency(np.full((30, 4), 3.0), 3)
    lo, hi = chi2.ppf([0.025, 0.975], 90) / 30
    assert np.allclose(test.lower, lo) and np.allclose(test.upper, hi)
    one = single_run_consistency(np.array([0.1, 3.0, 9.5]), 3)
    assert np.allclose(one.lower, chi2.ppf(0.025, 3)) and np.allclose(one.upper, chi2.ppf(0.975, 3))
    assert one.inside.tolist() == [False, True, False]  # two-sided: too small is outside too


def test_unscored_entries_are_left_out():
    values = np.array([[3.0, np.nan, 1.0], [2.0, np.nan, np.nan]])
    scored = np.array([[True, False, True], [True, False, False]])
    test = monte_carlo_consistency(values, 3, scored=scored)
    assert test.runs.tolist() == [2, 0, 1]
    assert test.statistic[0] == pytest.approx(2.5) and test.statistic[2] == pytest.approx(1.0)
    assert test.lower[2] == pytest.approx(chi2.ppf(0.025, 3))
    assert not test.inside[1] and test.scored_steps == 2
    assert test.share_inside == 1.0
    # a scored NaN (no valid covariance) is outside, not left out
    assert monte_carlo_consistency(values, 3).share_inside == pytest.approx(1 / 3)


def test_consistent_random_walk_passes_the_monte_carlo_nees_test(random_walk):
    truth, est, covs, _ = random_walk
    test = pose_nees_consistency(est, covs, truth)
    assert test.scored_steps == truth.shape[1]
    assert test.share_inside >= 0.90
    # the same through the generic error interface
    assert nees_consistency(pose_error(est, truth), covs).share_inside == test.share_inside


def test_consistent_random_walk_passes_the_single_run_band(random_walk):
    truth, est, covs, _ = random_walk
    shares = [pose_nees_consistency(est[r:r + 1], covs[r:r + 1], truth[r]).share_inside
              for r in range(len(est))]
    assert np.mean(shares) == pytest.approx(0.95, abs=0.03)


def test_consistent_random_walk_passes_the_nis_test(random_walk):
    *_, nis = random_walk
    assert nis_consistency(nis).share_inside >= 0.90
    assert nis_consistency(nis[0]).share_inside == pytest.approx(0.95, abs=0.06)


def test_overconfident_filter_fails(overconfident_walk):
    truth, est, covs, nis = overconfident_walk
    assert pose_nees_consistency(est, covs, truth).share_inside < 0.5
    shares = [pose_nees_consistency(est[r:r + 1], covs[r:r + 1], truth[r]).share_inside
              for r in range(len(est))]
    assert np.mean(shares) < 0.9  # the one-run band is weaker, but still sees a factor of 2
    assert nis_consistency(nis).share_inside < 0.5


def test_missing_truth_steps_are_not_scored(random_walk):
    truth, est, covs, _ = random_walk
    gappy = truth.copy()
    gappy[:, :50] = np.nan
    test = pose_nees_consistency(est, covs, gappy)
    assert test.scored_steps == truth.shape[1] - 50
    assert np.all(test.runs[:50] == 0) and np.all(test.runs[50:] == len(est))


def test_step_nis_sums_each_steps_observations():
    sums, dof = step_nis(np.array([1.0, 2.0, 3.0, 4.0]), np.array([0, 2, 2, 4]))
    assert sums.tolist() == [3.0, 0.0, 7.0] and dof.tolist() == [4, 0, 4]
    with pytest.raises(ValueError, match="degrees of freedom"):
        monte_carlo_consistency(sums[None], dof)
    test = monte_carlo_consistency(sums[None], np.maximum(dof, 1), scored=(dof > 0)[None])
    assert test.scored_steps == 2 and test.lower[0] == pytest.approx(chi2.ppf(0.025, 4))


def test_particle_moments_match_the_weighted_sample():
    rng = np.random.default_rng(5)
    P = 4000
    mean = np.array([1.0, -2.0, np.pi - 0.05])  # the heading cloud straddles +-pi
    A = np.array([[0.3, 0.0, 0.0], [0.1, 0.2, 0.0], [0.0, 0.01, 0.1]])
    cov = A @ A.T
    poses = rng.multivariate_normal(mean, cov, size=P)
    poses[:, 2] = (poses[:, 2] + np.pi) % (2 * np.pi) - np.pi
    log_w = rng.normal(size=P) * 0.3 - 1000.0  # unnormalised, far from 0
    m, S = particle_pose_moments(poses, log_w)
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    unwrapped = poses.copy()
    unwrapped[:, 2] = np.where(unwrapped[:, 2] < 0, unwrapped[:, 2] + 2 * np.pi, unwrapped[:, 2])
    ref_mean = w @ unwrapped
    ref_cov = (unwrapped - ref_mean).T @ ((unwrapped - ref_mean) * w[:, None])
    assert np.allclose(m[:2], ref_mean[:2])
    assert m[2] == pytest.approx(ref_mean[2], abs=1e-3)
    assert np.allclose(S, ref_cov, atol=1e-5)
    assert np.allclose(S, cov, rtol=0.15, atol=2e-3)


def test_particle_moments_ignore_zero_weights_and_batch():
    poses = np.array([[[0.0, 0.0, 0.1], [2.0, 4.0, 0.3], [100.0, 100.0, 3.0]]])
    m, S = particle_pose_moments(poses, np.array([[0.0, 0.0, -np.inf]]))
    assert np.allclose(m, [[1.0, 2.0, 0.2]])
    assert np.allclose(S[0], np.outer([1.0, 2.0, 0.1], [1.0, 2.0, 0.1]))
