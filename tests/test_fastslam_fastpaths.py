"""FastSLAM's fast paths against the plain functions they replace in the hot loop.

The filter evaluates the measurement model, the landmark EKF and the association diversity on
unpacked or "entries first" arrays; every such path must give bitwise the same numbers as the
public functions (so a speed-up never changes a result), and each Jacobian matches finite
differences.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators.models import measurement as mm
from fastslam import expected_measurement, jacobian_and_measurement_covariance
from fastslam.estimator import (
    H00,
    I00,
    I01X2,
    I11,
    LM,
    LOG_NORM,
    N_PLANES,
    Q00,
    Q11,
    U_D2,
    U_DZ,
    U_HQ,
    U_LM,
    ZB,
    ZR,
    FastSLAM,
    _diversity,
    _score_entries,
    _sensor_planes,
    _StepCache,
)
from fastslam.landmark_ekf import (
    ekf_update,
    ekf_update_stacked,
    new_landmark,
    new_landmark_entries,
)
from fastslam.particles import ParticleSet

OFFSET = 30.0
Q = np.diag([200.0**2, math.radians(15.0) ** 2])


def random_scene(rng: np.random.Generator, P: int = 7, U: int = 5
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses (P, 3), landmarks (P, U, 2) 100..3000 away, SPD covariances (P, U, 2, 2)."""
    poses = np.column_stack([rng.normal(0, 500, P), rng.normal(0, 500, P),
                             rng.uniform(-math.pi, math.pi, P)])
    ang = rng.uniform(-math.pi, math.pi, (P, U))
    dist = rng.uniform(100, 3000, (P, U))
    lms = poses[:, None, :2] + dist[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    A = rng.normal(0, 80, (P, U, 2, 2))
    covs = A @ np.swapaxes(A, -1, -2) + 100.0 * np.eye(2)
    covs = 0.5 * (covs + np.swapaxes(covs, -1, -2))
    return poses, lms, covs


def test_measurement_entries_equal_the_model_bitwise() -> None:
    rng = np.random.default_rng(0)
    poses, lms, _ = random_scene(rng)
    s = mm.sensor_position(poses, OFFSET)
    e = mm.measurement_entries(s[:, 0:1], s[:, 1:2], poses[:, 2:3], lms[..., 0], lms[..., 1])
    z_hat = mm.expected_measurement(poses[:, None, :], lms, OFFSET)
    H = mm.jacobian_landmark(poses[:, None, :], lms, OFFSET)
    np.testing.assert_array_equal(e[0], z_hat[..., 0])
    np.testing.assert_array_equal(e[1], z_hat[..., 1])
    np.testing.assert_array_equal(np.moveaxis(e[2:6], 0, -1).reshape(H.shape), H)
    out = np.empty_like(e)
    assert mm.measurement_entries(s[:, 0:1], s[:, 1:2], poses[:, 2:3], lms[..., 0],
                                  lms[..., 1], out=out) is out
    np.testing.assert_array_equal(out, e)


def test_landmark_covariance_entries_equal_the_general_product() -> None:
    rng = np.random.default_rng(10)
    poses, lms, covs = random_scene(rng)
    H = mm.jacobian_landmark(poses[:, None, :], lms, OFFSET)
    r = mm.expected_measurement(poses[:, None, :], lms, OFFSET)[..., 0]
    Qf = np.array([[200.0**2, 3.0], [3.0, 0.26**2]])  # off-diagonal terms too
    ref = H @ covs @ np.swapaxes(H, -1, -2) + Qf
    q00, q01, q11 = mm.landmark_covariance_entries(r, H[..., 0, 0], H[..., 0, 1], covs[..., 0, 0],
                                                   covs[..., 0, 1], covs[..., 1, 1], Qf)
    scale = np.abs(ref).max(axis=(-1, -2))
    for got, want in ((q00, ref[..., 0, 0]), (q01, ref[..., 0, 1]), (q11, ref[..., 1, 1])):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13 * scale.max())
    out = (np.empty_like(r), np.empty_like(r), np.empty_like(r))
    got = mm.landmark_covariance_entries(r, H[..., 0, 0], H[..., 0, 1], covs[..., 0, 0],
                                         covs[..., 0, 1], covs[..., 1, 1], Qf, out=out)
    assert all(a is b for a, b in zip(got, out, strict=True))
    np.testing.assert_array_equal(out[1], q01)


