"""FastSLAM behind the estimator interface, on small synthetic logs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from comparisons.logs.log import CLUTTER, Log
from comparisons.metrics import ate
from comparisons.runner import run_estimator
from estimators import FastSLAMParams, make_estimator
from estimators.landmarks import COUNTER
from estimators.models import DifferentialDrive, RangeBearingSensor, circular_mean
from estimators.models import measurement as mm
from fastslam import (
    FastSLAM,
    correspondence_log_likelihood,
    jacobian_and_measurement_covariance,
)
from fastslam.estimator import _StepCache

# A robot driving (55, 62) mm per step circles (0, 1895) with a radius of about 1300 mm
# (one loop in about 140 steps); landmarks inside and outside its circle.
_CENTRE = np.array([0.0, 1895.0])
_ANGLES = np.radians(np.arange(0, 360, 45))
LANDMARKS = _CENTRE + np.where(np.arange(8)[:, None] % 2 == 0, 600.0, 2000.0) * np.column_stack(
    [np.cos(_ANGLES), np.sin(_ANGLES)])


def synthetic_log(steps: int = 150, seed: int = 0, clutter: float = 0.0,
                  max_range: float = 1800.0) -> Log:
    """A differential-drive robot on a circle among LANDMARKS; range-bearing detections with
    noise inside a +-90 deg field of view and ``max_range``; Poisson clutter with mean
    ``clutter`` per step."""
    rng = np.random.default_rng(seed)
    motion = DifferentialDrive(155.0, 0.02, 0.02)
    sensor = RangeBearingSensor(offset=30.0, sigma_range=30.0, sigma_bearing=0.03,
                                fov_min=-math.pi / 2, fov_max=math.pi / 2, max_range=max_range)
    controls = np.tile([55.0, 62.0], (steps, 1))
    controls[0] = 0.0
    pose = np.array([0.0, 600.0, 0.0])
    start = pose.copy()
    truth, obs, ids, starts = [], [], [], [0]
    for k in range(steps):
        u = motion.sample_controls(controls[k], 1, rng)[0]
        pose = motion.move(pose, u)
        truth.append(pose.copy())
        z_hat = mm.expected_measurement(pose, LANDMARKS, sensor.offset)
        seen = np.flatnonzero(sensor.in_field_of_view(z_hat))
        # the true noise is half the modelled one, as on the Lego log (the lecture's minimum
        # likelihood gates at a squared Mahalanobis distance of about 2.2)
        z = z_hat[seen] + rng.normal(size=(len(seen), 2)) * [0.5 * sensor.sigma_range,
                                                             0.5 * sensor.sigma_bearing]
        n_c = rng.poisson(clutter)
        # clutter well inside the view, so that it stays in view while it is being pruned
        zc = np.column_stack([rng.uniform(100, 0.7 * max_range, n_c),
                              rng.uniform(-1.0, 1.0, n_c)])
        obs.append(np.vstack([z, zc]))
        ids.append(np.concatenate([seen, np.full(n_c, CLUTTER)]))
        starts.append(starts[-1] + len(seen) + n_c)
    truth = np.array(truth)
    return Log(name="synthetic", length_unit="mm", timestamps=np.arange(steps, dtype=float),
               controls=controls, obs_start=np.array(starts), obs_z=np.vstack(obs),
               motion=motion, sensor=sensor, start_pose=start,
               start_cov=np.diag([1e-6, 1e-6, 1e-10]), truth_xy=truth[:, :2],
               truth_heading=truth[:, 2], truth_point="centre", landmarks=LANDMARKS,
               landmark_ids=np.arange(len(LANDMARKS)), truth_ids=np.concatenate(ids))


@pytest.fixture(scope="module")
def log() -> Log:
    return synthetic_log()


def mapping_params(log: Log, **overrides: object) -> FastSLAMParams:
    """Parameters with the minimum likelihood pinned at a squared Mahalanobis distance of 9
    (about the 99 % contour), whatever the default rule: the lecture's 2.2 suits the Lego log,
    whose noise constants are generous, but here it starts many duplicate landmarks."""
    sensor = log.sensor
    min_lik = math.exp(-4.5) / (2 * math.pi * sensor.sigma_range * sensor.sigma_bearing)
    return FastSLAMParams.from_log(log, min_likelihood=min_lik, **overrides)


def nearest_errors(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(estimated[:, None] - truth[None], axis=-1).min(axis=1)


def test_registered_and_maps_the_synthetic_world(log: Log) -> None:
    params = mapping_params(log, particles=50)
    trace = run_estimator(log, "fastslam", params, np.random.default_rng(1))
    final = trace.final
    assert len(final.landmarks) == len(LANDMARKS)
    assert np.all(nearest_errors(final.landmarks, LANDMARKS) < 100.0)
    assert ate(log.truth_point_of(trace.poses), log.truth_xy) < 60.0
    assert final.trajectory.shape == (log.num_steps, 3)
    assert final.associations.shape == (log.num_observations,)
    # the best particle's association sequence ends in its own map's ids
    assert set(final.associations[-10:]) <= set(final.landmark_ids.tolist())
    assert np.all(np.linalg.eigvalsh(final.landmark_covs) > 0)


@pytest.mark.parametrize("association", ["likelihood", "mahalanobis"])
def test_under_clutter_weights_stay_finite_and_counters_prune(association: str) -> None:
    log = synthetic_log(clutter=3.0, seed=2)
    spurious = {}
    for counters in (True, False):
        params = mapping_params(log, particles=30, association=association,
                                existence_counters=counters)
        est = make_estimator("fastslam", params, np.random.default_rng(0))
        for k in range(log.num_steps):
            est.predict(log.controls[k])
            est.correct(log.observations(k))
            assert np.all(np.isfinite(est.ps.log_weights))
            e = est.estimate()
            assert np.all(np.isfinite(e.pose)) and np.all(np.isfinite(e.pose_cov))
        final = est.finish()
        errors = nearest_errors(final.landmarks, LANDMARKS)
        spurious[counters] = int(np.sum(errors > 300.0))
        if counters:
            found = np.linalg.norm(final.landmarks[:, None] - LANDMARKS[None], axis=-1).min(0)
            assert np.sum(found < 150.0) >= len(LANDMARKS) - 1
    # clutter that stays in view is pruned; what leaves the view unconfirmed stays
    n_clutter = int(np.sum(log.truth_ids == CLUTTER))
    assert spurious[False] > 0.5 * n_clutter
    assert spurious[True] < 0.1 * n_clutter


def test_log_weights_survive_likelihoods_that_underflow(log: Log) -> None:
    # With a tiny minimum likelihood, observations 1500 mm too long still update landmarks, each
    # with a likelihood around exp(-300) or less; never resampled, the linear weights would underflow
    # to 0 within a few steps and normalising them would give NaN.
    params = FastSLAMParams.from_log(log, particles=20, min_likelihood=1e-300,
                                 resample_threshold=0.0)
    est = make_estimator("fastslam", params, np.random.default_rng(0))
    est.predict(log.controls[0])
    est.correct(log.observations(0))
    total_nis = 0.0
    for k in range(1, 5):
        est.predict(log.controls[k])
        z = log.observations(k) + np.array([1500.0, 0.0])
        res = est.correct(z)
        assert not np.any(res.is_new)
        assert np.all(np.isfinite(est.ps.log_weights))
        assert est.ps.weights().sum() == pytest.approx(1.0)
        total_nis += float(np.sum(res.nis))
    assert total_nis / 2 > 750  # exp(-750) is 0 in double precision
    assert np.all(np.isfinite(est.estimate().pose))


def test_candidates_are_the_landmarks_of_the_step_start() -> None:
    log = synthetic_log(steps=3)
    params = FastSLAMParams.from_log(log, particles=5)
    est = make_estimator("fastslam", params, np.random.default_rng(0))
    z = np.array([[800.0, 0.1], [800.0, 0.1]])
    est.predict(np.zeros(2))
    first = est.correct(z)
    # the second observation does not see the landmark the first one started in this step
    assert first.is_new.all() and first.landmark_ids[0] != first.landmark_ids[1]
    assert np.all(est.ps.active.sum(axis=1) == 2)
    est.predict(np.zeros(2))
    second = est.correct(z[:1])
    assert not second.is_new[0]
    assert np.all(est.ps.active.sum(axis=1) == 2)


def _counter_run(existence_counters: bool, z_steps: list[np.ndarray], heading: float = 0.0
                 ) -> list[int]:
    log = synthetic_log(steps=3)
    params = FastSLAMParams.from_log(log, particles=1, existence_counters=existence_counters,
                                 start_pose=np.array([0.0, 0.0, heading]))
    est = make_estimator("fastslam", params, np.random.default_rng(0))
    counts = []
    for z in z_steps:
        est.predict(np.zeros(2))
        est.correct(z)
        counts.append(len(est.estimate().landmarks))
    return counts


def test_existence_counters_prune_unconfirmed_landmarks() -> None:
    z = np.array([[800.0, 0.0]])
    none = np.zeros((0, 2))
    # new: 1; in view and unseen: 0 (kept), then -1 (removed after the step)
    assert _counter_run(True, [z, none, none, none]) == [1, 1, 0, 0]
    # seen again: 1 - 1 + 2 = 2, then it survives two unseen steps
    assert _counter_run(True, [z, z, none, none, none]) == [1, 1, 1, 1, 0]
    assert _counter_run(False, [z, none, none, none]) == [1, 1, 1, 1]


def test_existence_counters_spare_landmarks_out_of_view() -> None:
    log = synthetic_log(steps=3)
    params = FastSLAMParams.from_log(log, particles=1, start_pose=np.zeros(3))
    est = make_estimator("fastslam", params, np.random.default_rng(0))
    est.predict(np.zeros(2))
    est.correct(np.array([[800.0, 1.5]]))  # inside the +-90 deg view
    slot = np.flatnonzero(est.ps.active[0])[0]
    est.ps.means[0, slot] = [-800.0, 0.0]  # move it behind the robot, out of view
    for _ in range(4):
        est.predict(np.zeros(2))
        est.correct(np.zeros((0, 2)))
    assert len(est.estimate().landmarks) == 1
    assert est.ps.tracks[0, slot, COUNTER] == 1
    est.ps.means[0, slot] = [800.0, 0.0]  # back in view: now it counts down
    for _ in range(2):
        est.predict(np.zeros(2))
        est.correct(np.zeros((0, 2)))
    assert len(est.estimate().landmarks) == 0


def test_oracle_associations(log: Log) -> None:
    noisy = synthetic_log(clutter=2.0, seed=3)
    params = FastSLAMParams.from_log(noisy, particles=50)
    trace = run_estimator(noisy, "fastslam", params, np.random.default_rng(0), oracle=True)
    truth = noisy.truth_ids
    assoc = trace.final.associations
    assert np.all(assoc[truth == CLUTTER] == -1)
    assert np.all(trace.associations[truth == CLUTTER] == -1)
    # one landmark per true landmark along the best particle's lineage
    for t in np.unique(truth[truth >= 0]):
        assert len(np.unique(assoc[truth == t])) == 1
    assert len(np.unique(assoc[truth >= 0])) == len(np.unique(truth[truth >= 0]))
    assert np.all(nearest_errors(trace.final.landmarks, LANDMARKS) < 100.0)


def test_growth_by_doubling_changes_nothing(log: Log) -> None:
    runs = []
    for capacity in (1, 8):
        params = FastSLAMParams.from_log(log, particles=15,
                                     initial_capacity=capacity)
        est = FastSLAM(params, np.random.default_rng(4))
        for k in range(log.num_steps):
            est.predict(log.controls[k])
            est.correct(log.observations(k))
        runs.append((est.finish(), est.ps.capacity))
    (a, cap_a), (b, _) = runs
    assert cap_a >= 8 and cap_a & (cap_a - 1) == 0  # grew by doubling from 1
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    np.testing.assert_array_equal(a.associations, b.associations)


def test_finish_recovers_the_best_lineage(log: Log) -> None:
    params = FastSLAMParams.from_log(log, particles=12)
    est = FastSLAM(params, np.random.default_rng(5))
    P = params.particles
    paths = np.zeros((P, 0, 3))
    assoc = np.zeros((P, 0), dtype=int)
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        pre = est.ps.poses.copy()
        res = est.correct(log.observations(k))
        # forward path copying (what finish() avoids) with every particle's chosen ids
        chosen = est._choice_hist[-1].T
        paths_pre = np.concatenate([paths, pre[:, None]], axis=1)
        assoc_pre = np.concatenate([assoc, chosen], axis=1)
        np.testing.assert_array_equal(res.landmark_ids, chosen[est._last_best])
        paths, assoc = paths_pre[est._pending_parent], assoc_pre[est._pending_parent]
    final = est.finish()
    np.testing.assert_array_equal(final.trajectory, paths_pre[est._last_best])
    np.testing.assert_array_equal(final.associations, assoc_pre[est._last_best])
    assert np.any(np.any(paths_pre != paths_pre[:1], axis=(1, 2)))  # lineages differ


def test_single_particle_online_and_final_agree(log: Log) -> None:
    params = FastSLAMParams.from_log(log, particles=1)
    trace = run_estimator(log, "fastslam", params, np.random.default_rng(0))
    np.testing.assert_allclose(trace.final.trajectory, trace.poses)
    np.testing.assert_array_equal(trace.final.associations, trace.associations)
    assert np.all(trace.extras["choices"][np.isfinite(trace.extras["choices"])] == 1)
    assert np.allclose(trace.extras["top_share"][np.isfinite(trace.extras["top_share"])], 1.0)


def test_association_diversity_extras(log: Log) -> None:
    params = FastSLAMParams.from_log(log, particles=40)
    trace = run_estimator(log, "fastslam", params, np.random.default_rng(2))
    choices, share = trace.extras["choices"], trace.extras["top_share"]
    assert choices.shape == share.shape == (log.num_observations,)
    assert np.all(choices >= 1) and np.all(choices <= 40)
    assert np.all((share > 0) & (share <= 1 + 1e-12))
    assert np.all(share >= 1.0 / choices - 1e-12)  # the top choice has at least the average
    assert np.any(choices > 1)  # some observation is ambiguous somewhere in the run


@pytest.mark.parametrize(("threshold", "expected"), [(0.0, 0), (1.0, None)])
def test_resample_threshold(log: Log, threshold: float, expected: int | None) -> None:
    params = FastSLAMParams.from_log(log, particles=10, resample_threshold=threshold)
    trace = run_estimator(log, "fastslam", params, np.random.default_rng(0))
    n = trace.final.info["resampled_steps"]
    assert n == (log.num_steps if expected is None else expected)


def test_estimate_is_the_weighted_particle_mean(log: Log) -> None:
    params = FastSLAMParams.from_log(log, particles=30, resample_threshold=0.0)
    est = FastSLAM(params, np.random.default_rng(1))
    for k in range(20):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    w = est.ps.weights()
    assert w.std() > 0  # not resampled: the weights differ
    e = est.estimate()
    poses = est.ps.poses
    np.testing.assert_allclose(e.pose[:2], w @ poses[:, :2])
    assert e.pose[2] == pytest.approx(float(circular_mean(poses[:, 2], w)))
    r = poses - e.pose
    np.testing.assert_allclose(e.pose_cov, (w[:, None] * r).T @ r, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(e.samples, poses)
    best = int(np.argmax(w))
    ids, means, _ = est.ps.landmarks_of(best)
    np.testing.assert_array_equal(e.landmark_ids, ids)
    np.testing.assert_array_equal(e.landmarks, means)


def test_ids_are_stable_along_lineages_and_never_reused(log: Log) -> None:
    params = FastSLAMParams.from_log(log, particles=20)
    est = FastSLAM(params, np.random.default_rng(3))
    seen_max = -1
    positions: dict[int, np.ndarray] = {}
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        res = est.correct(log.observations(k))
        new_ids = res.landmark_ids[res.is_new]
        assert np.all(new_ids > seen_max) if len(new_ids) else True
        for p in range(20):
            ids = est.ps.ids[p, est.ps.active[p]]
            assert len(np.unique(ids)) == len(ids)
        e = est.estimate()
        for i, m in zip(e.landmark_ids, e.landmarks, strict=True):
            if i in positions:  # the same id is the same landmark, give or take an update
                assert np.linalg.norm(positions[i] - m) < 200.0
            positions[int(i)] = m
        seen_max = max(seen_max, int(est.ps.ids.max()))


def test_cached_scores_equal_the_public_likelihood(log: Log) -> None:
    params = FastSLAMParams.from_log(log, particles=7)
    est = FastSLAM(params, np.random.default_rng(0))
    for k in range(10):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    cache = _StepCache(est.ps, params.sensor.Q, params.sensor.offset)
    z = log.observations(10)[0]
    dr, db, d2, loglik = cache.score(z)
    U = est.ps.used
    ref = correspondence_log_likelihood(z, est.ps.poses[:, None, :], est.ps.means[:, :U],
                                        est.ps.covs[:, :U], params.sensor.Q, params.sensor.offset)
    on = est.ps.active[:, :U]
    np.testing.assert_allclose(loglik[on], ref[on], rtol=1e-10)
    assert np.all(np.isneginf(loglik[~on]))
    z_hat = mm.expected_measurement(est.ps.poses[:, None, :], est.ps.means[:, :U], 30.0)
    dz = mm.measurement_residual(z, z_hat)
    np.testing.assert_allclose(np.stack([dr, db], axis=-1), dz, rtol=1e-12, atol=1e-12)
    _, Ql = jacobian_and_measurement_covariance(est.ps.poses[:, None, :], est.ps.means[:, :U],
                                                est.ps.covs[:, :U], params.sensor.Q, 30.0)
    np.testing.assert_allclose(d2[on], mm.mahalanobis_squared(dz, Ql)[on], rtol=1e-10)


def test_randomness_comes_only_from_the_generator(log: Log) -> None:
    params = FastSLAMParams.from_log(log, particles=10)
    finals = []
    for global_seed in (1, 2):
        np.random.seed(global_seed)  # noqa: NPY002 - must not matter
        finals.append(run_estimator(log, "fastslam", params, np.random.default_rng(9)).final)
    np.testing.assert_array_equal(finals[0].trajectory, finals[1].trajectory)
    other = run_estimator(log, "fastslam", params, np.random.default_rng(10)).final
    assert not np.array_equal(finals[0].trajectory, other.trajectory)


def test_bad_parameters_are_rejected(log: Log) -> None:
    with pytest.raises(ValueError, match="association"):
        FastSLAM(FastSLAMParams.from_log(log, association="nearest"), np.random.default_rng(0))
    with pytest.raises(ValueError, match="resampling"):
        FastSLAM(FastSLAMParams.from_log(log, resampling="wheel"), np.random.default_rng(0))
    with pytest.raises(ValueError, match="particle"):
        FastSLAM(FastSLAMParams.from_log(log, particles=0), np.random.default_rng(0))


def test_empty_slots_never_win_even_on_the_sensor(log: Log) -> None:
    import warnings

    params = FastSLAMParams.from_log(log, particles=3)
    est = FastSLAM(params, np.random.default_rng(0))
    est.predict(np.zeros(2))
    est.correct(np.array([[800.0, 0.1]]))  # one landmark in slot 0 of every particle
    # an empty slot whose stale mean sits exactly on the sensor: range 0, H infinite
    est.ps.means[:, 1] = mm.sensor_position(est.ps.poses, params.sensor.offset)
    est.ps.used = 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = est.correct(np.array([[800.0, 0.1]]))
    assert not res.is_new[0]
    assert np.all(est.ps.active.sum(axis=1) == 1)
    assert np.all(np.isfinite(est.ps.means[:, 0]))


def test_landmark_ids_name_the_observation_that_started_them():
    """Particles that start a landmark from the same observation share its id, so a landmark
    seen again by every particle is one association choice, not one per particle."""
    import estimators.models as models
    from estimators import FastSLAMParams
    from fastslam import FastSLAM

    sensor = models.RangeBearingSensor(offset=0.0, sigma_range=0.1, sigma_bearing=0.02)
    params = FastSLAMParams(motion=models.OdometryIncrement(), sensor=sensor,
                        start_pose=np.zeros(3), start_cov=np.diag([1e-6, 1e-6, 1e-8]), particles=30,
                        min_likelihood=1e-3, existence_counters=False)
    est = FastSLAM(params, np.random.default_rng(0))
    z = np.array([[3.0, 0.2], [4.0, -0.5]])
    est.predict(np.zeros(3))
    first = est.correct(z)
    assert list(first.landmark_ids) == [0, 1] and first.is_new.all()
    assert np.all(first.extras["choices"] == 1)
    est.predict(np.zeros(3))
    again = est.correct(z)
    assert list(again.landmark_ids) == [0, 1] and not again.is_new.any()
    assert np.all(again.extras["choices"] == 1)
    assert np.allclose(again.extras["top_share"], 1.0)
