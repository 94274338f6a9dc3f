"""The GTSAM smoother's loop closure by map matching (estimators/gtsam_smoother.py, "Loop
closure"): a log whose odometry jumps once, so that every landmark is started again."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_gtsam_smoother import LANDMARKS, observation_factor_keys, synthetic_log, synthetic_params

import estimators.gtsam_smoother as gs
from comparisons.runner import run_estimator

JUMP_AT = 40
# checked every 5 steps, young = started in the last 20, at least 4 pairs, moved at most 1000
CLOSE = {"loop_closure": True, "loop_closure_shift": 1000.0, "loop_closure_every": 5,
         "loop_closure_window": 20, "loop_closure_matches": 4}


def jumped_log():
    """The synthetic circle with one logged control 385 and 415 longer on the wheels than the
    robot drove (a wheel slip the odometry counts): after it the estimate stands 400 (13 range
    sigmas) ahead of the truth and turned by 0.19 rad, and no landmark falls inside its gate."""
    log = synthetic_log(steps=90)
    controls = log.controls.copy()
    controls[JUMP_AT] += [385.0, 415.0]
    return dataclasses.replace(log, controls=controls)


def run(log, **overrides):
    params = synthetic_params(log, association="mahalanobis", existence_counters=False,
                              **overrides)
    trace = run_estimator(log, "gtsam", params, np.random.default_rng(0))
    return trace, params


def ate(final, log) -> float:
    err = np.linalg.norm(final.trajectory[:, :2] - log.truth_xy, axis=1)
    return float(np.sqrt(np.mean(err ** 2)))


@pytest.fixture(scope="module")
def log():
    return jumped_log()


def test_without_loop_closure_the_landmarks_start_again(log):
    trace, _ = run(log)
    final = trace.final
    assert final.info["loop_closures"] == 0
    assert len(final.landmarks) >= len(LANDMARKS) + 4


def test_loop_closure_merges_the_second_map_into_the_first(log):
    plain, _ = run(log)
    trace, _ = run(log, **CLOSE)
    final = trace.final
    assert final.status == "ok"
    assert final.info["loop_closures"] >= 1
    assert final.info["merged_landmarks"] >= 4
    assert len(final.landmarks) <= len(plain.final.landmarks) - 4
    started = log.obs_step[trace.is_new]            # the step each landmark id started at
    ids = np.flatnonzero(trace.is_new)
    born = dict(zip(trace.associations[ids].tolist(), started.tolist(), strict=True))
    for t in range(len(LANDMARKS)):
        values, counts = np.unique(final.associations[log.truth_ids == t], return_counts=True)
        # most of a landmark's observations, also those after the jump, are with the
        # landmark started before it
        assert born[int(values[np.argmax(counts)])] < JUMP_AT
        assert counts.max() >= 0.75 * counts.sum()
    # no merge joined two true landmarks
    for j in np.unique(final.associations[final.associations >= 0]):
        assert len(np.unique(log.truth_ids[final.associations == j])) == 1
    assert ate(final, log) < 40.0 < 150.0 < ate(plain.final, log)
    assert set(np.unique(final.associations)) <= set(final.landmark_ids.tolist())
    # a merge alone revises no association: the merged ids read as their survivors
    assert final.info["revised_associations"] == 0


def test_the_graph_holds_the_merged_associations(log):
    params = synthetic_params(log, association="mahalanobis", existence_counters=False,
                              **CLOSE)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
        if est.loop_closures:
            break
        before = np.linalg.norm(gs.robot_pose(est.S, est.offset)[:2] - log.truth_xy[k])
    assert est.loop_closures == 1 and k < JUMP_AT + 20
    assoc = np.concatenate(est.assoc_history)
    steps = log.obs_step[:len(assoc)] + 1
    used = assoc >= 0
    want = sorted(zip(steps[used].tolist(), assoc[used].tolist(), strict=True))
    assert sorted(observation_factor_keys(est.graph)) == want
    # online, the estimate moves most of the way back at once: 343 -> 88 (the optimum, which
    # still spreads the one wrong odometry factor over the few observations since the jump)
    now = gs.robot_pose(est.S, est.offset)
    assert before > 300.0
    assert np.linalg.norm(now[:2] - log.truth_xy[k]) < 0.3 * before


def test_the_match_starts_the_optimisation_near_the_truth(log, monkeypatch):
    """The poses since the return and the unmerged young landmarks start where the match's
    motion puts them: nearer the truth (in position and heading) than where they stood."""
    seen = {}
    rebuild = gs.GtsamSmoother._rebuild_from

    def capture(self, assoc, values, what="revision"):
        if what == "loop closure" and "init" not in seen:
            seen["init"], seen["before"], seen["k"] = values, self.isam.calculateEstimate(), self.k
            seen["merged"] = {int(j) for a, b in zip(self.assoc_history, assoc, strict=True)
                              for j in a[a != b].tolist()}
            seen["assoc"] = np.concatenate(assoc)
        return rebuild(self, assoc, values, what)

    monkeypatch.setattr(gs.GtsamSmoother, "_rebuild_from", capture)
    run(log, **CLOSE)
    assert "init" in seen
    steps = range(JUMP_AT + 2, seen["k"] + 1)       # X(i) is the pose after step i - 1
    offset = float(log.sensor.offset)

    def errors(values):
        poses = np.array([gs.robot_pose(values.atPose2(gs.X(i)), offset) for i in steps])
        truth = np.column_stack([log.truth_xy, log.truth_heading])[[i - 1 for i in steps]]
        heading = np.abs(np.angle(np.exp(1j * (poses[:, 2] - truth[:, 2]))))
        return np.linalg.norm(poses[:, :2] - truth[:, :2], axis=1).mean(), heading.mean()

    moved, before = errors(seen["init"]), errors(seen["before"])
    assert before[0] > 300.0 and before[1] > 0.1
    assert moved[0] < 0.3 * before[0] and moved[1] < 0.3 * before[1]
    # the unmerged young landmarks first seen since the return move too, towards their truth
    young = [j for j in range(int(log.num_observations)) if seen["init"].exists(gs.L(j))
             and j not in seen["merged"]
             and not np.allclose(seen["init"].atPoint2(gs.L(j)), seen["before"].atPoint2(gs.L(j)))]
    assert young
    truth = log.truth_ids[:len(seen["assoc"])]
    for j in young:
        true_id = np.bincount(truth[seen["assoc"] == j]).argmax()
        near = [np.linalg.norm(LANDMARKS[true_id] - v.atPoint2(gs.L(j)))
                for v in (seen["init"], seen["before"])]
        assert near[0] < 0.5 * near[1]


def test_no_young_landmark_pairs_with_one_seen_in_its_steps(log, monkeypatch):
    """The search's exclusion mask is exactly 'seen in one step': checked against the
    associations at every call."""
    calls = []
    est_box = {}
    search = gs.match_maps

    def capture(Y, O, tol, sep, shift, allowed):
        est = est_box["est"]
        ids = [[int(np.flatnonzero(np.all(est.lm_mean == q, axis=1))[0]) for q in P]
               for P in (Y, O)]
        co = np.array([[any(y in a and o in a for a in map(set, map(np.ndarray.tolist,
                                                                      est.assoc_history)))
                        for o in ids[1]] for y in ids[0]], dtype=bool)
        calls.append((allowed.copy(), ~co))
        return search(Y, O, tol, sep, shift, allowed)

    monkeypatch.setattr(gs, "match_maps", capture)
    params = synthetic_params(log, association="mahalanobis", existence_counters=False, **CLOSE)
    est = est_box["est"] = gs.GtsamSmoother(params, np.random.default_rng(0))
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    assert calls and any((~mask).any() for mask, _ in calls)   # some pairs are excluded
    for got, want in calls:
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("change", [{"loop_closure_matches": len(LANDMARKS)},
                                    {"loop_closure_shift": 200.0},
                                    {"loop_closure_false_alarms": 1e-12}])
def test_no_loop_closes_beyond_the_bounds(log, change):
    trace, _ = run(log, **(CLOSE | change))
    assert trace.final.info["loop_closures"] == 0


def test_oracle_runs_close_no_loop(log):
    params = synthetic_params(log, loop_closure=True, loop_closure_shift=1000.0, loop_closure_every=5,
                              loop_closure_window=20, loop_closure_matches=3)
    trace = run_estimator(log, "gtsam", params, np.random.default_rng(0), oracle=True)
    assert trace.final.info["loop_closures"] == 0
    np.testing.assert_array_equal(trace.final.associations, trace.associations)


def test_loop_closure_parameters_are_checked():
    from pydantic import ValidationError

    from estimators import GtsamParams
    for bad in ({"loop_closure_matches": 2}, {"loop_closure_every": 0},
                {"loop_closure_window": 0}, {"loop_closure_tolerance": 0.0},
                {"loop_closure_shift": -1.0}, {"loop_closure_false_alarms": 0.0}):
        with pytest.raises(ValidationError):
            GtsamParams(**bad)
    with pytest.raises(ValidationError, match="loop_closure_shift"):
        GtsamParams(loop_closure=True)
    assert not GtsamParams().loop_closure


@pytest.mark.slow
def test_shipped_smoother_on_victoria_park():
    """data/configs/victoria_park.toml's GTSAM smoother closes the park's loops and keeps the
    figures data/configs/README.md gives for it (1.00 m / 0.916 with two closures; 10.2 m / 0.735
    without loop closure), within a margin, inside the issue's targets (2 m, 0.80)."""
    from pathlib import Path

    from comparisons.config import build_params, load_config
    from comparisons.harness import stream_rng
    from comparisons.logs import read_log
    from comparisons.metrics.evaluate import evaluate

    cfg = load_config(Path(__file__).resolve().parents[1] / "data" / "configs"
                      / "victoria_park.toml")
    log = read_log("victoria-park")
    params = build_params(log, cfg, "gtsam")
    assert params.loop_closure and params.reassociate
    trace = run_estimator(log, "gtsam", params, stream_rng(0, "gtsam"))
    m = evaluate(log, trace)
    assert trace.final.status == "ok"
    assert m["loop_closures"] >= 1
    assert m["association_accuracy"] >= 0.88 and m["ate_rmse"] <= 1.5
