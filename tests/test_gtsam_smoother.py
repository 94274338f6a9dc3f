"""Tests of the GTSAM smoother (estimators/gtsam_smoother.py).

Frames and Jacobians are checked against finite differences of GTSAM's own Pose2 operations;
the bearing-range factor against the shared measurement model; association, the oracle mode and
failure recovery on small synthetic logs built here; the Lego log when it is available.
"""

from __future__ import annotations

import math
import re

import gtsam
import numpy as np
import pytest
from conftest import SHARED_DATA as DATA
from conftest import require
from finite_differences import numeric_jacobian
from gtsam.symbol_shorthand import L, X

import estimators.gtsam_smoother as gs
from comparisons.harness import LogSpec, build_log
from comparisons.logs.log import CLUTTER, Log
from comparisons.runner import run_estimator
from estimators import GtsamParams
from estimators.association import chi2_gate
from estimators.models import (
    DifferentialDrive,
    OdometryIncrement,
    RangeBearingSensor,
    expected_measurement,
    measurement_residual,
    wrap_angle,
)

OFFSET = 30.0


def pose2(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def pose_vec(P: gtsam.Pose2) -> np.ndarray:
    return np.array([P.x(), P.y(), P.theta()])


# --- frames and Jacobians -----------------------------------------------------------------
@pytest.mark.parametrize("theta", [0.0, 0.7, -2.5, 3.1])
def test_body_to_world_matches_retract(theta):
    P = gtsam.Pose2(1.0, -2.0, theta)
    J = numeric_jacobian(lambda xi: pose_vec(P.retract(xi)), np.zeros(3))
    np.testing.assert_allclose(gs.body_to_world(theta), J, atol=1e-8)


@pytest.mark.parametrize("pose", [(1850.0, 1897.0, math.radians(213.0)), (-3.0, 4.0, 0.4)])
def test_robot_world_to_sensor_tangent(pose):
    pose = np.array(pose)
    S0 = gs.sensor_pose(pose, OFFSET)

    def xi(delta):
        return gtsam.Pose2.Logmap(S0.between(gs.sensor_pose(pose + delta, OFFSET)))

    J = numeric_jacobian(xi, np.zeros(3))
    np.testing.assert_allclose(gs.robot_world_to_sensor_tangent(pose[2], OFFSET), J, atol=1e-6)


@pytest.mark.parametrize("pose", [(100.0, -50.0, 2.0), (0.0, 0.0, -1.0)])
def test_sensor_tangent_to_robot_world(pose):
    pose = np.array(pose)
    S = gs.sensor_pose(pose, OFFSET)
    np.testing.assert_allclose(gs.robot_pose(S, OFFSET), pose, atol=1e-9)

    def delta(eta):
        d = gs.robot_pose(S.retract(eta), OFFSET) - pose
        return np.concatenate([d[:2], wrap_angle(d[2:])])

    J = numeric_jacobian(delta, np.zeros(3))
    np.testing.assert_allclose(gs.sensor_tangent_to_robot_world(pose[2], OFFSET), J, atol=1e-6)


MOTIONS = [
    (DifferentialDrive(155.0, 0.35, 0.6), np.array([40.0, 55.0])),     # turning left
    (DifferentialDrive(155.0, 0.35, 0.6), np.array([30.0, 30.0])),     # straight
    (DifferentialDrive(155.0, 0.35, 0.6), np.array([-20.0, 25.0])),    # turning on the spot
    (OdometryIncrement(), np.array([0.3, 0.05, 0.9])),
]


@pytest.mark.parametrize(("motion", "u"), MOTIONS)
def test_odometry_jacobian_is_dxi_du(motion, u):
    """The Between factor's error is Logmap(dS_measured^-1 dS_true): its derivative in u."""
    dS, _ = gs.odometry_factor_terms(motion, u, OFFSET, (0.0, 0.0))

    def xi(v):
        dS_v, _ = gs.odometry_factor_terms(motion, v, OFFSET, (0.0, 0.0))
        return gtsam.Pose2.Logmap(dS.between(dS_v))

    J = numeric_jacobian(xi, u, eps=1e-5)
    np.testing.assert_allclose(gs.odometry_jacobian(motion, u, OFFSET), J, atol=1e-7)


@pytest.mark.parametrize(("motion", "u"), MOTIONS)
def test_odometry_increment_is_sensor_motion(motion, u):
    """dS is the motion of the sensor between the robot poses x and g(x, u)."""
    x = np.array([10.0, -4.0, 0.8])
    dS, _ = gs.odometry_factor_terms(motion, u, OFFSET, (0.0, 0.0))
    S1 = gs.sensor_pose(x, OFFSET)
    S2 = gs.sensor_pose(motion.move(x, u), OFFSET)
    assert S1.between(S2).equals(dS, 1e-9)


def test_odometry_covariance_frame_by_sampling():
    """Sampled controls mapped into the Between error space have the factor's covariance."""
    # anisotropic along / across noise, so that a wrong rotation of the frame shows
    motion = OdometryIncrement(k_along=0.05, k_across=0.005, k_turn=0.01, k_yaw_per_travel=0.01,
                               s_xy=1e-3, s_theta=1e-3)
    u = np.array([1.0, 0.4, 1.2])     # a large turn: the rotation into dS's frame matters
    floor = (1e-4, 1e-4)
    dS, cov = gs.odometry_factor_terms(motion, u, 0.3, floor)
    samples = motion.sample_controls(u, 4000, np.random.default_rng(3))
    errs = np.array([gtsam.Pose2.Logmap(dS.between(gs.odometry_factor_terms(
        motion, v, 0.3, floor)[0])) for v in samples])
    emp = np.cov(errs.T) + np.diag([floor[0] ** 2, floor[0] ** 2, floor[1] ** 2])
    d = 1.0 / np.sqrt(np.diag(cov))
    np.testing.assert_allclose(d[:, None] * emp * d[None], d[:, None] * cov * d[None], atol=0.08)


def test_zero_motion_covariance_is_floored():
    motion = DifferentialDrive(155.0, 0.35, 0.6)
    _, cov = gs.odometry_factor_terms(motion, np.zeros(2), OFFSET, (0.2, 1e-4))
    np.testing.assert_allclose(cov, np.diag([0.04, 0.04, 1e-8]), atol=1e-15)
    _, cov = gs.odometry_factor_terms(motion, np.array([20.0, 20.0]), OFFSET, (0.2, 1e-4))
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_pose_propagation_adjoint():
    """xi of S_prev carried to S_prev * dS: Ad(dS^-1) xi."""
    S = gtsam.Pose2(1.0, 2.0, 0.3)
    dS = gtsam.Pose2(0.5, -0.2, 0.9)
    new = S.compose(dS)
    J = numeric_jacobian(lambda xi: gtsam.Pose2.Logmap(new.between(S.retract(xi).compose(dS))),
                           np.zeros(3))
    np.testing.assert_allclose(dS.inverse().AdjointMap(), J, atol=1e-7)


def test_bearing_range_factor_is_the_shared_model():
    """The factor's error at the sensor pose is h(x, m) - z of the shared model with the offset,
    ordered [bearing, range]; whitened by the sigmas in that order."""
    rng = np.random.default_rng(1)
    noise = gs.observation_noise(200.0, 0.25)
    for _ in range(20):
        pose = np.array([*rng.uniform(-1000, 1000, 2), rng.uniform(-np.pi, np.pi)])
        m = rng.uniform(-1500, 1500, 2)
        z = expected_measurement(pose, m, OFFSET) + rng.normal(0, [50.0, 0.3])
        z[1] = wrap_angle(z[1])
        f = gs.observation_factor(X(1), L(2), z, noise)
        values = gtsam.Values()
        values.insert(X(1), gs.sensor_pose(pose, OFFSET))
        values.insert(L(2), m)
        r = -measurement_residual(z, expected_measurement(pose, m, OFFSET))   # h - z
        np.testing.assert_allclose(f.unwhitenedError(values), [r[1], r[0]], atol=1e-9)
        np.testing.assert_allclose(f.whitenedError(values), [r[1] / 0.25, r[0] / 200.0],
                                   atol=1e-9)


def test_huber_kernel_wraps_the_noise():
    noise = gs.observation_noise(2.0, 0.1, huber=1.5)
    assert isinstance(noise, gtsam.noiseModel.Robust)
    assert isinstance(gs.observation_noise(2.0, 0.1), gtsam.noiseModel.Diagonal)


# --- synthetic logs ---------------------------------------------------------------------------
LANDMARKS = np.array([[1500.0, 0.0], [0.0, 1500.0], [-1500.0, 0.0], [0.0, -1500.0],
                      [1100.0, 1100.0], [-1100.0, -1100.0]])


def synthetic_log(steps: int = 80, clutter_every: int = 0, seed: int = 0,
                  sigma_range: float = 30.0, sigma_bearing: float = math.radians(3.0),
                  landmarks: np.ndarray = LANDMARKS) -> Log:
    """A differential-drive robot on a circle of radius ~700 around six landmarks (or
    ``landmarks`` (L, 2)); noisy true wheel travel, logged commanded travel; observations within
    2500 (length units)."""
    rng = np.random.default_rng(seed)
    motion = DifferentialDrive(155.0, 0.05, 0.1)
    sensor = RangeBearingSensor(OFFSET, sigma_range, sigma_bearing, -2.0, 2.0, 2500.0)
    u = np.array([50.0, 61.0])                  # about 1/70 of a circle per step
    controls = np.tile(u, (steps, 1))
    x = np.array([700.0, 0.0, math.pi / 2])
    poses, obs, truth, counts = [], [], [], []
    for k in range(steps):
        x = motion.move(x, motion.sample_controls(controls[k], 1, rng)[0])
        poses.append(x)
        z_hat = expected_measurement(x, landmarks, OFFSET)
        seen = np.flatnonzero(sensor.in_field_of_view(z_hat))
        z = z_hat[seen] + rng.normal(0, [sigma_range, sigma_bearing], (len(seen), 2))
        ids = list(seen)
        if clutter_every and k % clutter_every == 0:
            z = np.vstack([z, [rng.uniform(300, 2000), rng.uniform(-1.5, 1.5)]])
            ids.append(CLUTTER)
        z[:, 1] = wrap_angle(z[:, 1])
        obs.append(z)
        truth.extend(ids)
        counts.append(len(z))
    poses = np.array(poses)
    return Log(name="synthetic", length_unit="mm", timestamps=np.arange(steps, dtype=float),
               controls=controls, obs_start=np.concatenate([[0], np.cumsum(counts)]),
               obs_z=np.vstack(obs), motion=motion, sensor=sensor,
               start_pose=np.array([700.0, 0.0, math.pi / 2]),
               start_cov=np.diag([1e-4, 1e-4, 1e-8]), truth_xy=poses[:, :2],
               truth_heading=poses[:, 2], truth_point="centre", landmarks=landmarks,
               landmark_ids=np.arange(len(landmarks)), truth_ids=np.array(truth))


def drive(est, log: Log, oracle: bool = False, steps: int | None = None):
    results = []
    for k in range(log.num_steps if steps is None else steps):
        est.predict(log.controls[k])
        if oracle:
            results.append(est.correct_known(log.observations(k), log.observation_truth(k)))
        else:
            results.append(est.correct(log.observations(k)))
    return results


def observation_factor_keys(graph: gtsam.NonlinearFactorGraph) -> list[tuple[int, int]]:
    """(pose index, landmark id) of every bearing-range factor, in graph order."""
    out = []
    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.BearingRangeFactor2D):
            kx, kl = f.keys()
            out.append((gtsam.Symbol(kx).index(), gtsam.Symbol(kl).index()))
    return out