def test_measurement_entries_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    poses, lms, _ = random_scene(rng, P=5, U=3)
    s = mm.sensor_position(poses, OFFSET)[:, None, :]
    th = poses[:, None, 2]
    e = mm.measurement_entries(s[..., 0], s[..., 1], th, lms[..., 0], lms[..., 1])
    eps = 1e-4
    for j, (dx, dy) in enumerate([(eps, 0.0), (0.0, eps)]):
        hi = mm.measurement_entries(s[..., 0], s[..., 1], th, lms[..., 0] + dx, lms[..., 1] + dy)
        lo = mm.measurement_entries(s[..., 0], s[..., 1], th, lms[..., 0] - dx, lms[..., 1] - dy)
        num_r = (hi[0] - lo[0]) / (2 * eps)
        num_b = mm.wrap_angle(hi[1] - lo[1]) / (2 * eps)
        np.testing.assert_allclose(e[2 + j], num_r, rtol=1e-6, atol=1e-10)  # H0j
        np.testing.assert_allclose(e[4 + j], num_b, rtol=1e-6, atol=1e-10)  # H1j


def test_inverse_measurement_entries_equal_the_model_and_finite_differences() -> None:
    rng = np.random.default_rng(2)
    poses = np.column_stack([rng.normal(0, 500, 9), rng.normal(0, 500, 9),
                             rng.uniform(-3, 3, 9)])
    z = np.column_stack([rng.uniform(100, 3000, 9), rng.uniform(-2, 2, 9)])
    s = mm.sensor_position(poses, OFFSET)
    e = mm.inverse_measurement_entries(s[:, 0], s[:, 1], poses[:, 2], z[:, 0], z[:, 1])
    np.testing.assert_array_equal(np.column_stack(e[:2]), mm.inverse_measurement(poses, z, OFFSET))
    J = mm.inverse_jacobian_measurement(poses, z, OFFSET)
    np.testing.assert_array_equal(np.stack(e[2:], -1).reshape(J.shape), J)
    eps = np.array([1e-3, 1e-7])
    for j in range(2):
        d = np.zeros(2)
        d[j] = eps[j]
        hi = mm.inverse_measurement_entries(s[:, 0], s[:, 1], poses[:, 2], *(z + d).T)
        lo = mm.inverse_measurement_entries(s[:, 0], s[:, 1], poses[:, 2], *(z - d).T)
        np.testing.assert_allclose(e[2 + j], (hi[0] - lo[0]) / (2 * eps[j]), rtol=1e-6)
        np.testing.assert_allclose(e[4 + j], (hi[1] - lo[1]) / (2 * eps[j]), rtol=1e-6)


def test_new_landmark_entries_equal_new_landmark_bitwise() -> None:
    rng = np.random.default_rng(3)
    poses = np.column_stack([rng.normal(0, 500, 8), rng.normal(0, 500, 8),
                             rng.uniform(-3, 3, 8)])
    z = np.column_stack([rng.uniform(100, 3000, 8), rng.uniform(-2, 2, 8)])
    mean, cov = new_landmark(poses, z, Q, OFFSET)
    s = _sensor_planes(poses, OFFSET)
    e = new_landmark_entries(*s, z[:, 0], z[:, 1], Q)
    np.testing.assert_array_equal(np.column_stack(e[:2]), mean)
    np.testing.assert_array_equal(np.stack(e[2:], -1).reshape(cov.shape), cov)


def _textbook_ekf(mu, cov, H, Ql, dz):
    """The reference's landmark EKF in plain numpy: K = Sigma H^T Ql^-1, mu + K dz,
    (I - K H) Sigma."""
    K = cov @ np.swapaxes(H, -1, -2) @ np.linalg.inv(Ql)
    new_cov = (np.eye(2) - K @ H) @ cov
    return mu + (K @ dz[..., None])[..., 0], new_cov


def _joseph(cov, H, K, Q):
    A = np.eye(2) - K @ H
    return A @ cov @ np.swapaxes(A, -1, -2) + K @ Q @ np.swapaxes(K, -1, -2)


