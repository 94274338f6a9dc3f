"""EKF-SLAM's association modes: mutual exclusion, JCBB, the outlier gate and M-of-N track
confirmation (estimators/ekf_slam.py on the shared rules of estimators/association.py,
estimators/jcbb.py and estimators/landmarks.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_ekf_slam import OFFSET, make_params, simulated_log, with_landmarks

from comparisons.logs.log import CLUTTER
from comparisons.runner import run_estimator
from estimators.association import assign_exclusive, chi2_gate
from estimators.ekf_slam import EKFSLAM, POSE_DIM
from estimators.jcbb import jcbb, null_density, pair_innovations
from estimators.models import expected_measurement, gaussian_log_likelihood, mahalanobis_squared


def two_landmarks(**overrides) -> EKFSLAM:
    est = EKFSLAM(make_params(association="mahalanobis", gate_probability=0.999, **overrides),
                  np.random.default_rng(0))
    pose = est.pose.copy()
    return with_landmarks(est, pose[:2] + np.array([[1000.0, 0.0], [1000.0, 250.0]]))


def test_exclusive_never_gives_one_landmark_two_observations_of_a_step():
    est = two_landmarks(assignment="exclusive")
    pose = est.pose.copy()
    lm = est.landmark_means().copy()
    # both observations lie nearest to landmark 0; the second is still acceptable for landmark 1
    z = expected_measurement(pose, np.array([lm[0], lm[0] + [0.0, 90.0]]), OFFSET)
    seq = two_landmarks(assignment="sequential")
    seq_out = seq.correct(z.copy())
    out = est.correct(z.copy())
    assert list(seq_out.landmark_ids) == [0, 0]           # the one-by-one rule reuses landmark 0
    assert sorted(out.landmark_ids.tolist()) == [0, 1]    # exclusion: one each
    assert not out.is_new.any()


def test_exclusive_choice_is_the_shared_rules_on_the_step_prior():
    log = simulated_log(seed=5, clutter=0.5)
    est = EKFSLAM(make_params(association="mahalanobis").replace(
        motion=log.motion, sensor=log.sensor, start_pose=log.start_pose,
        start_cov=log.start_cov), np.random.default_rng(0))
    checked = 0
    for k in range(60):
        est.predict(log.controls[k])
        z = log.observations(k)
        if est.num_landmarks and len(z) > 1:
            cands = np.arange(est.num_landmarks)
            scored = [est.innovations(zi, cands) for zi in z]
            ll = np.stack([gaussian_log_likelihood(dz, S) for dz, S in scored])
            d2 = np.stack([mahalanobis_squared(dz, S) for dz, S in scored])
            expect = assign_exclusive(ll, d2, "mahalanobis", est.params.min_likelihood, est.gate)
            ids_before = est.ids.copy()
            out = est.correct(z)
            for i, c in enumerate(expect.landmark):
                if c >= 0:
                    assert out.landmark_ids[i] == ids_before[c]
                elif expect.displaced[i]:
                    assert out.landmark_ids[i] == -1 and not out.is_new[i]
                else:
                    assert out.is_new[i]
            checked += 1
        else:
            est.correct(z)
    assert checked > 10


@pytest.mark.parametrize("order", ["given", "fewest_candidates"])
@pytest.mark.parametrize("objective", ["likelihood", "pairings"])
def test_jcbb_decisions_are_those_of_the_joint_test_on_the_full_covariance(objective, order):
    log = simulated_log(seed=7, clutter=0.5)
    params = make_params(association="jcbb", gate_probability=0.99,
                         jcbb_objective=objective, jcbb_order=order).replace(
        motion=log.motion, sensor=log.sensor, start_pose=log.start_pose, start_cov=log.start_cov)
    est = EKFSLAM(params, np.random.default_rng(0))
    joint_steps = 0
    for k in range(80):
        est.predict(log.controls[k])
        z = log.observations(k)
        if est.num_landmarks and len(z):
            cands = np.arange(est.num_landmarks)
            nu, H = pair_innovations(est.pose, est.landmark_means(), z, OFFSET)
            idx = np.r_[0:POSE_DIM, (POSE_DIM + 2 * cands[:, None] + np.arange(2)).ravel()]
            dz, S = est.innovations(z, cands)
            start = assign_exclusive(gaussian_log_likelihood(dz, S[None]),
                                     mahalanobis_squared(dz, S[None]), "mahalanobis",
                                     est.params.min_likelihood, est.gate).landmark
            expect = jcbb(nu, H, est.ekf.P[np.ix_(idx, idx)], est.R, 0.99, initial=start,
                          null_density=null_density(params), order=order)
            ids_before = est.ids.copy()
            out = est.correct(z)
            for i, c in enumerate(expect.landmark):
                assert out.landmark_ids[i] == (ids_before[c] if c >= 0 else out.landmark_ids[i])
                assert out.is_new[i] == (c < 0 and not expect.displaced[i])
            joint_steps += expect.num_pairings > 1
        else:
            est.correct(z)
    assert joint_steps > 10


def test_outlier_gate_refuses_a_gross_outlier_even_with_the_true_association():
    for gate in (None, 0.999):
        est = EKFSLAM(make_params(outlier_probability=gate), np.random.default_rng(0))
        z0 = np.array([[1000.0, 0.2]])
        est.correct_known(z0, np.array([7]))                  # starts true landmark 7
        x = est.ekf.x.copy()
        outlier = np.array([[1000.0 + 8 * 200.0, 0.2]])      # 8 sigma in range
        out = est.correct_known(outlier, np.array([7]))
        if gate is None:
            assert out.landmark_ids[0] == 0 and np.isfinite(out.nis[0])
        else:
            assert out.landmark_ids[0] == -1 and np.isnan(out.nis[0])
            np.testing.assert_array_equal(est.ekf.x, x)
    assert chi2_gate(0.999) < 64.0


def test_track_confirmation_keeps_clutter_out_of_the_map():
    log = simulated_log(seed=3, clutter=0.8)
    runs = {}
    for confirm in (None, (3, 5)):
        params = make_params(association="mahalanobis", gate_probability=0.999,
                             existence_counters=False, track_confirmation=confirm).replace(
            motion=log.motion, sensor=log.sensor, start_pose=log.start_pose,
            start_cov=log.start_cov)
        trace = run_estimator(log, "ekf", params, np.random.default_rng(0))
        final = trace.final
        # distance of each mapped landmark to the nearest true one
        d = np.linalg.norm(final.landmarks[:, None] - log.landmarks[None], axis=2).min(axis=1)
        runs[confirm] = (len(final.landmarks), int(np.sum(d > 200.0)))
    assert runs[None][1] > 0                 # without confirmation clutter reaches the map
    assert runs[(3, 5)] == (6, 0)            # with it: the six landmarks and nothing else
    assert np.sum(log.truth_ids == CLUTTER) > 20


def test_tentative_landmarks_are_candidates_but_not_reported():
    est = EKFSLAM(make_params(association="mahalanobis", track_confirmation=(2, 3)),
                  np.random.default_rng(0))
    z = np.array([[1000.0, 0.1]])
    est.correct(z)
    assert est.num_landmarks == 1 and len(est.estimate().landmarks) == 0   # tentative
    est.predict(np.zeros(2))
    out = est.correct(z)
    assert out.landmark_ids[0] == 0 and len(est.estimate().landmarks) == 0   # 1 of 2 hits
    est.predict(np.zeros(2))
    est.correct(z)
    assert len(est.estimate().landmarks) == 1                              # confirmed
    assert math.isclose(est.estimate().landmarks[0][0], est.landmark_means()[0][0])


def test_jcbb_leaves_a_jointly_compatible_but_unlikely_pairing_out():
    """A false detection near landmark B, inside B's gate and jointly compatible with the true
    pairing of landmark A, but less likely under B than under the null density min_likelihood:
    JCBB (its default, likelihood objective) leaves it unpaired (dropped: it is inside B's gate)
    and B keeps its estimate; the pairings objective forces it onto B (one pairing more)."""
    lm = np.array([[1000.0, 0.0], [1000.0, 600.0]])

    def step(**objective):
        est = with_landmarks(EKFSLAM(make_params(association="jcbb", **objective),
                                     np.random.default_rng(0)), lm)
        z_hat = expected_measurement(est.pose, est.landmark_means(), OFFSET)
        _, S = est.innovations(z_hat[1], np.array([1]))
        # 8.7 squared Mahalanobis distances from B along S's first axis: inside the 99 % gate
        nu = np.linalg.cholesky(S[0]) @ np.array([math.sqrt(8.7), 0.0])
        assert float(mahalanobis_squared(nu, S[0])) < est.gate
        assert gaussian_log_likelihood(nu, S[0]) < math.log(est.params.min_likelihood)
        out = est.correct(np.vstack([z_hat[0], z_hat[1] + nu]))
        return est, out, np.linalg.norm(est.landmark_means()[1] - lm[1])

    est, out, moved = step()
    assert out.landmark_ids.tolist() == [0, -1] and not out.is_new.any()
    assert est.num_landmarks == 2
    est, out, moved_forced = step(jcbb_objective="pairings")
    assert out.landmark_ids.tolist() == [0, 1] and est.num_landmarks == 2
    # B moves only through its correlation with the pose and A, far less than when forced
    assert moved < 0.1 * moved_forced


@pytest.mark.parametrize("calibrate", [[], ["range_scale", "range_offset", "bearing_offset"]])
def test_pregate_distance_is_a_lower_bound_of_the_exact_one(monkeypatch, calibrate):
    """The pre-gate's squared distance, from the robot block and P's diagonal, never exceeds
    the exact dz^T S^-1 dz with the full joint covariance, on correlated states with pending
    updates (forced on this small map), for observations near and far from each landmark."""
    from estimators import ekf_slam

    monkeypatch.setattr(ekf_slam, "DEFER_MIN_STATE", 0)
    monkeypatch.setattr(ekf_slam, "PENDING_COLUMNS_PER_STATE", 1)
    log = simulated_log(seed=4, clutter=0.5)
    est = EKFSLAM(make_params(association="likelihood", calibrate=calibrate).replace(
        motion=log.motion, sensor=log.sensor, start_pose=log.start_pose,
        start_cov=log.start_cov), np.random.default_rng(0))
    rng = np.random.default_rng(1)
    checked = 0
    for k in range(80):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
        if est.num_landmarks:
            slots = np.arange(est.num_landmarks)
            for slot in rng.choice(slots, size=min(2, len(slots)), replace=False):
                lm = est.landmark_means()[slot]
                est._update(est.measurement_blocks(est.ekf.x, lm[None])[0][0] + [20.0, 0.01],
                            int(slot))                        # pending updates to read through
            if not est.ekf._pending:
                continue
            z = np.column_stack([rng.uniform(200.0, 2500.0, 12), rng.uniform(-2.0, 2.0, 12)])
            z[:4] = est.measurement_blocks(est.ekf.x, est.landmark_means()[:4])[0][:4]
            bound = est.pregate_distances(z, slots)
            dz, S = est.innovations(z, slots)
            exact = mahalanobis_squared(dz, S[None])
            assert np.all(bound <= exact * (1.0 + 1e-9) + 1e-12), k
            checked += 1
    assert checked > 30


def test_pregate_bound_holds_where_the_pose_landmark_correlation_adds_to_s():
    """A covariance whose pose-landmark correlation raises S (a SLAM run's mostly lowers it):
    the bound with its factor 2 stays below the exact distance, the one without it would not."""
    est = EKFSLAM(make_params(association="mahalanobis"), np.random.default_rng(0))
    est._add_landmark(np.array([1000.0, 0.0]))
    x = est.ekf.x.copy()
    z_hat, Hr, Hm = est.measurement_blocks(x, est.landmark_means())
    H = np.concatenate([Hr[0], Hm[0]], axis=1)                       # (2, 5)
    v = 300.0 * np.linalg.pinv(H) @ np.array([1.0, 1e-3])          # H maps it onto range
    P = np.outer(v, v) + 1e-6 * np.eye(5)
    est.ekf.set_state(x, P)
    z = z_hat + np.array([[400.0, 0.0]])
    dz, S = est.innovations(z[0], np.array([0]))
    exact = float(mahalanobis_squared(dz, S)[0])
    bound = float(est.pregate_distances(z, np.array([0]))[0, 0])
    without_2 = float(mahalanobis_squared(
        dz[0], Hr[0] @ P[:3, :3] @ Hr[0].T + (P[3, 3] + P[4, 4]) * Hm[0] @ Hm[0].T + est.R))
    assert bound <= exact < without_2


@pytest.mark.parametrize("variant", [
    {"association": "likelihood"},
    {"association": "mahalanobis"},
    {"association": "jcbb"},
    {"association": "likelihood", "assignment": "sequential"},
    {"association": "likelihood", "calibrate": ["range_offset", "bearing_offset"]},
])
def test_the_pregate_keeps_the_associations_and_scores_fewer_candidates(monkeypatch, variant):
    """A cluttered run with and without the pre-gate (forced on this map of about 25
    landmarks): the same associations and numbers; with it, fewer candidates per
    observation."""
    import dataclasses

    from comparisons.config import RunConfig, build_params
    from comparisons.simulator import load_scenario, simulate_seeded
    from estimators import ekf_slam

    monkeypatch.setattr(ekf_slam, "PREGATE_MIN_LANDMARKS", 0)
    log = simulate_seeded(dataclasses.replace(load_scenario("clutter"), steps=150), 3)
    params = build_params(log, RunConfig(), "ekf").replace(**variant)
    runs = [run_estimator(log, "ekf", params.replace(prefilter=on), np.random.default_rng(0))
            for on in (True, False)]
    on, off = runs
    assert on.final.status == off.final.status == "ok"
    np.testing.assert_array_equal(on.associations, off.associations)
    assert len(np.unique(on.associations[on.associations >= 0])) >= 6
    np.testing.assert_array_equal(on.poses, off.poses)
    np.testing.assert_array_equal(on.final.landmarks, off.final.landmarks)
    scored = np.isfinite(on.extras["candidates"]) & (off.extras["candidates"] > 0)
    assert np.mean(on.extras["candidates"][scored]) < 0.5 * np.mean(
        off.extras["candidates"][scored])


def test_jcbb_order_reaches_the_search(jcbb_calls):
    """``jcbb_order`` is the order the filter's JCBB call decides the observations in, and the
    call starts from the choice under mutual exclusion (``estimators.jcbb.estimator_jcbb``)."""
    log = simulated_log(seed=7, clutter=0.5)
    for order in ("fewest_candidates", "given"):
        params = make_params(association="jcbb", jcbb_order=order).replace(
            motion=log.motion, sensor=log.sensor, start_pose=log.start_pose,
            start_cov=log.start_cov)
        est = EKFSLAM(params, np.random.default_rng(0))
        jcbb_calls.clear()
        for k in range(30):
            est.predict(log.controls[k])
            est.correct(log.observations(k))
        assert jcbb_calls and {c["order"] for c in jcbb_calls} == {order}
        assert all(c["initial"] is not None for c in jcbb_calls)