@pytest.fixture(scope="module")
def log() -> Log:
    return synthetic_log(clutter_every=7)


def synthetic_params(log: Log, **overrides) -> GtsamParams:
    """Parameters for the synthetic log. Its noise is exactly the assumed one, and the project's
    default minimum likelihood (the density at squared distance 2.2 for S = Q) would then reject
    a third of the true matches: the threshold is put at the chi-square 0.999 distance instead."""
    Q = log.sensor.Q
    min_lik = math.exp(-0.5 * chi2_gate(0.999)) / (2 * math.pi * math.sqrt(np.linalg.det(Q)))
    return GtsamParams.from_log(log, min_likelihood=min_lik, **overrides)


def test_oracle_uses_exactly_the_given_associations(log):
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    results = drive(est, log, oracle=True)
    ids = np.concatenate([r.landmark_ids for r in results])
    is_new = np.concatenate([r.is_new for r in results])
    truth = log.truth_ids
    np.testing.assert_array_equal(ids[truth == CLUTTER], -1)
    real = truth >= 0
    # one estimated id per true landmark and vice versa
    pairs = set(zip(truth[real].tolist(), ids[real].tolist(), strict=True))
    assert len(pairs) == len({t for t, _ in pairs}) == len({j for _, j in pairs})
    # new exactly at each true landmark's first observation
    first = np.zeros(len(truth), dtype=bool)
    first[[int(np.flatnonzero(truth == t)[0]) for t in np.unique(truth[real])]] = True
    np.testing.assert_array_equal(is_new, first)
    # and the graph holds one factor per non-clutter observation, with those landmarks
    steps = log.obs_step + 1
    expected = list(zip(steps[real].tolist(), ids[real].tolist(), strict=True))
    assert observation_factor_keys(est.graph) == expected
    final = est.finish()
    assert final.status == "ok"
    np.testing.assert_array_equal(final.associations, ids)
    est_of = dict(zip(ids[real].tolist(), truth[real].tolist(), strict=True))
    for j, m in zip(final.landmark_ids, final.landmarks, strict=True):
        assert np.linalg.norm(m - LANDMARKS[est_of[int(j)]]) < 100.0


