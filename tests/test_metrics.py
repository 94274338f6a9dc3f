"""Metrics: alignment, ATE (cross-checked against evo), RPE, map matching, association, NEES."""

from __future__ import annotations

import numpy as np
import pytest

from comparisons.logs.log import CLUTTER, UNKNOWN
from comparisons.metrics import align_rigid, ate, match_map, rpe
from comparisons.metrics.association import association_scores
from comparisons.metrics.consistency import chi2_mean_bounds, pose_nees
from comparisons.runner import run_estimator
from estimators import DeadReckoningParams


def rotate(points, angle, t):
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, -s], [s, c]]).T + t


def test_alignment_recovers_a_rigid_motion():
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(50, 2)) * 100
    est = rotate(truth, -0.7, np.array([30.0, -12.0]))
    tf = align_rigid(est, truth)
    assert np.allclose(tf.apply(est), truth, atol=1e-9)
    assert ate(est, truth) == pytest.approx(0.0, abs=1e-9)


def test_alignment_ignores_rows_without_truth():
    rng = np.random.default_rng(2)
    truth = rng.normal(size=(30, 2))
    est = rotate(truth, 0.3, np.array([1.0, 2.0]))
    truth_gappy = truth.copy()
    truth_gappy[::3] = np.nan
    assert ate(est, truth_gappy) == pytest.approx(0.0, abs=1e-9)


def test_scaled_alignment_recovers_scale_and_leaves_no_error():
    rng = np.random.default_rng(12)
    truth = rng.normal(size=(40, 2)) * 500
    est = rotate(truth * 0.9, -0.7, np.array([30.0, 12.0]))
    tf = align_rigid(est, truth, with_scale=True)
    assert tf.scale == pytest.approx(1 / 0.9, rel=1e-12)
    assert ate(est, truth, tf) == pytest.approx(0.0, abs=1e-9)
    assert ate(est, truth) > 10  # the rigid alignment keeps the scale error
    assert align_rigid(est, truth).scale == 1.0
    cov = np.eye(2) * 4.0
    np.testing.assert_allclose(tf.apply_covariance(cov), cov / 0.81, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):
        align_rigid(np.zeros((5, 2)), truth[:5], with_scale=True)


def evo_ape(est_xy, est_yaw, ref_xy, t, correct_scale=False):
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    def traj(xy, yaw):
        xyz = np.column_stack([xy, np.zeros(len(xy))])
        quat = np.column_stack([np.cos(yaw / 2), np.zeros(len(xy)), np.zeros(len(xy)), np.sin(yaw / 2)])
        return PoseTrajectory3D(positions_xyz=xyz, orientations_quat_wxyz=quat, timestamps=t)

    ref, est = traj(ref_xy, np.zeros(len(ref_xy))), traj(est_xy, est_yaw)
    est.align(ref, correct_scale=correct_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_statistic(metrics.StatisticsType.rmse)


def test_ate_matches_evo_on_a_noisy_trajectory():
    rng = np.random.default_rng(3)
    t = np.arange(200.0)
    truth = np.column_stack([np.cos(t / 30) * 1000, np.sin(t / 20) * 700])
    est = rotate(truth + rng.normal(size=truth.shape) * 40 + np.cumsum(rng.normal(size=truth.shape), 0),
                 0.4, np.array([200.0, -50.0]))
    ours = ate(est, truth)
    assert ours > 10
    assert ours == pytest.approx(evo_ape(est, np.zeros(len(t)), truth, t), rel=1e-9)


def test_scaled_ate_matches_evo_correct_scale():
    rng = np.random.default_rng(13)
    t = np.arange(150.0)
    truth = np.column_stack([np.cos(t / 25) * 900, np.sin(t / 15) * 600])
    est = rotate(0.93 * truth + rng.normal(size=truth.shape) * 30, 1.1, np.array([-80.0, 40.0]))
    ours = ate(est, truth, align_rigid(est, truth, with_scale=True))
    assert ours < ate(est, truth)
    assert ours == pytest.approx(evo_ape(est, np.zeros(len(t)), truth, t, correct_scale=True),
                                 rel=1e-9)


def test_ate_matches_evo_on_lego_dead_reckoning(lego_log):
    trace = run_estimator(lego_log, "deadreckoning", DeadReckoningParams.from_log(lego_log),
                          np.random.default_rng(0))
    pts = lego_log.truth_point_of(trace.final.trajectory)
    ours = ate(pts, lego_log.truth_xy)
    theirs = evo_ape(pts, trace.final.trajectory[:, 2], lego_log.truth_xy,
                     lego_log.timestamps)
    assert ours == pytest.approx(theirs, rel=1e-9)


def test_rpe_zero_for_rigidly_moved_path_and_positive_for_drift():
    t = np.arange(100.0)
    truth = np.column_stack([t * 10, np.sin(t / 5) * 100])
    assert rpe(rotate(truth, 1.0, np.array([5.0, 5.0])), truth, 10) == pytest.approx(0, abs=1e-9)
    drift = truth + np.column_stack([t * 0.5, np.zeros_like(t)])
    assert rpe(drift, truth, 10) > 1.0


def test_map_matching_counts():
    truth = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]])
    est = np.array([[10.0, 0.0],      # found (L0)
                    [-60.0, 20.0],    # duplicate of L0
                    [1000.0, 40.0],   # found (L1)
                    [5000.0, 5000.0]])  # spurious
    m = match_map(est, truth, gate=300.0)
    assert (m.spurious, m.duplicates, m.missed) == (1, 1, 1)
    assert m.rmse == pytest.approx(np.sqrt((10**2 + 40**2) / 2))
    assert sorted(map(tuple, m.pairs)) == [(0, 0), (2, 1)]