def test_stacked_ekf_update_is_the_textbook_update() -> None:
    rng = np.random.default_rng(4)
    poses, lms, covs = random_scene(rng, P=6, U=4)
    H, Ql = jacobian_and_measurement_covariance(poses[:, None, :], lms, covs, Q, OFFSET)
    dz = rng.normal(0, 1, (6, 4, 2)) * [150.0, 0.2]
    ref_mu, ref_cov = _textbook_ekf(lms, covs, H, Ql, dz)
    mu, cov = ekf_update(lms, covs, H, Ql, dz)
    np.testing.assert_allclose(mu, ref_mu, rtol=1e-12)
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-12, atol=1e-12 * np.abs(ref_cov).max())
    np.testing.assert_array_equal(cov, np.swapaxes(cov, -1, -2))  # exactly symmetric
    assert (np.linalg.eigvalsh(cov) > 0).all()
    # filterpy's Joseph form is the same update in exact arithmetic
    K = covs @ np.swapaxes(H, -1, -2) @ np.linalg.inv(Ql)
    np.testing.assert_allclose(cov, _joseph(covs, H, K, Q), rtol=1e-9,
                               atol=1e-12 * np.abs(ref_cov).max())
    # the hot path's layout: entries first, written into a (6, K) buffer
    K = 24
    prior = np.concatenate([lms.reshape(K, 2).T, covs.reshape(K, 4).T])
    out = np.empty((6, K))
    ekf_update_stacked(prior[0:2], prior[2:6].reshape(2, 2, K),
                       np.moveaxis(H.reshape(K, 2, 2), 0, -1),
                       np.moveaxis(Ql.reshape(K, 2, 2), 0, -1), dz.reshape(K, 2).T, out=out)
    np.testing.assert_array_equal(out[0:2].T, mu.reshape(K, 2))
    np.testing.assert_array_equal(out[2:6].T, cov.reshape(K, 4))


def test_score_planes_equal_the_public_functions() -> None:
    rng = np.random.default_rng(5)
    poses, lms, covs = random_scene(rng)
    P, U = lms.shape[:2]
    lm = np.concatenate([np.moveaxis(lms, -1, 0), np.moveaxis(covs.reshape(P, U, 4), -1, 0)])
    sensor = np.repeat(_sensor_planes(poses, OFFSET), U, axis=1).reshape(3, P, U)
    e = _score_entries(sensor, lm, Q)
    assert e.shape == (N_PLANES, P, U)
    z_hat = expected_measurement(poses[:, None, :], lms, OFFSET)
    H, Ql = jacobian_and_measurement_covariance(poses[:, None, :], lms, covs, Q, OFFSET)
    np.testing.assert_array_equal(np.moveaxis(e[ZR:ZB + 1], 0, -1), z_hat)
    np.testing.assert_array_equal(np.moveaxis(e[H00:H00 + 4], 0, -1), H.reshape(P, U, 4))
    # Ql from the model's H structure (measurement.landmark_covariance_entries): round-off apart
    np.testing.assert_allclose(np.moveaxis(e[Q00:Q11 + 1], 0, -1), Ql.reshape(P, U, 4),
                               rtol=1e-12, atol=1e-12 * np.abs(Ql).max())
    np.testing.assert_array_equal(e[Q00 + 1], e[Q00 + 2])  # exactly symmetric
    sym = 0.5 * (Ql + np.swapaxes(Ql, -1, -2))
    inv = np.linalg.inv(sym)
    np.testing.assert_allclose(e[I00], inv[..., 0, 0], rtol=1e-10)
    np.testing.assert_allclose(e[I01X2], 2 * inv[..., 0, 1], rtol=1e-10)
    np.testing.assert_allclose(e[I11], inv[..., 1, 1], rtol=1e-10)
    np.testing.assert_allclose(e[LOG_NORM], -np.log(2 * np.pi) - 0.5 * np.log(np.linalg.det(sym)),
                               rtol=1e-12)


def _particles(rng: np.random.Generator, P: int = 6, M: int = 4) -> ParticleSet:
    ps = ParticleSet.create(rng.normal(0, 100, (P, 3)), capacity=M)
    ps.lm[...] = rng.normal(0, 1, ps.lm.shape)
    ps.tracks[...] = rng.integers(-1, 5, (P, M, 3))
    ps.active[...] = rng.random((P, M)) < 0.6
    ps.ids[...] = np.where(ps.active, rng.integers(0, 50, (P, M)), -1)
    ps.used = M
    return ps


