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
from comparisons.metrics.evaluate import evaluate
from comparisons.runner import run_estimator
from estimators.gtsam_smoother import GtsamSmoother
from estimators.landmarks import HITS
from estimators.map_objective import (
    clutter_charge,
    drop_price,
    loss_bound,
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


def test_clutter_charge_does_not_depend_on_the_length_unit():
    in_m = clutter_charge(7, 300, 9.0 * 1.1, RangeBearingSensor(0.0, 0.18, 0.03))
    in_mm = clutter_charge(7, 300, 9000.0 * 1.1, RangeBearingSensor(0.0, 180.0, 0.03))
    assert math.isclose(in_m, in_mm)


def test_drop_price_is_what_one_more_drop_adds():
    volume = 10.0 * 2.0
    for n in (0, 3, 400):
        assert math.isclose(drop_price(n, 100, volume, SENSOR),
                            clutter_charge(n + 1, 100, volume, SENSOR)
                            - clutter_charge(n, 100, volume, SENSOR))
    # dear where drops are rare, cheap in heavy clutter
    assert drop_price(3, 100, volume, SENSOR) > drop_price(400, 100, volume, SENSOR)


@pytest.mark.parametrize("huber", [None, 1.345, 3.0])
@pytest.mark.parametrize("price", [0.3, 2.0, 10.0])
def test_loss_bound_is_where_the_factor_loss_reaches_the_price(huber, price):
    """Against GTSAM's own loss of a (robust) 2-d unit noise model at the bound's distance."""
    import gtsam

    unit = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    model = unit if huber is None else gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(huber), unit)
    d2 = loss_bound(price, huber)
    assert math.isclose(model.loss(d2), price, rel_tol=1e-9)
    assert model.loss(0.99 * d2) < price < model.loss(1.01 * d2)
    assert loss_bound(0.0, huber) == 0.0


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
    # seen at 2 of its 3 chances (the unusable observation is no detection): p = 2/3
    assert math.isclose(got.detection, -(2 * math.log(2 / 3) + math.log(1 / 3)))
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
    return synthetic_params(log, **{"association": "mahalanobis", "reassociate": True,
                                    "robust_kernel": 1.345, **overrides})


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
    first = len(est.tracks)
    grown = max(int(np.concatenate(assoc).max()) + 1 - first, 0)
    est._grow(grown)
    seed = values.atPoint2(gtsam_point(int(est._reported()[0])))
    for j in range(first, first + grown):       # new ids start on a landmark of the graph
        values.insert(gtsam_point(j), seed)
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
    searched = est.search_map()
    info = est.map_search_info
    assert info["objective_after"] <= info["objective_before"] + 1e-9
    assert math.isclose(info["objective_before"], before, rel_tol=1e-3)
    final = est._final() if searched is None else searched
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
    # the policy state counts the born landmark's hits as an online one's: every observation
    # but the first, which starts it
    flat = np.concatenate(est.assoc_history)
    counts = np.bincount(flat[flat >= 0], minlength=len(est.tracks))
    live = np.flatnonzero(~est.gone)
    assert live.max() >= len(est.tracks) - info["births"]   # a born landmark is among them
    np.testing.assert_array_equal(est.tracks[live, HITS], counts[live] - 1)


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


@pytest.fixture(scope="module")
def pair_log():
    """The six landmarks and a seventh 300 (mm) from the first: inside its gate from afar."""
    return synthetic_log(steps=120, clutter_every=5,
                         landmarks=np.vstack([LANDMARKS, [[1500.0, 300.0]]]))


def merged_pair(log) -> tuple[GtsamSmoother, int, int]:
    """A finished smoother on ``log`` whose estimates of true landmarks 0 and 6 were merged
    into the first: the second's observations go to it where a step does not see both, and are
    dropped where it does (mutual exclusion). Returns (smoother, survivor, merged id)."""
    est = finished(log)
    flat = np.concatenate(est.assoc_history)
    truth = log.truth_ids
    a = int(np.bincount(flat[(truth == 0) & (flat >= 0)]).argmax())
    b = int(np.bincount(flat[(truth == 6) & (flat >= 0)]).argmax())
    assert a != b

    def merge(assoc):
        for ids in assoc:
            ids[ids == b] = -1 if np.any(ids == a) else a
    damage(est, merge)
    assert b not in est._reported()
    return est, a, b


