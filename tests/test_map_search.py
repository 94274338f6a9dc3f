"""The map search of the GTSAM smoother (``map_search = true``) and its parts: the penalised
objective's charges (estimators/map_objective.py), the moves' geometry (estimators/map_search.py),
and the search itself on a synthetic log whose map was damaged on purpose: a landmark's
observations dropped (a birth restores it), a landmark split into two estimates (a removal
merges them back), two landmarks merged into one (separated again)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_gtsam_smoother import LANDMARKS, drive, synthetic_log, synthetic_params

from comparisons.metrics.association import association_scores
from comparisons.runner import run_estimator
from estimators.gtsam_smoother import GtsamSmoother
from estimators.map_objective import (
    clutter_charge,
    measurement_volume,
    penalised_objective,
)
from estimators.map_search import densest_cluster, removal_candidates, split_in_two
from estimators.models import RangeBearingSensor

SENSOR = RangeBearingSensor(0.0, 0.2, 0.05, -1.0, 1.0, 10.0)


def test_clutter_charge_is_the_poisson_likelihood_against_the_gaussian_normaliser():
    volume = 10.0 * 2.0
    got = clutter_charge(4, 100, volume, SENSOR)
    rate = 4 / 100                          # the rate that explains 4 drops in 100 steps best
    nll = rate * 100 - 4 * math.log(rate) + 4 * math.log(volume)
    assert math.isclose(got, nll - 4 * math.log(2 * math.pi * 0.2 * 0.05))
    assert clutter_charge(0, 100, volume, SENSOR) == 0.0
    # a log with few false detections makes each one dear, heavy clutter makes it cheap
    assert clutter_charge(1, 100, volume, SENSOR) > clutter_charge(200, 100, volume, SENSOR) / 200


def test_measurement_volume_takes_the_largest_range_when_the_sensor_has_none():
    z = np.array([[3.0, 0.1], [7.5, -0.2]])
    assert math.isclose(measurement_volume(SENSOR, z), 7.5 * 2.0)
    assert math.isclose(measurement_volume(SENSOR, np.array([[30.0, 0.0]])), 10.0 * 2.0)
    unbounded = RangeBearingSensor(0.0, 0.2, 0.05)
    assert math.isclose(measurement_volume(unbounded, z), 7.5 * 2 * math.pi)


def test_objective_is_the_sum_of_its_terms():
    trajectory = np.zeros((3, 3))
    assoc = np.array([0, 0, -1, -1])
    usable = np.array([True, True, True, False])
    z = np.array([[5.0, 0.0], [5.0, 0.0], [2.0, 0.3], [0.0, 0.0]])
    got = penalised_objective(1.5, assoc, usable, z, np.array([0, 1, 2, 2]), 3, trajectory,
                              np.array([0]), np.array([[5.0, 0.0]]), SENSOR)
    assert (got.dropped, got.landmarks) == (1, 1)
    assert math.isclose(got.landmark_charge, math.log(3))
    assert math.isclose(got.clutter, clutter_charge(1, 3, 5.0 * 2.0, SENSOR))
    assert got.detection > 0                 # seen at 2 of its 3 chances
    assert math.isclose(got.total, 1.5 + got.clutter + got.landmark_charge + got.detection)


def test_split_in_two_separates_two_groups():
    rng = np.random.default_rng(0)
    points = np.vstack([rng.normal([0, 0], 0.05, (30, 2)), rng.normal([0.4, 0.1], 0.05, (20, 2))])
    label = split_in_two(points, 5)
    assert label is not None
    assert len(set(label[:30].tolist())) == 1 and len(set(label[30:].tolist())) == 1
    assert label[0] != label[-1]
    assert split_in_two(points[:9], 5) is None                    # fewer than 2 x min_size
    lopsided = np.vstack([points[:30], [[3.0, 3.0]]])
    assert split_in_two(lopsided, 5) is None                      # one group of one


def test_densest_cluster_keeps_one_point_per_step():
    rng = np.random.default_rng(1)
    group = rng.normal([2.0, 1.0], 0.03, (8, 2))
    stray = rng.uniform(-5, 5, (6, 2)) + 20.0
    points = np.vstack([group, group[:2] + 0.01, stray])
    steps = np.concatenate([np.arange(8), [0, 1], 20 + np.arange(6)])
    got = densest_cluster(points, steps, 0.3, 5)
    assert len(got) == 8 and set(steps[got].tolist()) == set(range(8))
    assert len(densest_cluster(points, steps, 0.3, 9)) == 0      # smaller than min_size
    assert len(densest_cluster(points[:3], steps[:3], 0.3, 5)) == 0


def test_removal_candidates_have_a_neighbour():
    positions = np.array([[0.0, 0.0], [0.3, 0.0], [5.0, 5.0]])
    np.testing.assert_array_equal(removal_candidates(positions, 0.5), [0, 1])
    # the nearest pairs first
    four = np.array([[0.0, 0.0], [0.4, 0.0], [5.0, 5.0], [5.1, 5.0]])
    np.testing.assert_array_equal(removal_candidates(four, 0.5), [2, 3, 0, 1])
    assert len(removal_candidates(positions[:1], 0.5)) == 0


@pytest.fixture(scope="module")
def log():
    return synthetic_log(steps=120, clutter_every=5)


def params(log, **overrides):
    return synthetic_params(log, association="mahalanobis", reassociate=True,
                            robust_kernel=1.345, **overrides)


def finished(log) -> GtsamSmoother:
    est = GtsamSmoother(params(log), np.random.default_rng(0))
    drive(est, log)
    est.finish()
    return est


def damage(est: GtsamSmoother, change) -> None:
    """Rewrite the finished smoother's associations with ``change`` (per-step id arrays, in
    place) and rebuild its graph from them, as a revision would."""
    assoc = [ids.copy() for ids in est.assoc_history]
    change(assoc)
    values = est.isam.calculateEstimate()
    grown = max(int(np.concatenate(assoc).max()) + 1 - len(est.tracks), 0)
    est.tracks = np.concatenate([est.tracks, est.policy.started(grown)])
    est.pruned = np.append(est.pruned, np.zeros(grown, dtype=bool))
    est.gone = np.append(est.gone, np.zeros(grown, dtype=bool))
    est.alias = np.append(est.alias, np.arange(len(est.alias), len(est.alias) + grown))
    if grown:
        values.insert(gtsam_point(len(est.tracks) - 1), values.atPoint2(gtsam_point(0)))
    used = est._rebuild_from(assoc, values, "the test's damage")
    assert used is not None
    est._adopt(assoc, used, "the test's damage")


def gtsam_point(j: int) -> int:
    from gtsam.symbol_shorthand import L
    return L(j)


def accuracy(log, final) -> float:
    return association_scores(final.associations, log.truth_ids,
                              final.landmark_ids)["association_accuracy"]


def observed_most(est: GtsamSmoother) -> int:
    flat = np.concatenate(est.assoc_history)
    return int(np.bincount(flat[flat >= 0]).argmax())


def test_the_undamaged_map_is_a_fixed_point_or_better(log):
    est = finished(log)
    before = est.objective().total
    final = est.search_map()
    info = final.info["map_search"]
    assert info["objective_after"] <= info["objective_before"] + 1e-9
    assert math.isclose(info["objective_before"], before, rel_tol=1e-3)
    assert est.objective().total <= info["objective_after"] + 1e-6
    assert len(final.landmark_ids) == len(LANDMARKS)
    assert accuracy(log, final) > 0.95


def test_a_birth_restores_a_landmark_whose_observations_were_dropped(log):
    est = finished(log)
    good = accuracy(log, est._final())
    j = observed_most(est)
    damage(est, lambda assoc: [ids.__setitem__(ids == j, -1) for ids in assoc])
    assert j not in est._reported()
    damaged = est._final()
    assert accuracy(log, damaged) < good - 0.1
    final = est.search_map()
    info = final.info["map_search"]
    assert info["births"] >= 1
    assert info["objective_after"] < info["objective_before"]
    assert len(final.landmark_ids) == len(LANDMARKS)
    assert accuracy(log, final) >= good - 0.02


def test_a_removal_merges_a_duplicate_back(log):
    est = finished(log)
    good = accuracy(log, est._final())
    j = observed_most(est)
    twin = len(est.tracks)

    def duplicate(assoc):
        for s, ids in enumerate(assoc):
            if s % 2:
                ids[ids == j] = twin
    damage(est, duplicate)
    assert len(est._reported()) == len(LANDMARKS) + 1
    final = est.search_map()
    assert final.info["map_search"]["removals"] >= 1
    assert len(final.landmark_ids) == len(LANDMARKS)
    assert accuracy(log, final) >= good - 0.02


def test_two_merged_landmarks_are_separated_again(log):
    """Here the first re-association already sends the second landmark's observations out of
    the merged one's gate (the two stand 2 km apart), so a birth or a split restores it."""
    est = finished(log)
    good = accuracy(log, est._final())
    flat = np.concatenate(est.assoc_history)
    truth = log.truth_ids
    # two true landmarks rarely seen in the same step, merged into the first one's estimate:
    # the second's observations go to the first where a step does not see both, and are
    # dropped where it does (mutual exclusion)
    seen = {int(t): set(log.obs_step[truth == t].tolist()) for t in np.unique(truth[truth >= 0])}
    a_true, b_true = min(((p, q) for p in seen for q in seen if p < q),
                         key=lambda pq: len(seen[pq[0]] & seen[pq[1]])
                         - 0.01 * min(len(seen[pq[0]]), len(seen[pq[1]])))
    a = int(np.bincount(flat[truth == a_true][flat[truth == a_true] >= 0]).argmax())
    b = int(np.bincount(flat[truth == b_true][flat[truth == b_true] >= 0]).argmax())

    def merge(assoc):
        for ids in assoc:
            ids[ids == b] = -1 if np.any(ids == a) else a
    damage(est, merge)
    assert b not in est._reported()
    assert accuracy(log, est._final()) < good - 0.1
    final = est.search_map()
    info = final.info["map_search"]
    assert info["splits"] + info["births"] >= 1
    assert len(final.landmark_ids) == len(LANDMARKS)
    assert accuracy(log, final) >= good - 0.02


def test_oracle_runs_never_search(log):
    trace = run_estimator(log, "gtsam", params(log, map_search=True), np.random.default_rng(0),
                          oracle=True)
    assert trace.final.info["map_search"] is None


def test_the_multi_hypothesis_smoother_searches_the_kept_one(log):
    hypotheses = [{"association": "likelihood"}]
    trace = run_estimator(log, "gtsam", params(log, map_search=True, hypotheses=hypotheses),
                          np.random.default_rng(0))
    plain = run_estimator(log, "gtsam", params(log, hypotheses=hypotheses),
                          np.random.default_rng(0))
    info = trace.final.info
    assert info["map_search"] is not None and plain.final.info["map_search"] is None
    assert info["hypothesis"] == plain.final.info["hypothesis"]
    assert info["map_search"]["objective_after"] <= min(
        j for j in plain.final.info["hypothesis_objectives"] if j is not None) + 1e-6