def test_oracle_follows_wrong_associations(log):
    """Given associations are used even when they are wrong: two true landmarks given as one
    become one landmark, no new one is started for the second."""
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    truth = np.where(log.truth_ids == 1, 0, log.truth_ids)
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        est.correct_known(log.observations(k), truth[log.obs_start[k]:log.obs_start[k + 1]])
    final = est.finish()
    assert len(final.landmarks) == len(np.unique(truth[truth >= 0]))
    ids = final.associations
    assert len(np.unique(ids[(log.truth_ids == 0) | (log.truth_ids == 1)])) == 1


@pytest.mark.parametrize("association", ["likelihood", "mahalanobis"])
def test_own_association_recovers_the_landmarks(log, association):
    params = synthetic_params(log, association=association)
    trace = run_estimator(log, "gtsam", params, np.random.default_rng(0))
    final = trace.final
    assert final.status == "ok"
    assert len(final.landmarks) == len(LANDMARKS)
    real = log.truth_ids >= 0
    # every true landmark's observations go to one estimated landmark
    est_ids = trace.associations
    for t in range(len(LANDMARKS)):
        values, counts = np.unique(est_ids[log.truth_ids == t], return_counts=True)
        assert counts.max() >= 0.95 * counts.sum(), (t, values, counts)
    assert np.mean(est_ids[real] >= 0) == 1.0
    # the reported map has each true landmark once, near its truth
    d = np.linalg.norm(final.landmarks[:, None] - LANDMARKS[None], axis=-1)
    assert np.all(d.min(axis=0) < 100.0)
    assert final.trajectory.shape == (log.num_steps, 3)
    err = np.linalg.norm(final.trajectory[:, :2] - log.truth_xy, axis=1)
    assert np.sqrt(np.mean(err**2)) < 60.0