def test_association_scores():
    truth = np.array([5, 5, 7, 7, 5, CLUTTER, 7, UNKNOWN, 5])
    assoc = np.array([0, 0, 1, 1, 2, 3, 0, 0, 0])
    s = association_scores(assoc, truth, final_ids=np.array([0, 1, 2, 3]))
    # labels: 0 -> 5, 1 -> 7, 2 -> 5 (a duplicate: 0 is 5's primary), 3 -> clutter;
    # of the 8 known: obs 0, 1, 2, 3, 5, 8 correct
    assert s["association_accuracy"] == pytest.approx(6 / 8)
    assert s["false_new"] == 1          # landmark 2 started for true 5, which had landmark 0
    assert s["wrong_merges"] == 1       # obs 6 (true 7) put into landmark 0 (label 5)
    assert s["clutter_merged"] == 0
    assert s["clutter_landmarks"] == 1


def test_merged_landmarks_are_not_accurate():
    truth = np.array([5, 5, 5, 7, 7])
    s = association_scores(np.zeros(5, dtype=int), truth, final_ids=np.array([0]))
    # one estimate for both: it is labelled 5, so 7's observations are wrong merges
    assert s["association_accuracy"] == pytest.approx(3 / 5)
    assert s["wrong_merges"] == 2


def test_one_landmark_per_observation_is_not_accurate():
    truth = np.array([5, 5, 5, 7, 7, 7])
    s = association_scores(np.arange(6), truth, final_ids=np.arange(6))
    assert s["association_accuracy"] == pytest.approx(2 / 6)
    assert s["false_new"] == 4


def test_nees_of_consistent_samples_is_near_three():
    rng = np.random.default_rng(4)
    T = 4000
    cov = np.array([[4.0, 1.0, 0.1], [1.0, 3.0, 0.0], [0.1, 0.0, 0.05]])
    truth = np.zeros((T, 3))
    est = rng.multivariate_normal(np.zeros(3), cov, size=T)
    nees = pose_nees(est, np.broadcast_to(cov, (T, 3, 3)), truth[:, :2], truth[:, 2])
    lo, hi = chi2_mean_bounds(3, T)
    assert lo < nees.mean() < hi
    nees_over = pose_nees(est, np.broadcast_to(cov / 4, (T, 3, 3)), truth[:, :2], truth[:, 2])
    assert nees_over.mean() > hi
