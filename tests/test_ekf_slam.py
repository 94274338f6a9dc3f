"""EKF-SLAM on filterpy (estimators/ekf_slam.py) and the shared association rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
from finite_differences import numeric_jacobian

from comparisons.logs.log import CLUTTER, Log
from comparisons.metrics import align_rigid
from estimators import EKFParams
from estimators.association import NEW_LANDMARK, chi2_gate, choose_landmark
from estimators.ekf_slam import EKFSLAM, SlamEKF
from estimators.landmarks import COUNTER
from estimators.models import (
    DifferentialDrive,
    RangeBearingSensor,
    expected_measurement,
    gaussian_log_likelihood,
    inverse_measurement,
    jacobian_landmark,
    mahalanobis_squared,
    measurement_residual,
    wrap_angle,
)

OFFSET = 30.0
MOTION = DifferentialDrive(155.0, 0.35, 0.6)
SENSOR = RangeBearingSensor(OFFSET, 200.0, math.radians(15.0), -2.09, 1.95)


def make_params(**overrides) -> EKFParams:
    base = EKFParams(motion=MOTION, sensor=SENSOR, start_pose=np.array([100.0, -50.0, 0.4]),
                      start_cov=np.diag([25.0, 16.0, 1e-3]))
    return base.replace(**overrides)


def with_landmarks(est: EKFSLAM, landmarks: np.ndarray) -> EKFSLAM:
    """Start landmarks at the given positions through the estimator's own augmentation."""
    for m in landmarks:
        z = expected_measurement(est.pose, m, OFFSET)
        est._add_landmark(z)
    return est


# --- association rule -------------------------------------------------------------------
def test_chi2_gate_matches_closed_form_for_two_dof():
    for p in (0.5, 0.9, 0.99):
        assert chi2_gate(p, 2) == pytest.approx(-2.0 * math.log(1.0 - p), rel=1e-12)
    with pytest.raises(ValueError):
        chi2_gate(1.0)


def test_choose_landmark_reference_numbers_pick_the_larger_variance_landmark():
    # fastslam_seed_notes: (1500, 0) lies between L1 (1000, 0) and L2 (2000, 0) but is twice as
    # likely to be L2, whose covariance is larger along the line of sight.
    pose = np.array([-30.0, 0.0, 0.0])
    lms = np.array([[500.0, -500.0], [1000.0, 0.0], [2000.0, 0.0]])
    covs = np.array([np.diag([1e4, 1e4]), np.diag([1e4, 1e4]),
                     [[4e4, -1e4], [-1e4, 4e4]]])
    H = jacobian_landmark(pose, lms, OFFSET)
    S = H @ covs @ np.swapaxes(H, -1, -2) + SENSOR.Q
    z = np.array([1500.0, 0.0])
    dz = measurement_residual(z, expected_measurement(pose, lms, OFFSET))
    ll, d2 = gaussian_log_likelihood(dz, S), mahalanobis_squared(dz, S)
    assert np.exp(ll[2]) / np.exp(ll[1]) == pytest.approx(4.1909e-4 / 2.0848e-4, rel=1e-3)
    assert choose_landmark(ll, d2, "likelihood", 1e-4, 9.0) == 2
    # above the best likelihood: a new landmark
    assert choose_landmark(ll, d2, "likelihood", 1e-3, 9.0) == NEW_LANDMARK
    assert choose_landmark(ll, d2, "mahalanobis", 1e-3, chi2_gate(0.99)) == np.argmin(d2)
    assert choose_landmark(ll, d2, "mahalanobis", 1e-3, d2.min() * 0.99) == NEW_LANDMARK


def test_choose_landmark_broadcasts_and_handles_no_candidates():
    rng = np.random.default_rng(1)
    ll = rng.normal(-5, 2, size=(7, 4))
    d2 = rng.uniform(0, 12, size=(7, 4))
    got = choose_landmark(ll, d2, "likelihood", math.exp(-5.0), 9.0)
    for p in range(7):
        expect = int(np.argmax(ll[p])) if ll[p].max() >= -5.0 else NEW_LANDMARK
        assert got[p] == expect
    got = choose_landmark(ll, d2, "mahalanobis", 1.0, 4.0)
    for p in range(7):
        assert got[p] == (int(np.argmin(d2[p])) if d2[p].min() <= 4.0 else NEW_LANDMARK)
    assert choose_landmark(np.zeros(0), np.zeros(0), "likelihood", 1e-3, 9.0) == NEW_LANDMARK
    with pytest.raises(ValueError):
        choose_landmark(ll, d2, "nearest", 1e-3, 9.0)