def test_prefilter_loses_no_candidate(log):
    """The cheap pre-gate is conservative: the same associations with and without it."""
    runs = []
    for prefilter in (True, False):
        params = synthetic_params(log, prefilter=prefilter)
        est = gs.GtsamSmoother(params, np.random.default_rng(0))
        runs.append(np.concatenate([r.landmark_ids for r in drive(est, log, steps=40)]))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_steps_without_observations_keep_the_ordering_valid(log):
    """Steps that observe nothing (at the start, between observing steps, with and without a
    calibration) go through iSAM2: the ordering constraint then holds the newest pose alone."""
    for calibrate in ([], ["range_scale"]):
        params = synthetic_params(log, calibrate=calibrate)
        est = gs.GtsamSmoother(params, np.random.default_rng(0))
        blind = {0, 1, 7, 8, 15}
        for k in range(25):
            est.predict(log.controls[k])
            est.correct(np.zeros((0, 2)) if k in blind else log.observations(k))
        assert est.failed is None and not est.failures, est.failures
        assert est.k == 25
        assert est.finish().status == "ok"


def test_the_step_s_landmarks_are_eliminated_with_the_newest_pose(log, monkeypatch):
    """The ordering constraint of a step: its re-observed landmarks in the group just before
    the newest pose's, then the landmarks near its observations while ROOT_SIZE leaves room
    (those also re-eliminated), nothing else constrained; none past ROOT_LANDMARKS."""
    est = gs.GtsamSmoother(synthetic_params(log), np.random.default_rng(0))
    groups, extra = est._root_ordering(4, [L(2), L(5)])
    assert {key: groups.at(key) for key in (L(2), L(5), X(4))} == {L(2): 1, L(5): 1, X(4): 2}
    assert groups.size() == 3 and extra.size() == 0
    alone, extra = est._root_ordering(4)
    assert alone.size() == 1 and alone.at(X(4)) == 1 and extra.size() == 0
    monkeypatch.setattr(gs, "ROOT_SIZE", 3)
    groups, extra = est._root_ordering(4, [L(2), L(5)], [L(5), L(7), L(9)])
    assert {key: groups.at(key) for key in (L(2), L(5), L(7), X(4))} == {
        L(2): 1, L(5): 1, L(7): 1, X(4): 2}
    assert groups.size() == 4 and list(extra) == [L(7)]
    near_only, extra = est._root_ordering(4, [], [L(7), L(9)])
    assert {key: near_only.at(key) for key in (L(7), L(9), X(4))} == {L(7): 1, L(9): 1, X(4): 2}
    assert list(extra) == [L(7), L(9)]
    monkeypatch.setattr(gs, "ROOT_LANDMARKS", 1)
    over, extra = est._root_ordering(4, [L(2), L(5)], [L(7)])
    assert over.size() == 1 and over.at(X(4)) == 1 and extra.size() == 0


@pytest.fixture(scope="module")
def arena() -> Log:
    """The simulated arena (scenario seed 1): landmarks near the observations that a step does
    not re-observe, which the synthetic log, all of it in view, has none of."""
    return build_log(LogSpec(scenario="arena", scenario_seed=1), 1)


def test_a_step_constrains_the_landmarks_it_re_observed(arena, monkeypatch):
    """Each update is given the landmarks its step re-observed, not those it started, and the
    landmarks near its observations (the next step's likely candidates), nearest first."""
    est = gs.GtsamSmoother(GtsamParams.from_log(arena), np.random.default_rng(0))
    calls: list[tuple[list[int], list[int]]] = []
    pregate: list[tuple[np.ndarray, np.ndarray]] = []   # (bound distances, the landmarks)

    def spy(g, v, k, seen=(), near=(), update=est._update):
        calls.append((list(seen), list(near)))
        return update(g, v, k, seen, near)

    def bound(*args, distances=est._pregate_distances):
        pregate.append((distances(*args), args[4]))
        return pregate[-1][0]

    monkeypatch.setattr(est, "_update", spy)
    monkeypatch.setattr(est, "_pregate_distances", bound)
    results = drive(est, arena, steps=60)
    several = ahead = 0
    for r, (seen, near) in zip(results, calls, strict=True):
        old = sorted({int(j) for j, new in zip(r.landmark_ids, r.is_new, strict=True)
                      if j >= 0 and not new})
        several += len(old) > 1
        assert sorted(seen) == [L(j) for j in old]
        assert not set(near) & {L(int(j)) for j in r.landmark_ids[r.is_new]}
        ahead += bool(set(near) - set(seen))
    assert several > 5 and ahead > 20
    # the last step's near landmarks: those within ROOT_NEAR pre-gate thresholds, nearest first
    d2, active = pregate[-1]
    d = d2.min(axis=0)
    within = np.flatnonzero(d <= gs.ROOT_NEAR * est.pregate)
    nearest = active[within[np.argsort(d[within], kind="stable")]]
    assert calls[-1][1] == [L(int(j)) for j in nearest]


def root_clique_keys(isam: gtsam.ISAM2, path) -> set[str]:
    """The frontal variables of the Bayes tree's root clique, by name ("l5", "x100"), read from
    ``ISAM2.saveGraph`` (Graphviz: one node per clique, labelled "frontals : separator")."""
    isam.saveGraph(str(path))
    dot = path.read_text()
    labels = dict(re.findall(r'^(\d+)\[label="([^"]*)"', dot, re.M))
    targets = set(re.findall(r"->\s*(\d+)", dot))
    roots = [node for node in labels if node not in targets]
    assert len(roots) == 1
    return set(labels[roots[0]].split(":")[0].replace(",", " ").split())


