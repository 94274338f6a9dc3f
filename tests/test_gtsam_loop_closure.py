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
    """The synthetic circle with one logged control 400 longer on both wheels than the robot
    drove (a wheel slip the odometry counts): after it the estimate stands 400 (13 range sigmas)
    ahead of the truth, and no landmark falls inside its gate."""
    log = synthetic_log(steps=90)
    controls = log.controls.copy()
    controls[JUMP_AT] += 400.0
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


@pytest.mark.parametrize("change", [{"loop_closure_matches": len(LANDMARKS) + 1},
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
    figures data/configs/README.md gives for it (1.00 m / 0.916 with two closures; 10.1 m / 0.735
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