def test_choose_landmark_never_picks_nan():
    nan = np.nan
    ll = np.array([[nan, -1.0, -3.0], [-2.0, nan, -0.5], [nan, nan, nan], [-1.0, -4.0, -2.0]])
    d2 = np.array([[nan, 2.0, 1.0], [3.0, nan, 0.5], [nan, nan, nan], [1.0, 6.0, 2.0]])
    np.testing.assert_array_equal(choose_landmark(ll, d2, "likelihood", math.exp(-3.5), 9.0),
                                  [1, 2, NEW_LANDMARK, 0])
    np.testing.assert_array_equal(choose_landmark(ll, d2, "mahalanobis", 1.0, 5.0),
                                  [2, 2, NEW_LANDMARK, 0])
    # leading dimensions keep their shape
    assert choose_landmark(ll.reshape(2, 2, 3), d2.reshape(2, 2, 3), "likelihood",
                           math.exp(-3.5), 9.0).shape == (2, 2)


# --- filter mechanics -------------------------------------------------------------------
def test_one_correction_equals_the_update_written_out_by_hand():
    est = with_landmarks(EKFSLAM(make_params(), np.random.default_rng(0)),
                         np.array([[900.0, 300.0], [400.0, 700.0]]))
    est.predict(np.array([40.0, 55.0]))
    x0, P0 = est.ekf.x.copy(), est.ekf.P.copy()
    # a measurement close to landmark 1 (slot 1)
    x, y, th = x0[:3]
    mx, my = x0[5], x0[6]
    z = np.array([math.hypot(mx - x - OFFSET * math.cos(th), my - y - OFFSET * math.sin(th)) + 20,
                  0.0])
    z[1] = math.atan2(my - y - OFFSET * math.sin(th), mx - x - OFFSET * math.cos(th)) - th + 0.05
    out = est.correct(z[None, :])
    assert out.landmark_ids[0] == est.ids[1] and not out.is_new[0]

    # by hand: h, H for landmark 1, S, K, Joseph form
    sx, sy = x + OFFSET * math.cos(th), y + OFFSET * math.sin(th)
    dx, dy = mx - sx, my - sy
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    h = np.array([r, math.atan2(dy, dx) - th])
    ds = OFFSET * np.array([-math.sin(th), math.cos(th)])  # d(sensor)/d(theta)
    H = np.zeros((2, 7))
    H[0, 0], H[0, 1] = -dx / r, -dy / r
    H[1, 0], H[1, 1] = dy / q, -dx / q
    H[0, 2] = -(dx * ds[0] + dy * ds[1]) / r
    H[1, 2] = -(-dy * ds[0] + dx * ds[1]) / q - 1.0
    H[0, 5], H[0, 6] = dx / r, dy / r
    H[1, 5], H[1, 6] = -dy / q, dx / q
    R = np.diag([200.0**2, math.radians(15.0) ** 2])
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    y_ = z - h
    y_[1] = (y_[1] + math.pi) % (2 * math.pi) - math.pi
    x1 = x0 + K @ y_
    A = np.eye(7) - K @ H
    P1 = A @ P0 @ A.T + K @ R @ K.T
    np.testing.assert_allclose(est.ekf.x, x1, rtol=0, atol=1e-9)
    np.testing.assert_allclose(est.ekf.P, P1, rtol=1e-9, atol=1e-9)
    assert out.nis[0] == pytest.approx(y_ @ np.linalg.solve(S, y_), rel=1e-9)


def test_grown_filter_matches_filter_built_at_the_larger_size():
    est = with_landmarks(EKFSLAM(make_params(), np.random.default_rng(0)),
                         np.array([[900.0, 300.0], [400.0, 700.0]]))
    grown = est.ekf
    built = SlamEKF(MOTION, grown.x.copy(), grown.P.copy())  # constructed with dim_x = 7
    assert grown.dim_x == built.dim_x == 7
    for name in ("_I", "F", "Q", "K", "x_prior", "x_post", "P_post"):
        assert np.shape(getattr(grown, name)) == np.shape(getattr(built, name)), name

    def run(ekf: SlamEKF) -> None:
        est.ekf = ekf                       # drive both through the same estimator code
        est.predict(np.array([30.0, 42.0]))
        est._update(np.array([700.0, 0.3]), 0)
        est._update(np.array([600.0, 1.1]), 1)

    run(grown)
    run(built)
    np.testing.assert_allclose(grown.x, built.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grown.P, built.P, rtol=1e-12, atol=1e-12)