def test_the_near_landmarks_are_in_the_root_after_the_update(tmp_path, monkeypatch):
    """The landmarks near a step's observations that it did not re-observe end in the Bayes
    tree's root clique with the newest pose (left to iSAM2's own order, about half of them
    would not, on ``large``)."""
    log = build_log(LogSpec(scenario="large", scenario_seed=1,
                            scenario_changes={"scenario.steps": 260}), 1)
    est = gs.GtsamSmoother(GtsamParams.from_log(log), np.random.default_rng(0))
    extras: list[list[int]] = []   # the keys the step's update re-eliminates on request

    def spy(k, seen=(), near=(), ordering=est._root_ordering):
        groups, extra = ordering(k, seen, near)
        extras.append(list(extra))
        return groups, extra

    monkeypatch.setattr(est, "_root_ordering", spy)
    checked = 0
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        extras.clear()
        est.correct(log.observations(k))
        if k < 200 or not extras or not extras[0]:
            continue
        want = {gtsam.DefaultKeyFormatter(key) for key in extras[0]}
        root = root_clique_keys(est.isam, tmp_path / "tree.dot")
        assert gtsam.DefaultKeyFormatter(X(est.k)) in root
        assert want <= root, sorted(want - root)
        checked += len(want)
    assert checked > 200


def test_an_unknown_near_key_is_left_out_of_the_update(arena):
    """GTSAM ends the process on an unknown key in extraReelimKeys: the update keeps only the
    near keys that are variables of the iSAM2."""
    est = gs.GtsamSmoother(GtsamParams.from_log(arena), np.random.default_rng(0))
    drive(est, arena, steps=10)
    assert not est.isam.valueExists(L(9999)) and est.isam.valueExists(L(0))
    asked: list[list[int]] = []

    def spy(k, seen=(), near=(), ordering=est._root_ordering):
        asked.append(list(near))
        return ordering(k, seen, near)

    est._root_ordering = spy
    assert est._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), est.k, [],
                       [L(9999), L(0)]) is False
    assert asked == [[L(0)]] and not est.failures


