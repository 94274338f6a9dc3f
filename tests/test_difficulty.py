"""The association ceiling: the share of observations the association rules get right from the truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from comparisons.logs.log import CLUTTER, UNKNOWN
from comparisons.metrics.difficulty import association_ceiling, log_association_ceiling
from comparisons.simulator import load_scenario, simulate
from estimators.models import RangeBearingSensor, expected_measurement, sensor_position
from estimators.params import LECTURE_MIN_LIKELIHOOD, equivalent_min_likelihood

SENSOR = RangeBearingSensor(offset=30.0, sigma_range=20.0, sigma_bearing=math.radians(2.0))
LANDMARKS = np.array([[1000.0, 0.0], [0.0, 1500.0], [-800.0, -900.0]])
IDS = np.array([7, 8, 9])


def exact_observations(rng, n, sensor=SENSOR):
    """Noise-free observations of random landmarks from random poses, with their true ids."""
    poses = np.column_stack([rng.uniform(-300, 300, size=(n, 2)), rng.uniform(-np.pi, np.pi, n)])
    which = rng.integers(0, len(LANDMARKS), n)
    z = expected_measurement(poses, LANDMARKS[which], sensor.offset)
    return poses, z, IDS[which]


def ceiling(poses, z, ids, min_likelihood=None, gate_probability=0.99, landmarks=LANDMARKS,
            landmark_ids=IDS, sensor=SENSOR):
    if min_likelihood is None:
        min_likelihood = equivalent_min_likelihood(sensor, gate_probability)
    return association_ceiling(poses, landmarks, landmark_ids, z, ids, sensor, min_likelihood,
                               gate_probability)


def test_noise_free_observations_are_all_right():
    poses, z, ids = exact_observations(np.random.default_rng(1), 200)
    c = ceiling(poses, z, ids)
    assert (c.scored, c.nearest, c.likelihood, c.gated, c.ambiguous) == (200, 1.0, 1.0, 1.0, 0.0)


def test_the_sensor_offset_is_part_of_the_model():
    far_ahead = replace(SENSOR, offset=150.0)  # 7.5 range sigmas, 4 bearing sigmas at 1 m
    poses, z, ids = exact_observations(np.random.default_rng(2), 200, far_ahead)
    assert ceiling(poses, z, ids, sensor=far_ahead).gated == 1.0
    assert ceiling(poses, z, ids, sensor=replace(SENSOR, offset=0.0)).gated < 0.5


def test_each_rule_fails_where_it_should():
    pose = np.array([[0.0, 0.0, 0.0]])
    lm = np.array([[1000.0, 0.0], [1000.0, 120.0]])  # 6.8 deg apart seen from the pose
    ids = np.array([1, 2])
    z_true = expected_measurement(pose, lm[0], SENSOR.offset)[0]
    # bearing pushed beyond the midpoint: the other landmark is nearer
    z_wrong = z_true + np.array([0.0, math.radians(4.0)])
    c = ceiling(pose, z_wrong[None], [1], landmarks=lm, landmark_ids=ids)
    assert (c.nearest, c.gated) == (0.0, 0.0)
    # pushed away from both (5 range sigmas): the nearest is still right, but outside the gate
    z_far = z_true + np.array([100.0, 0.0])
    c = ceiling(pose, z_far[None], [1], landmarks=lm, landmark_ids=ids)
    assert (c.nearest, c.likelihood, c.gated, c.ambiguous) == (1.0, 0.0, 0.0, 0.0)
    # halfway in bearing: both inside the gate
    z_mid = z_true + np.array([0.0, math.radians(3.0)])
    c = ceiling(pose, z_mid[None], [1], landmarks=lm, landmark_ids=ids)
    assert c.ambiguous == 1.0
    # the likelihood threshold decides alone: a tiny one accepts, a huge one rejects
    assert ceiling(pose, z_far[None], [1], min_likelihood=1e-30, landmarks=lm,
                   landmark_ids=ids).likelihood == 1.0
    assert ceiling(pose, z_true[None], [1], min_likelihood=1e30, landmarks=lm,
                   landmark_ids=ids).likelihood == 0.0


def test_gate_keeps_its_probability_for_gaussian_noise():
    rng = np.random.default_rng(3)
    n = 20000
    pose = np.zeros((n, 3))
    z = expected_measurement(pose, LANDMARKS[0], SENSOR.offset)
    z = z + rng.normal(size=(n, 2)) * [SENSOR.sigma_range, SENSOR.sigma_bearing]
    c = ceiling(pose, z, np.full(n, IDS[0]), landmarks=LANDMARKS[:1], landmark_ids=IDS[:1])
    assert c.nearest == 1.0
    assert c.gated == pytest.approx(0.99, abs=0.003)
    c95 = ceiling(pose, z, np.full(n, IDS[0]), gate_probability=0.95, landmarks=LANDMARKS[:1],
                  landmark_ids=IDS[:1])
    assert c95.gated == pytest.approx(0.95, abs=0.006)


def test_likelihood_rule_with_the_equivalent_threshold_is_the_gate():
    log = simulate(load_scenario("arena"), np.random.default_rng(4))
    c = log_association_ceiling(log, min_likelihood=equivalent_min_likelihood(log.sensor, 0.99))
    assert c.likelihood == c.gated
    strict = log_association_ceiling(log, min_likelihood=LECTURE_MIN_LIKELIHOOD)
    assert strict.likelihood < c.likelihood  # the lecture's threshold rejects true matches
    assert c.gated <= c.nearest < 1.0


def test_clutter_unknown_and_missing_poses_are_left_out():
    rng = np.random.default_rng(5)
    poses, z, ids = exact_observations(rng, 50)
    ids = ids.copy()
    ids[:5] = CLUTTER
    ids[5:8] = UNKNOWN
    ids[8] = 42  # not in the true map
    poses = poses.copy()
    poses[10:12] = np.nan
    c = ceiling(poses, z, ids)
    assert (c.scored, c.clutter, c.unknown, c.no_pose) == (39, 5, 4, 2)
    assert c.nearest == 1.0
    assert c.clutter_gated == 1.0  # these "clutter" rows are exact observations of landmarks
    empty = ceiling(poses[:5], z[:5], ids[:5])
    assert empty.scored == 0 and math.isnan(empty.nearest)


def test_a_log_whose_truth_is_the_sensor_point_gives_the_same_ceiling():
    log = simulate(load_scenario("arena"), np.random.default_rng(6))
    pose = np.column_stack([log.truth_xy, log.truth_heading])
    moved = replace(log, truth_point="sensor", truth_xy=sensor_position(pose, log.sensor.offset))
    assert log_association_ceiling(moved) == log_association_ceiling(log)


def test_bad_input():
    poses, z, ids = exact_observations(np.random.default_rng(7), 5)
    with pytest.raises(ValueError, match="one row per observation"):
        ceiling(poses[:4], z, ids)
    with pytest.raises(ValueError, match="min_likelihood"):
        ceiling(poses, z, ids, min_likelihood=0.0)
    log = simulate(load_scenario("arena"), np.random.default_rng(8))
    with pytest.raises(ValueError, match="no true landmarks"):
        log_association_ceiling(replace(log, truth_ids=None))