def test_marginalising_a_landmark_keeps_the_rest_of_the_gaussian():
    est = with_landmarks(EKFSLAM(make_params(), np.random.default_rng(0)),
                         np.array([[900.0, 300.0], [400.0, 700.0], [-200.0, 500.0]]))
    est.predict(np.array([30.0, 42.0]))
    est._update(np.array([700.0, 0.3]), 0)
    x, P = est.ekf.x.copy(), est.ekf.P.copy()
    ids = est.ids.copy()
    est.tracks[:, COUNTER] = [3, -1, 2]
    est._prune()
    keep = np.r_[0:5, 7:9]
    np.testing.assert_array_equal(est.ids, ids[[0, 2]])
    np.testing.assert_array_equal(est.ekf.x, x[keep])
    np.testing.assert_array_equal(est.ekf.P, P[np.ix_(keep, keep)])
    assert est.ekf._I.shape == (7, 7) and est.ekf.dim_x == 7
    est.predict(np.array([10.0, 10.0]))
    est._update(np.array([650.0, -0.2]), 1)  # still runs at the new size
    assert est.ekf.P.shape == (7, 7)


def test_changes_of_size_stay_in_one_buffer_with_room_to_grow():
    """Appending and removing landmarks writes the covariance in place in the filter's buffer
    (a new one only when the state outgrows it), removals move the last landmarks into the
    removed ones' slots and leave the marginal of the rest (the values: the tests around this
    one); a covariance given from outside is copied, never written."""
    angles = np.linspace(-np.pi, np.pi, 40, endpoint=False)
    ring = 1000.0 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    est = with_landmarks(EKFSLAM(make_params(), np.random.default_rng(0)), ring)
    est.predict(np.array([30.0, 42.0]))
    buffers = [est.ekf._buffer]
    for a in range(12):
        est._add_landmark(np.array([800.0 + 50.0 * a, 0.2 * a - 0.5]))
        if est.ekf._buffer is not buffers[-1]:
            buffers.append(est.ekf._buffer)
        assert est.ekf._P.base is est.ekf._buffer
    # 83 to 107 states with 12 % room each time: two new buffers in twelve appends
    assert len(buffers) == 3
    est.tracks[:, COUNTER] = 1
    est.tracks[[3, 17, 50], COUNTER] = -1
    x, P, ids = est.ekf.x.copy(), est.ekf.P.copy(), est.ids.copy()
    buffer = est.ekf._buffer
    est._prune()
    assert est.ekf._buffer is buffer
    # 49 landmarks are left: the kept ones past slot 48 (49 and 51) fill slots 3 and 17
    slots = np.r_[0:3, 49, 4:17, 51, 18:49]
    order = np.r_[0:3, (3 + 2 * slots[:, None] + np.arange(2)).ravel()]
    np.testing.assert_array_equal(est.ids, ids[slots])
    np.testing.assert_array_equal(est.ekf.x, x[order])
    np.testing.assert_array_equal(est.ekf.P, P[np.ix_(order, order)])
    # a covariance given from outside is copied: the filter's steps never write it
    given = est.ekf.P.copy()
    kept = given.copy()
    est.ekf.P = given
    assert not np.may_share_memory(est.ekf._P, given)
    est.predict(np.array([30.0, 42.0]))
    est._update(np.array([700.0, 0.3]), 0)
    est.tracks[:, COUNTER] = 1
    est.tracks[0, COUNTER] = -1
    est._prune()
    for a in range(4):
        est._add_landmark(np.array([700.0 + 40.0 * a, 0.1 * a]))
    np.testing.assert_array_equal(given, kept)


def test_removing_state_entries_equals_the_marginal_in_the_returned_order():
    """SlamEKF.remove against the fancy-indexed marginal, for random removals (the upper
    triangle stale, as after a flush): the kept entries in ``order``, order's first entries
    the unmoved ones."""
    rng = np.random.default_rng(3)
    for _ in range(60):
        n = int(rng.integers(4, 40))
        A = rng.standard_normal((n, n))
        P = A @ A.T + n * np.eye(n)
        x = rng.standard_normal(n)
        ekf = SlamEKF(MOTION, x, P)
        ekf._P[np.triu_indices(n, 1)] = np.nan           # a stale upper triangle is never read
        ekf._stale = True
        drop = rng.choice(n, size=int(rng.integers(1, n)), replace=False)
        order = ekf.remove(drop)
        kept = np.setdiff1d(np.arange(n), drop)
        np.testing.assert_array_equal(np.sort(order), kept)
        unmoved = kept[kept < len(kept)]
        np.testing.assert_array_equal(order[unmoved], unmoved)
        np.testing.assert_array_equal(ekf.x, x[order])
        np.testing.assert_array_equal(ekf.P, P[np.ix_(order, order)])
        assert ekf.dim_x == len(kept) == ekf.F.shape[0]