def test_the_near_landmarks_in_the_root_change_nothing_but_round_off(arena, monkeypatch):
    """Which landmarks go into the root changes the cost of the marginals, not the estimate:
    the same associations and, to round-off, the same trajectory without the near ones."""
    runs = []
    for near in (gs.ROOT_NEAR, 0.0):
        monkeypatch.setattr(gs, "ROOT_NEAR", near)
        est = gs.GtsamSmoother(GtsamParams.from_log(arena), np.random.default_rng(0))
        ids = np.concatenate([r.landmark_ids for r in drive(est, arena, steps=120)])
        runs.append((ids, est.finish()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_allclose(runs[0][1].trajectory, runs[1][1].trajectory, atol=1e-6)
    np.testing.assert_allclose(runs[0][1].landmarks, runs[1][1].landmarks, atol=1e-6)


def test_clutter_is_pruned_not_reported(log):
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    results = drive(est, log)
    ids = np.concatenate([r.landmark_ids for r in results])
    clutter_ids = set(ids[log.truth_ids == CLUTTER].tolist())
    final = est.finish()
    assert clutter_ids, "clutter should start landmarks"
    assert clutter_ids.isdisjoint(final.landmark_ids.tolist())
    assert np.all(est.pruned[list(clutter_ids)])
    snapshot = est.estimate()
    assert clutter_ids.isdisjoint(snapshot.landmark_ids.tolist())


def test_innovation_covariance_matches_gtsam_linearisation(log):
    """S from the propagated iSAM2 joint marginal equals H Sigma H^T + Q with H the factor's own
    Jacobian and Sigma the batch joint marginal after adding the odometry factor."""
    params = synthetic_params(log, relinearize_threshold=0.0,
                              relinearize_skip=1)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=30)
    for _ in range(5):      # converge, so that the estimate is iSAM2's linearisation point
        est.isam.update()
    est._refresh(est.S, gtsam.Pose2(), np.eye(3))
    k = 30
    u = log.controls[k]
    est.predict(u)
    dS, odo_cov = est._pending
    S_pred = est.S.compose(dS)
    pose = pose_vec(S_pred)
    cand = est._reported()
    z = log.observations(k)
    dz, S, _ = est._innovations(z, pose, dS, odo_cov, cand)

    graph = gtsam.NonlinearFactorGraph()
    graph.push_back(est.graph)
    graph.add(gtsam.BetweenFactorPose2(X(est.k), X(est.k + 1), dS,
                                       gtsam.noiseModel.Gaussian.Covariance(odo_cov)))
    values = est.isam.calculateEstimate()
    values.insert(X(est.k + 1), S_pred)
    marginals = gtsam.Marginals(graph, values)
    sb, sr = log.sensor.sigma_bearing, log.sensor.sigma_range
    for c, j in enumerate(cand):
        joint = marginals.jointMarginalCovariance([X(est.k + 1), L(int(j))]).fullMatrix()
        f = gs.observation_factor(X(est.k + 1), L(int(j)), z[0],
                                  gs.observation_noise(sr, sb))
        A = f.linearize(values).jacobian()[0]          # whitened, rows [bearing, range]
        H = np.diag([sb, sr]) @ A
        S_g = H @ joint @ H.T + np.diag([sb**2, sr**2])
        S_g = S_g[::-1, ::-1]                          # to the shared (range, bearing) order
        np.testing.assert_allclose(S[c], S_g, rtol=1e-5)
        z_hat = expected_measurement(pose, values.atPoint2(L(int(j))), 0.0)
        np.testing.assert_allclose(dz[0, c], measurement_residual(z[0], z_hat), atol=1e-9)


@pytest.mark.parametrize("motion", [DifferentialDrive(155.0, 0.35, 0.6), OdometryIncrement()])
def test_without_observations_it_is_dead_reckoning(motion):
    """No observations: the pose is the motion model's dead reckoning and its covariance the
    EKF-style propagation P = G P G^T + V M V^T (+ the floor, given in the sensor-pose tangent
    frame); checks the offset and the body/world covariance frames end to end."""
    rng = np.random.default_rng(5)
    T = 25
    if motion.control_dim == 2:
        controls = rng.uniform(10.0, 60.0, (T, 2))
    else:
        controls = np.column_stack([rng.uniform(0, 0.3, T), rng.uniform(-0.05, 0.05, T),
                                    rng.uniform(-0.4, 0.4, T)])
    sensor = RangeBearingSensor(OFFSET, 200.0, 0.25)
    start = np.array([100.0, -30.0, 2.2])
    start_cov = np.array([[4.0, 1.0, 0.01], [1.0, 9.0, -0.02], [0.01, -0.02, 0.003]])
    params = GtsamParams(motion=motion, sensor=sensor, start_pose=start, start_cov=start_cov)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    f_xy, f_th = est.floor
    floor = np.diag([f_xy**2, f_xy**2, f_th**2])
    J0 = gs.sensor_tangent_to_robot_world(start[2], OFFSET)
    x, P = start.copy(), start_cov + J0 @ floor @ J0.T
    poses, covs = [], []
    for k in range(T):
        est.predict(controls[k])
        est.correct(np.zeros((0, 2)))
        G = motion.jacobian_state(x, controls[k])
        V = motion.jacobian_control(x, controls[k])
        x = motion.move(x, controls[k])
        J = gs.sensor_tangent_to_robot_world(x[2], OFFSET)
        P = G @ P @ G.T + V @ motion.control_covariance(controls[k]) @ V.T + J @ floor @ J.T
        snap = est.estimate()
        np.testing.assert_allclose(snap.pose, x, atol=1e-6)
        np.testing.assert_allclose(snap.pose_cov, P, rtol=1e-5, atol=1e-9)
        poses.append(x)
        covs.append(P)
    final = est.finish()
    assert final.status == "ok"
    np.testing.assert_allclose(final.trajectory, np.array(poses), atol=1e-6)
    np.testing.assert_allclose(final.trajectory_cov, np.array(covs), rtol=1e-5, atol=1e-9)


def test_two_predictions_compose():
    """predict twice, then correct: the same pose and covariance as two steps."""
    motion = DifferentialDrive(155.0, 0.35, 0.6)
    sensor = RangeBearingSensor(OFFSET, 200.0, 0.25)
    params = GtsamParams(motion=motion, sensor=sensor, start_pose=np.array([0.0, 0.0, 0.3]),
                        start_cov=np.diag([1.0, 1.0, 1e-3]))
    u1, u2 = np.array([20.0, 45.0]), np.array([50.0, 10.0])
    one = gs.GtsamSmoother(params, np.random.default_rng(0))
    two = gs.GtsamSmoother(params, np.random.default_rng(0))
    one.predict(u1)
    one.predict(u2)
    one.correct(np.zeros((0, 2)))
    for u in (u1, u2):
        two.predict(u)
        two.correct(np.zeros((0, 2)))
    a, b = one.estimate(), two.estimate()
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)
    np.testing.assert_allclose(a.pose_cov, b.pose_cov, rtol=1e-6)


def test_exactly_known_start_pose(log):
    """A zero start covariance is floored, not an indeterminate system."""
    params = synthetic_params(log, start_cov=np.zeros((3, 3)))
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=10)
    final = est.finish()
    assert final.status == "ok" and not est.failures
    assert np.all(np.linalg.eigvalsh(final.trajectory_cov) > 0)