def test_a_split_separates_two_merged_landmarks(pair_log):
    est, a, _ = merged_pair(pair_log)
    state = est._settle([ids.copy() for ids in est.assoc_history], est.isam.calculateEstimate(),
                        est._reported(), 20)
    new = len(est.tracks)
    splits = [trial for kind, trial in est._map_moves(state, new)
              if kind == "split" and np.any(np.concatenate(trial[0])[
                  np.concatenate(state.assoc) == a] == new)]
    assert len(splits) == 1                   # the merged landmark's split
    got = est._settle(*splits[0], 20)
    assert got.objective.total < state.objective.total - 100
    flat = np.concatenate(got.assoc)
    scores = association_scores(flat, pair_log.truth_ids, got.targets)
    assert scores["association_accuracy"] > 0.98
    # the two halves hold the two true landmarks
    truth = pair_log.truth_ids
    assert {int(np.bincount(truth[flat == j]).argmax()) for j in (a, new)} == {0, 6}


def test_two_merged_landmarks_are_separated_again(pair_log):
    est, _, _ = merged_pair(pair_log)
    good = 1.0
    assert accuracy(pair_log, est._final()) < good - 0.05
    final = est.search_map()
    info = final.info["map_search"]
    assert info["splits"] + info["births"] >= 1    # a split or a birth from the drops
    assert len(final.landmark_ids) == len(LANDMARKS) + 1
    assert accuracy(pair_log, final) > 0.98


def test_oracle_runs_never_search(log):
    trace = run_estimator(log, "gtsam", params(log, map_search=True), np.random.default_rng(0),
                          oracle=True)
    assert trace.final.info["map_search"] is None


def test_the_multi_hypothesis_smoother_searches_the_kept_one():
    """Hypotheses that end at different fixed points: the search starts from the kept one's,
    and the hypotheses' own objectives are those of a run without the search."""
    log = synthetic_log(clutter_every=3)
    hypotheses = [{"association": "likelihood"}, {"track_confirmation": (2, 3)}]
    trace = run_estimator(log, "gtsam", params(log, map_search=True, hypotheses=hypotheses),
                          np.random.default_rng(0))
    plain = run_estimator(log, "gtsam", params(log, hypotheses=hypotheses),
                          np.random.default_rng(0))
    info, without = trace.final.info, plain.final.info
    objectives = without["hypothesis_objectives"]
    assert len({round(j, 3) for j in objectives}) > 1, "the case needs distinct fixed points"
    assert info["map_search"] is not None and without["map_search"] is None
    np.testing.assert_allclose(info["hypothesis_objectives"], objectives, rtol=1e-9)
    kept = info["hypothesis"]
    assert kept == without["hypothesis"]
    assert math.isclose(info["map_search"]["objective_before"], objectives[kept], rel_tol=1e-3)
    assert info["map_search"]["objective_after"] <= objectives[kept] + 1e-6
    metrics = evaluate(log, trace)
    for key, move in (("born_landmarks", "births"), ("split_landmarks", "splits"),
                      ("removed_landmarks", "removals")):
        assert metrics[key] == info["map_search"][move]
    assert evaluate(log, plain)["born_landmarks"] is None


def test_map_search_needs_the_final_reassociation(log):
    with pytest.raises(ValueError, match="reassociate"):
        params(log, map_search=True, reassociate=False)


def test_the_search_runs_with_a_calibration(log):
    """With ``calibrate`` the moves' points come through the calibrated inverse: the search runs
    and never raises J."""
    trace = run_estimator(log, "gtsam", params(log, map_search=True, calibrate=["range_scale"]),
                          np.random.default_rng(0))
    info = trace.final.info["map_search"]
    assert trace.final.status == "ok" and info is not None
    assert info["objective_after"] <= info["objective_before"] + 1e-9
    assert "range_scale" in trace.final.info["calibration"]


def test_hypotheses_finish_without_the_search(log):
    """Each hypothesis finishes as it would alone without the search; only the kept one
    searches (its cost is one search, not one per hypothesis)."""
    from estimators.gtsam_hypotheses import MultiHypothesisSmoother

    multi = MultiHypothesisSmoother(params(log, map_search=True,
                                           hypotheses=[{"association": "likelihood"}]),
                                    np.random.default_rng(0))
    assert multi.params.map_search
    assert all(not m.params.map_search for m in multi.members)