def test_particle_means_and_covariances_are_writable_views() -> None:
    ps = _particles(np.random.default_rng(6))
    ps.means[2, 1] = [5.0, 6.0]
    ps.covs[3, 0] = [[1.0, 2.0], [3.0, 4.0]]
    np.testing.assert_array_equal(ps.lm[:, 2, 1][:2], [5.0, 6.0])
    np.testing.assert_array_equal(ps.lm[2:, 3, 0], [1.0, 2.0, 3.0, 4.0])
    flat = np.array([2 * ps.capacity + 1, 3 * ps.capacity + 0])
    np.testing.assert_array_equal(ps.entries_at(flat)[:, 0], [5.0, 6.0, *ps.lm[2:, 2, 1]])
    ps.set_entries(flat, np.arange(12.0).reshape(6, 2))
    np.testing.assert_array_equal(ps.means[3, 0], [1.0, 3.0])
    np.testing.assert_array_equal(ps.covs[2, 1], [[4.0, 6.0], [8.0, 10.0]])


def test_take_and_grow_keep_every_particle_array_consistent() -> None:
    ps = _particles(np.random.default_rng(7))
    index = np.array([0, 0, 3, 5, 5, 5])
    before = {k: getattr(ps, k).copy() for k in ("poses", "means", "covs", "tracks",
                                                 "active", "ids")}
    ps.take(index)
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(ps, k), v[index], err_msg=k)
    np.testing.assert_allclose(ps.weights(), 1 / 6)
    M = ps.capacity
    ps.grow()
    assert ps.capacity == 2 * M
    for k in ("means", "covs", "tracks", "active", "ids"):
        np.testing.assert_array_equal(getattr(ps, k)[:, :M], before[k][index], err_msg=k)
    assert not ps.active[:, M:].any() and np.all(ps.ids[:, M:] == -1)
    ids, means, covs = ps.landmarks_of(2)
    on = before["active"][3]
    np.testing.assert_array_equal(ids, before["ids"][3, on])
    np.testing.assert_array_equal(means, before["means"][3, on])
    np.testing.assert_array_equal(covs, before["covs"][3, on])


def _reference_diversity(values: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    choices, top = np.zeros(len(values)), np.zeros(len(values))
    for i, v in enumerate(values):
        _, inverse = np.unique(v, return_inverse=True)
        share = np.bincount(inverse.reshape(-1), weights=w)
        choices[i], top[i] = len(share), share.max()
    return choices, top


@pytest.mark.parametrize("spread", [5, 100_000])  # the binned path and the sort-based one
def test_diversity_equals_unique_and_bincount(spread: int) -> None:
    rng = np.random.default_rng(8)
    P = 200
    values = rng.choice(np.array([-1, 0, 3, spread, spread + 1]), size=(4, P))
    w = rng.random(P) ** 8
    w[:10] = 0.0  # underflowed weights still count as a choice
    w /= w.sum()
    choices, top = _diversity(values, w)
    ref_choices, ref_top = _reference_diversity(values, w)
    np.testing.assert_array_equal(choices, ref_choices)
    np.testing.assert_array_equal(top, ref_top)
    assert _diversity(np.zeros((0, P), dtype=np.int64), w)[0].shape == (0,)


def test_refreshed_cache_equals_a_fresh_one() -> None:
    """After an update, the refreshed cache entries are the ones a new cache would compute."""
    from estimators import FastSLAMParams
    from estimators.models import OdometryIncrement, RangeBearingSensor

    sensor = RangeBearingSensor(offset=OFFSET, sigma_range=200.0, sigma_bearing=0.26)
    params = FastSLAMParams(motion=OdometryIncrement(), sensor=sensor, start_pose=np.zeros(3),
                        start_cov=np.diag([100.0, 100.0, 1e-3]), particles=9,
                        min_likelihood=1e-3)
    est = FastSLAM(params, np.random.default_rng(9))
    est.predict(np.zeros(3))
    est.correct(np.array([[1000.0, 0.2], [1500.0, -0.4]]))
    ps = est.ps
    cache = _StepCache(ps, sensor.Q, OFFSET)
    rows = np.arange(9)
    slots = np.zeros(9, dtype=int)
    f = rows * cache.size + slots
    z = np.array([1010.0, 0.21])
    _, _, d2, _ = cache.score(z)
    g = cache.update_inputs(f)
    np.testing.assert_array_equal(g[U_D2], d2.ravel()[f])
    post = est._update_slots(rows, slots, z, g[U_DZ], g[U_HQ], g[U_LM])
    cache.store(f, rows, post)
    cache.write_back(ps)
    np.testing.assert_array_equal(ps.lm[:, rows, slots], post)
    fresh = _StepCache(ps, sensor.Q, OFFSET)
    np.testing.assert_array_equal(cache.e[:LM + 6], fresh.e[:LM + 6])