# --- failures ------------------------------------------------------------------------------
def test_zero_range_observation_is_dropped(log):
    """A zero-range observation would start a landmark at the sensor, where the range's
    Jacobian is undefined (an indeterminate system): it is dropped, nothing else is."""
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=10)
    est.predict(log.controls[10])
    z = np.vstack([[0.0, 0.0], log.observations(10)])
    out = est.correct(z)
    assert out.landmark_ids[0] == -1 and not out.is_new[0]
    assert (out.landmark_ids[1:] >= 0).all() and not est.failures
    for k in range(11, log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    final = est.finish()
    assert final.status == "ok" and final.info["factorization"] == "CHOLESKY"
    assert len(final.landmarks) == len(LANDMARKS)


INDETERMINATE = "Indeterminate linear system detected (injected)"


class Failing:
    """An iSAM2 whose method ``method`` raises GTSAM's indeterminate-system error; anything
    else is asked of the real one (if any). ``Failing.making(method)``: the class, for
    monkeypatching gtsam.ISAM2 itself."""

    method = "update"

    def __init__(self, real=None):
        self.real = real

    def __getattr__(self, name):
        if name == self.method:
            def fail(*args):
                raise RuntimeError(INDETERMINATE)
            return fail
        return getattr(self.real, name)

    @classmethod
    def making(cls, method: str) -> type:
        return type(f"Failing_{method}", (cls,), {"method": method})


def test_cholesky_failure_goes_on_with_qr(log, monkeypatch):
    """An update Cholesky cannot factor (an ill-conditioned log): the run goes on with QR
    from a rebuilt iSAM2, the step's observations kept."""
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=10)
    real = est.isam
    est.isam = Failing(real)
    z = log.observations(10)
    assert len(z)
    est.predict(log.controls[10])
    out = est.correct(z)
    assert (out.landmark_ids >= 0).all() and not est.failures
    assert est.isam_params.getFactorization() == "QR" and est.isam is not real
    assert est.graph.size() == est.isam.getFactorsUnsafe().size()   # the step's factors once
    for k in range(11, log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    final = est.finish()
    assert final.status == "ok" and final.info["factorization"] == "QR"
    assert len(final.landmarks) == len(LANDMARKS)


@pytest.mark.parametrize("where", ["constructor", "query"])
def test_batch_marginals_cholesky_cannot_take_come_from_qr(log, monkeypatch, where):
    """Final marginals Cholesky cannot take (an ill-conditioned batch solution), in
    gtsam.Marginals' constructor or in a query: those of a QR iSAM2 at the same linearisation
    point, the same covariances, and the run stays "ok"."""
    params = synthetic_params(log)
    reference = run_estimator(log, "gtsam", params, np.random.default_rng(0)).final
    real = gtsam.Marginals

    def indeterminate(*args):
        if where == "query":
            return Failing.making("marginalCovariance")(real(*args))
        raise RuntimeError(INDETERMINATE)

    monkeypatch.setattr(gtsam, "Marginals", indeterminate)
    final = run_estimator(log, "gtsam", params, np.random.default_rng(0)).final
    assert final.status == "ok" and reference.status == "ok"
    assert final.info["marginals_factorization"] == "QR"
    assert reference.info["marginals_factorization"] == "CHOLESKY"
    np.testing.assert_allclose(final.trajectory_cov, reference.trajectory_cov, rtol=1e-6,
                               atol=1e-12)
    np.testing.assert_allclose(final.landmark_covs, reference.landmark_covs, rtol=1e-6,
                               atol=1e-12)
    # any other GTSAM error is not a Cholesky failure: it stays a failure
    monkeypatch.setattr(gtsam, "Marginals", lambda *a: (_ for _ in ()).throw(RuntimeError("x")))
    assert run_estimator(log, "gtsam", params, np.random.default_rng(0)).final.status.startswith(
        "final marginals failed")


def test_cholesky_failure_in_a_marginal_goes_on_with_qr(log):
    """The same for a joint marginal that Cholesky cannot take: the step's association uses
    the QR iSAM2's."""
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    ref = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=10)
    drive(ref, log, steps=10)
    est.isam = Failing.making("jointMarginalCovariance")(est.isam)
    z = log.observations(10)
    for e in (est, ref):
        e.predict(log.controls[10])
    out, expected = est.correct(z), ref.correct(z)
    assert est.isam_params.getFactorization() == "QR" and not est.failures
    assert out.landmark_ids.tolist() == expected.landmark_ids.tolist()
    # the rebuild linearises every factor at the current estimate, iSAM2 only where the
    # estimate moved past its thresholds: close, not equal
    np.testing.assert_allclose(out.nis, expected.nis, rtol=0.05)


def step_ten(est, log: Log):
    """Step 10 of ``log`` (which observes something) through ``est``: the landmark policy state
    before it and the step's associations."""
    z = log.observations(10)
    assert len(z)
    est.predict(log.controls[10])
    tracks = est.tracks.copy()
    return tracks, est.correct(z)


def finish_from(est, log: Log, start: int):
    """The rest of ``log`` from step ``start`` through ``est``, then its finish."""
    for k in range(start, log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    return est.finish()


def test_failed_step_is_dropped_and_the_run_goes_on(log, monkeypatch):
    """An update that fails with either factorisation: the step's observations are dropped,
    the run goes on from a rebuilt iSAM2."""
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=10)
    real, failed = est._update, []

    def fail_once(graph, values, k, seen=(), near=()):
        if not failed:
            failed.append(k)
            raise RuntimeError(INDETERMINATE)
        return real(graph, values, k, seen, near)

    monkeypatch.setattr(est, "_update", fail_once)
    tracks, out = step_ten(est, log)
    assert (out.landmark_ids == -1).all()
    assert est.failures and est.failures[0].startswith("step 10:")
    # the dropped observations are neither hits nor misses of the landmark policy
    np.testing.assert_array_equal(est.tracks, tracks)
    final = finish_from(est, log, 11)
    assert final.status == "ok"
    assert final.trajectory.shape == (log.num_steps, 3)
    assert len(final.landmarks) == len(LANDMARKS)
    assert "step 10:" in final.info["failures"][0]