def test_augmentation_covariance_is_the_linearised_inverse_measurement():
    est = with_landmarks(EKFSLAM(make_params(), np.random.default_rng(0)),
                         np.array([[900.0, 300.0]]))
    est.predict(np.array([30.0, 42.0]))
    est._update(np.array([800.0, 0.1]), 0)
    x0, P0 = est.ekf.x.copy(), est.ekf.P.copy()
    z = np.array([1200.0, -0.7])
    est._add_landmark(z)
    n = len(x0)

    def augmented(v: np.ndarray) -> np.ndarray:
        return np.concatenate([v[:n], inverse_measurement(v[:3], v[n:], OFFSET)])

    J = numeric_jacobian(augmented, np.concatenate([x0, z]))  # (n+2, n+2) by finite differences
    C = np.zeros((n + 2, n + 2))
    C[:n, :n] = P0
    C[n:, n:] = SENSOR.Q
    expect = J @ C @ J.T
    np.testing.assert_allclose(est.ekf.P, expect, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(est.ekf.x[n:], inverse_measurement(x0[:3], z, OFFSET))


def test_full_state_jacobians_match_finite_differences():
    est = with_landmarks(EKFSLAM(make_params(), np.random.default_rng(0)),
                         np.array([[900.0, 300.0], [400.0, 700.0]]))
    x = est.ekf.x.copy()
    for slot in (0, 1):
        num = numeric_jacobian(lambda v, s=slot: est.hx(v, s), x)
        np.testing.assert_allclose(est.h_jacobian(x, slot), num, rtol=1e-6, atol=1e-9)
    # F set by predict is the Jacobian of the full-state transition
    u = np.array([35.0, 60.0])

    def transition(v: np.ndarray) -> np.ndarray:
        out = v.copy()
        out[:3] = MOTION.move(v[:3], u)
        return out

    est.predict(u)
    np.testing.assert_allclose(est.ekf.F, numeric_jacobian(transition, x), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(est.ekf.x, transition(x), rtol=0, atol=1e-12)


def test_vectorised_innovation_covariance_equals_h_p_ht_plus_r():
    est = with_landmarks(EKFSLAM(make_params(), np.random.default_rng(0)),
                         np.array([[900.0, 300.0], [400.0, 700.0], [-300.0, 200.0]]))
    est.predict(np.array([30.0, 42.0]))
    est._update(np.array([800.0, 0.1]), 0)  # correlate everything
    z = np.array([700.0, 0.5])
    dz, S = est.innovations(z, np.arange(3))
    for k in range(3):
        H = est.h_jacobian(est.ekf.x, k)
        np.testing.assert_allclose(S[k], H @ est.ekf.P @ H.T + SENSOR.Q, rtol=1e-12)
        np.testing.assert_allclose(dz[k], measurement_residual(z, est.hx(est.ekf.x, k)))


def test_heading_stays_wrapped_across_pi():
    est = EKFSLAM(make_params(start_pose=np.array([0.0, 0.0, math.pi - 0.01])),
                  np.random.default_rng(0))
    est.predict(np.array([-10.0, 10.0]))  # turns left by 20/155 rad
    assert -math.pi <= est.pose[2] < math.pi
    assert est.pose[2] == pytest.approx(wrap_angle(math.pi - 0.01 + 20.0 / 155.0))


# --- existence counters -----------------------------------------------------------------
def test_existence_counters_prune_unseen_landmarks_in_view_and_ids_are_not_reused():
    est = EKFSLAM(make_params(start_pose=np.zeros(3), start_cov=np.diag([1e-6, 1e-6, 1e-9])),
                  np.random.default_rng(0))
    ahead, behind = np.array([1000.0, 0.0]), np.array([-1000.0, 0.0])  # behind: out of view
    z = expected_measurement(est.pose, np.stack([ahead, behind]), OFFSET)
    first = est.correct(z)
    assert first.is_new.all() and list(first.landmark_ids) == [0, 1]
    assert list(est.tracks[:, COUNTER]) == [1, 1]
    est.correct(np.zeros((0, 2)))          # ahead: 1 - 1 = 0, kept; behind not in view
    assert list(est.ids) == [0, 1] and list(est.tracks[:, COUNTER]) == [0, 1]
    est.correct(np.zeros((0, 2)))          # ahead: -1, removed
    assert list(est.ids) == [1]
    again = est.correct(expected_measurement(est.pose, ahead, OFFSET)[None, :])
    assert again.is_new[0] and again.landmark_ids[0] == 2   # a new id, never 0 again
    seen = est.correct(expected_measurement(est.pose, ahead, OFFSET)[None, :])
    assert seen.landmark_ids[0] == 2 and est.tracks[list(est.ids).index(2), COUNTER] == 1 - 1 + 2

    off = EKFSLAM(make_params(start_pose=np.zeros(3), existence_counters=False),
                  np.random.default_rng(0))
    off.correct(z)
    for _ in range(3):
        off.correct(np.zeros((0, 2)))
    assert list(off.ids) == [0, 1]


# --- simulated runs: oracle and own association -----------------------------------------
def simulated_log(seed: int = 3, steps: int = 120, clutter: float = 0.3) -> Log:
    """A small noisy run around six landmarks, with true associations and some clutter."""
    rng = np.random.default_rng(seed)
    landmarks = np.array([[0.0, 1500.0], [1500.0, 0.0], [0.0, -1500.0], [-1500.0, 0.0],
                          [900.0, 900.0], [-900.0, -900.0]])
    sensor = RangeBearingSensor(OFFSET, 40.0, math.radians(2.0), -2.0, 2.0, max_range=2500.0)
    motion = DifferentialDrive(155.0, 0.05, 0.1)
    pose = np.array([0.0, -700.0, 0.0])
    true_controls = np.tile([53.4, 66.6], (steps, 1))  # a circle of radius 700 about 0, 1.6 times
    controls, poses, obs, ids, starts = [], [], [], [], [0]
    for u in true_controls:
        pose = motion.move(pose, u)
        poses.append(pose)
        controls.append(motion.sample_controls(u, 1, rng)[0])
        z_hat = expected_measurement(pose, landmarks, OFFSET)
        vis = np.flatnonzero(sensor.in_field_of_view(z_hat))
        z = z_hat[vis] + rng.standard_normal((len(vis), 2)) * [40.0, math.radians(2.0)]
        t = list(vis)
        if rng.random() < clutter:
            z = np.vstack([z, [rng.uniform(300, 2000), rng.uniform(-2, 2)]])
            t.append(CLUTTER)
        z[:, 1] = wrap_angle(z[:, 1])
        obs.append(z)
        ids.extend(t)
        starts.append(starts[-1] + len(z))
    poses_arr = np.array(poses)
    return Log(name="sim", length_unit="mm", timestamps=np.arange(steps, dtype=float),
               controls=np.array(controls), obs_start=np.array(starts), obs_z=np.vstack(obs),
               motion=motion, sensor=sensor, start_pose=np.array([0.0, -700.0, 0.0]),
               start_cov=np.diag([1e-6, 1e-6, 1e-9]), truth_xy=poses_arr[:, :2],
               truth_heading=poses_arr[:, 2], truth_point="centre", landmarks=landmarks,
               landmark_ids=np.arange(len(landmarks)), truth_ids=np.array(ids))


def test_oracle_uses_exactly_the_true_associations():
    from comparisons.runner import run_estimator

    log = simulated_log()
    trace = run_estimator(log, "ekf", EKFParams.from_log(log), np.random.default_rng(0),
                          oracle=True)
    truth = log.truth_ids
    assert np.all(trace.associations[truth == CLUTTER] == -1)
    real = truth >= 0
    # one estimator id per true landmark and vice versa
    pairs = set(zip(truth[real].tolist(), trace.associations[real].tolist(), strict=True))
    assert len(pairs) == len({t for t, _ in pairs}) == len({a for _, a in pairs})
    assert np.all(np.isnan(trace.nis[trace.is_new | ~real]))
    assert np.all(np.isfinite(trace.nis[real & ~trace.is_new]))
    final = trace.final
    assert len(final.landmarks) == len(np.unique(truth[real]))
    # The map is right up to the gauge (the heading drifts a few degrees before the first
    # landmarks pin it): compare after the trajectory's rigid alignment.
    tf = align_rigid(final.trajectory[:, :2], log.truth_xy)
    for t, lid in dict(pairs).items():
        k = list(final.landmark_ids).index(lid)
        assert np.linalg.norm(tf.apply(final.landmarks[k]) - log.landmarks[t]) < 50.0
    np.testing.assert_array_equal(final.associations, trace.associations)


def test_own_association_recovers_the_true_associations_on_a_clean_simulation():
    from comparisons.runner import run_estimator

    # The Mahalanobis gate, wide enough that no true match falls outside it by chance. (The
    # likelihood threshold equivalent to the lecture's 0.001 rejects true matches here, as S
    # includes the pose uncertainty, and starts duplicates.)
    log = simulated_log(clutter=0.0)
    for criterion in ("mahalanobis",):
        params = EKFParams.from_log(log, association=criterion, gate_probability=0.9999)
        trace = run_estimator(log, "ekf", params, np.random.default_rng(0))
        truth = log.truth_ids
        pairs = set(zip(truth.tolist(), trace.associations.tolist(), strict=True))
        assert len(pairs) == len(np.unique(truth)) == len({a for _, a in pairs}), criterion
        err = np.linalg.norm(trace.final.trajectory[:, :2] - log.truth_xy, axis=1)
        assert err.max() < 200.0, criterion


# --- the real Lego log --------------------------------------------------------------------
def test_covariance_stays_symmetric_positive_definite_over_the_lego_run(lego_log):
    est = EKFSLAM(EKFParams.from_log(lego_log), np.random.default_rng(0))
    for k in range(lego_log.num_steps):
        est.predict(lego_log.controls[k])
        est.correct(lego_log.observations(k))
        P = est.ekf.P
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0.0, k
        assert -math.pi <= est.pose[2] < math.pi


@pytest.mark.slow
def test_lego_must_show(lego_log):
    """The lecture's noise (600 mm, 45 deg) with the Mahalanobis gate and no pruning: the issue's
    must-show (ATE <= 70 mm, 6 landmarks, 0 spurious); the shared defaults (200 mm, 15 deg,
    likelihood 0.001, existence counters) also find the six cylinders and nothing spurious."""
    import dataclasses

    from comparisons.metrics.evaluate import evaluate
    from comparisons.runner import run_estimator

    lecture = dataclasses.replace(lego_log.sensor, sigma_range=600.0,
                                  sigma_bearing=math.radians(45.0))
    runs = {
        "lecture": EKFParams.from_log(lego_log, sensor=lecture, association="mahalanobis",
                                       existence_counters=False),
        "defaults": EKFParams.from_log(lego_log),
    }
    for label, params in runs.items():
        m = evaluate(lego_log, run_estimator(lego_log, "ekf", params, np.random.default_rng(0)))
        assert m["landmarks"] == 6 and m["spurious"] == 0 and m["duplicates"] == 0, (label, m)
        assert m["ate_rmse"] <= (70.0 if label == "lecture" else 80.0), (label, m)


def test_structured_predict_and_update_equal_filterpys_dense_ones():
    """SlamEKF's O(n^2) predict and update against filterpy's own (dense) equations."""
    from filterpy.kalman import ExtendedKalmanFilter

    rng = np.random.default_rng(4)
    n = 3 + 2 * 12
    A = rng.standard_normal((n, n))
    P = A @ A.T + n * np.eye(n)
    x = rng.standard_normal(n) * 500.0
    x[2] = 0.3
    ours = SlamEKF(MOTION, x, P)
    dense = SlamEKF(MOTION, x, P)
    u = np.array([30.0, 42.0])
    F = np.eye(n)
    F[:3, :3] = MOTION.jacobian_state(x[:3], u)
    V = MOTION.jacobian_control(x[:3], u)
    Q = np.zeros((n, n))
    Q[:3, :3] = V @ MOTION.control_covariance(u) @ V.T
    for f in (ours, dense):
        f.F, f.Q = F, Q
    ours.predict(u)
    dense.predict_x(u)
    dense.P = F @ dense.P @ F.T + Q
    np.testing.assert_allclose(ours.P, dense.P, rtol=1e-12, atol=1e-9)
    est = EKFSLAM(make_params(), np.random.default_rng(0))
    est.ekf.set_state(ours.x, ours.P)
    z = np.array([800.0, 0.2])
    for slot in (0, 5, 11):
        args = dict(R=SENSOR.Q, args=(slot,), hx_args=(slot,), residual=measurement_residual)
        est.ekf.set_state(ours.x, ours.P)
        est.ekf.update(z, est.h_jacobian, est.hx, **args)
        ref = SlamEKF(MOTION, ours.x, ours.P)
        ExtendedKalmanFilter.update(ref, z, est.h_jacobian, est.hx, **args)
        np.testing.assert_allclose(est.ekf.x, ref.x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(est.ekf.P, ref.P, rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(est.ekf.S, ref.S, rtol=1e-12)


def test_a_steps_pending_updates_equal_filterpys_updates_one_after_the_other():
    """Updates kept pending (read through ``take`` and ``columns``, applied by one rank-2m
    flush) against filterpy's own dense updates applied one after the other, each on the
    posterior of the one before; and a prediction that flushes them, against the dense one."""
    from filterpy.kalman import ExtendedKalmanFilter

    rng = np.random.default_rng(7)
    n = 3 + 2 * 300         # at least DEFER_MIN_STATE; 12 pending columns stay below n / 8
    A = rng.standard_normal((n, n))
    P = A @ A.T + n * np.eye(n)
    x = rng.standard_normal(n) * 500.0
    x[2] = -0.4
    est = EKFSLAM(make_params(), np.random.default_rng(0))
    est.ekf.set_state(x, P)
    ref = SlamEKF(MOTION, x, P)
    for k, slot in enumerate((3, 0, 14, 3, 7, 11)):
        z = np.array([700.0 + 40.0 * k, -1.0 + 0.3 * k])
        args = dict(R=SENSOR.Q, args=(slot,), hx_args=(slot,), residual=measurement_residual)
        est.ekf.update(z, est.h_jacobian, est.hx, **args)
        ExtendedKalmanFilter.update(ref, z, est.h_jacobian, est.hx, **args)
        assert est.ekf._pending == 2 * (k + 1)          # nothing applied to _P yet
        # the short form's P and the Joseph form's differ in round-off, which S (range and
        # bearing variances 4e4 and 0.15: round-off of 1e-9 in its small entries) carries into
        # the next gains
        np.testing.assert_allclose(est.ekf.x, ref.x, rtol=1e-10, atol=1e-9, err_msg=str(k))
        np.testing.assert_allclose(est.ekf.S, ref.S, rtol=1e-10, atol=1e-9)
        rows = rng.integers(0, n, size=(9, 1))
        cols = rng.integers(0, n, size=(1, 4))
        np.testing.assert_allclose(est.ekf.take(rows, cols), ref.P[rows, cols],
                                   rtol=1e-9, atol=1e-8)
        np.testing.assert_allclose(est.ekf.columns(np.array([0, 2, n - 1])),
                                   ref.P[:, [0, 2, n - 1]], rtol=1e-9, atol=1e-8)
    u = np.array([30.0, 42.0])
    F = np.eye(n)
    F[:3, :3] = MOTION.jacobian_state(ref.x[:3], u)
    V = MOTION.jacobian_control(ref.x[:3], u)
    Q = np.zeros((n, n))
    Q[:3, :3] = V @ MOTION.control_covariance(u) @ V.T
    est.ekf.F[:], est.ekf.Q[:] = F, Q
    est.ekf.predict(u)
    assert est.ekf._pending == 0
    ref.predict_x(u)
    P_ref = F @ ref.P @ F.T + Q
    np.testing.assert_allclose(est.ekf.P, P_ref, rtol=1e-9, atol=1e-8)
    np.testing.assert_array_equal(est.ekf.P, est.ekf.P.T)
    assert np.all(np.linalg.eigvalsh(est.ekf.P) > 0)
    # the pending columns are flushed mid-step once they reach n / 8 (76 of them here), and a
    # state below DEFER_MIN_STATE applies every update at once
    # (the pending buffer grows past its first 16 columns on the way; the values are checked
    # against filterpy's dense updates at every update)
    for size, expect in ((n, [2 * k for k in range(1, 38)] + [0, 2]), (23, [0] * 39)):
        other = EKFSLAM(make_params(), np.random.default_rng(0))
        other.ekf.set_state(x[:size], P[:size, :size])
        dense = SlamEKF(MOTION, x[:size], P[:size, :size])
        pending = []
        for k in range(39):
            slot = (5 * k) % ((size - 3) // 2)
            z = np.array([700.0 + 5.0 * k, 0.2 - 0.02 * k])
            args = dict(R=SENSOR.Q, args=(slot,), hx_args=(slot,), residual=measurement_residual)
            other.ekf.update(z, other.h_jacobian, other.hx, **args)
            ExtendedKalmanFilter.update(dense, z, other.h_jacobian, other.hx, **args)
            pending.append(other.ekf._pending)
            some = np.array([0, 2, 3 + 2 * slot, size - 1])
            np.testing.assert_allclose(other.ekf.columns(some), dense.P[:, some], rtol=1e-9,
                                       atol=1e-8)
            np.testing.assert_allclose(other.ekf.x, dense.x, rtol=1e-10, atol=1e-9)  # as above
        assert pending == expect, size
        np.testing.assert_allclose(other.ekf.P, dense.P, rtol=1e-9, atol=1e-8)


@pytest.mark.parametrize("variant", [
    {"association": "likelihood"},
    {"association": "jcbb"},
    {"association": "likelihood", "assignment": "sequential"},
    {"association": "likelihood", "calibrate": ["range_offset", "bearing_offset"]},
    {"oracle": True},
])
def test_deferred_updates_give_the_run_of_updates_applied_one_by_one(monkeypatch, variant):
    """A whole cluttered run with the step's updates kept pending against the same run with
    each update applied to P at once (a flush after every update): the same associations,
    and poses and maps equal up to round-off. The deferral is forced on this small map and
    a step's pending columns left unbounded, so that the pending buffer grows too."""
    import dataclasses

    from comparisons.config import RunConfig, build_params
    from comparisons.runner import run_estimator
    from comparisons.simulator import load_scenario, simulate_seeded
    from estimators import ekf_slam

    log = simulate_seeded(dataclasses.replace(load_scenario("clutter"), steps=120), 2)
    variant = dict(variant)
    oracle = variant.pop("oracle", False)
    params = build_params(log, RunConfig(), "ekf").replace(**variant)
    monkeypatch.setattr(ekf_slam, "DEFER_MIN_STATE", 0)   # this map is smaller than that
    monkeypatch.setattr(ekf_slam, "PENDING_COLUMNS_PER_STATE", 0)
    deferred = run_estimator(log, "ekf", params, np.random.default_rng(0), oracle=oracle)
    update = SlamEKF.update

    def update_at_once(self, *args, **kwargs):
        update(self, *args, **kwargs)
        self.flush()

    monkeypatch.setattr(SlamEKF, "update", update_at_once)
    at_once = run_estimator(log, "ekf", params, np.random.default_rng(0), oracle=oracle)
    assert deferred.final.status == at_once.final.status == "ok"
    np.testing.assert_array_equal(deferred.associations, at_once.associations)
    assert len(np.unique(deferred.associations[deferred.associations >= 0])) >= 6
    np.testing.assert_allclose(deferred.poses, at_once.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(deferred.final.landmarks, at_once.final.landmarks, rtol=0,
                               atol=1e-9)
    np.testing.assert_allclose(deferred.pose_covs, at_once.pose_covs, rtol=1e-9, atol=1e-12)


def test_lower_columns_and_diagonal_blocks_read_the_lower_triangle_and_the_pending_terms(
        monkeypatch):
    """Columns (runs of consecutive ones and single ones) and the landmarks' diagonal blocks,
    read from a stale upper triangle and pending updates, against the mirrored P."""
    from estimators import ekf_slam
    from estimators.ekf_slam import _lower_columns

    rng = np.random.default_rng(5)
    for _ in range(200):
        n = int(rng.integers(1, 30))
        A = rng.standard_normal((n, n))
        S = A + A.T
        stale = np.tril(S) + np.triu(np.full((n, n), np.nan), 1)
        cols = np.unique(rng.integers(0, n, size=int(rng.integers(0, n + 1))))
        np.testing.assert_array_equal(_lower_columns(stale, cols), S[:, cols])
    monkeypatch.setattr(ekf_slam, "DEFER_MIN_STATE", 0)
    monkeypatch.setattr(ekf_slam, "PENDING_COLUMNS_PER_STATE", 1)
    angles = np.linspace(-np.pi, np.pi, 30, endpoint=False)
    est = with_landmarks(EKFSLAM(make_params(), np.random.default_rng(0)),
                         900.0 * np.stack([np.cos(angles), np.sin(angles)], axis=1))
    est.predict(np.array([30.0, 42.0]))
    for slot in (0, 3, 29, 3):
        est._update(expected_measurement(est.pose, est.landmark_means()[slot], OFFSET) + 5.0,
                    slot)
    assert est.ekf._pending == 8
    blocks = est.landmark_covs()
    cols = est.ekf.columns(np.r_[0:3, 9, 10, 62])
    P = est.ekf.P                                       # flushed and mirrored
    idx = 3 + 2 * np.arange(30)[:, None] + np.arange(2)
    np.testing.assert_allclose(blocks, P[idx[:, :, None], idx[:, None, :]], rtol=1e-12,
                               atol=1e-9)
    np.testing.assert_allclose(cols, P[:, np.r_[0:3, 9, 10, 62]], rtol=1e-12, atol=1e-9)