def test_a_marginal_gtsam_cannot_give_drops_the_step_and_the_run_goes_on(log, monkeypatch):
    """A GTSAM error in the step's joint marginal that QR cannot mend (not the indeterminate
    one): the step's observations are dropped and recorded, its odometry is kept, the landmark
    policy counts nothing of it, and the run goes on to a sound finish."""
    params = synthetic_params(log, track_confirmation=(2, 4))
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=10)
    calls: list[list[int]] = []

    class FailingOnce:
        """The iSAM2 whose first joint marginal raises a GTSAM error that is not the
        indeterminate one (QR cannot mend it)."""

        def __init__(self, isam):
            self._isam = isam

        def __getattr__(self, name):
            return getattr(self._isam, name)

        def jointMarginalCovariance(self, keys):
            calls.append(list(keys))
            if len(calls) == 1:
                raise RuntimeError("some other GTSAM error (injected)")
            return self._isam.jointMarginalCovariance(keys)

    est.isam = FailingOnce(est.isam)
    tracks, out = step_ten(est, log)
    assert calls, "the step asked for its candidates' joint marginal"
    assert (out.landmark_ids == -1).all() and not out.is_new.any()
    assert est.failures == ["step 10: the association's marginals: some other "
                            "GTSAM error (injected) (its observations dropped)"]
    np.testing.assert_array_equal(est.tracks, tracks)
    assert est.k == 11 and est.failed is None
    final = finish_from(est, log, 11)
    assert final.status == "ok" and final.trajectory.shape == (log.num_steps, 3)
    assert len(final.landmarks) == len(LANDMARKS)


def test_a_bug_in_the_association_is_not_taken_for_gtsam_s_error(log, monkeypatch):
    """Only GTSAM's failure to give the marginal drops a step; any other error in the
    association (a Python bug, an IndexError) is raised as it is."""
    est = gs.GtsamSmoother(synthetic_params(log), np.random.default_rng(0))
    drive(est, log, steps=10)

    def broken(*args, **kwargs):
        raise IndexError("a bug in the association rule")

    monkeypatch.setattr(est, "_choose", broken)
    with pytest.raises(IndexError, match="a bug"):
        step_ten(est, log)
    assert not est.failures


def test_unrecoverable_failure_ends_with_a_status(log, monkeypatch):
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=5)

    est.isam = Failing(est.isam)
    monkeypatch.setattr(gs.gtsam, "ISAM2", Failing)     # the rebuild fails too
    for k in range(5, log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
        assert est.estimate().pose.shape == (3,)
    final = est.finish()
    assert final.status.startswith("failed at step 5:")
    assert final.trajectory.shape == (log.num_steps, 3)
    assert len(final.associations) == log.num_observations
    # dead reckoning after the failure: the last poses follow the odometry
    last = final.trajectory[-2]
    np.testing.assert_allclose(final.trajectory[-1],
                               log.motion.move(last, log.controls[-1]), atol=1e-6)


def test_failed_batch_solve_keeps_isam2_estimate(log, monkeypatch):
    params = synthetic_params(log)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=20)
    online = est.estimate().pose

    def broken(*args, **kwargs):
        raise RuntimeError("injected")

    monkeypatch.setattr(gs.gtsam, "LevenbergMarquardtOptimizer", broken)
    final = est.finish()
    assert final.status.startswith("batch solve failed")
    np.testing.assert_allclose(final.trajectory[-1], online, atol=1e-6)


def with_outlier(log: Log) -> tuple[Log, int]:
    """The log with the fourth observation of true landmark 0 pushed 800 mm out in range, and
    that observation's index."""
    truth = log.truth_ids.copy()
    z = log.obs_z.copy()
    i = int(np.flatnonzero(truth == 0)[3])
    z[i, 0] += 800.0
    return log.with_observations(log.obs_start, z, truth), i


def test_huber_limits_an_outlier(log):
    """An outlier given (oracle) as a true landmark moves that landmark less with Huber."""
    bad, i = with_outlier(log)
    moved = {}
    for kernel in (None, 1.5):
        params = synthetic_params(bad, robust_kernel=kernel)
        trace = run_estimator(bad, "gtsam", params, np.random.default_rng(0), oracle=True)
        final = trace.final
        j = int(trace.associations[i])
        moved[kernel] = np.linalg.norm(final.landmarks[list(final.landmark_ids).index(j)]
                                       - LANDMARKS[0])
    assert moved[1.5] < 0.7 * moved[None]


# --- the Lego log -----------------------------------------------------------------------------
@pytest.mark.slow
def test_lego_log():
    require(DATA / "lego_robot")
    from comparisons.logs.lego import read_lego
    from comparisons.metrics.evaluate import evaluate

    lego = read_lego(DATA / "lego_robot")
    params = GtsamParams.from_log(lego)
    trace = run_estimator(lego, "gtsam", params, np.random.default_rng(0))
    m = evaluate(lego, trace)
    assert m["status"] == "ok"
    assert m["ate_rmse"] <= 80.0
    assert m["ate_rmse_online"] is not None and math.isfinite(m["ate_rmse_online"])
    assert m["landmarks"] == 6
    assert m["spurious"] == 0
    assert m["map_rmse"] <= 50.0
    assert trace.final.trajectory_cov is not None
    assert np.all(np.linalg.eigvalsh(trace.final.trajectory_cov) > 0)
