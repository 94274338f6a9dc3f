"""benchmarks/association_objective.py: the heading error at the observations, the
nearest-neighbour pass from a fixed point and one run's row."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from comparisons.logs.log import true_centre_poses
from comparisons.simulator import load_scenario, simulate
from estimators import GtsamParams
from estimators.gtsam_smoother import degenerate_observations
from estimators.map_objective import clutter_charge, measurement_volume

_SPEC = importlib.util.spec_from_file_location(
    "association_objective",
    Path(__file__).resolve().parents[1] / "benchmarks" / "association_objective.py")
objective = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(objective)


@pytest.fixture(scope="module")
def log():
    return simulate(load_scenario("arena"), np.random.default_rng(1)).head(120)


def clutter(log, params, dropped: int) -> float:
    usable = ~degenerate_observations(log.obs_z, params.sensor.sigma_range)
    return clutter_charge(dropped, log.num_steps,
                          measurement_volume(params.sensor, log.obs_z[usable]), params.sensor)


def test_heading_rms_counts_only_steps_with_observations(log):
    keep = log.obs_step % 3 != 0                 # every third step sees nothing
    counts = np.bincount(log.obs_step[keep], minlength=log.num_steps)
    log = log.with_observations(np.concatenate([[0], np.cumsum(counts)]), log.obs_z[keep],
                                log.truth_ids[keep])
    poses = true_centre_poses(log).copy()
    steps = np.unique(log.obs_step)
    quiet = np.setdiff1d(np.arange(log.num_steps), steps)
    assert len(quiet) and len(steps)
    poses[quiet, 2] += 0.5                       # no observation sees these
    assert objective.heading_rms_at_observations(log, poses) < 1e-9
    poses[steps[::2], 2] += 0.02                 # half of the observed steps 0.02 rad off
    got = objective.heading_rms_at_observations(log, poses)
    # the rigid alignment may absorb a constant part of it, never more than all of it
    assert 0.005 < got <= 0.02 * math.sqrt(0.5) + 1e-9


def test_nearest_pass_from_the_truth_is_the_ceiling_rule(log):
    params = GtsamParams.from_log(log)
    acc = objective.true_pass_accuracy(log, params)
    assert 0.9 < acc <= 1.0
    # ids are scored by majority vote, so a map whose landmarks trade places scores the same
    swapped = objective.nearest_pass_accuracy(log, params, true_centre_poses(log),
                                              log.landmarks[::-1], log.landmark_ids)
    assert swapped == acc
    # a map whose landmarks all stand on the first: every pass picks that one
    piled = np.repeat(log.landmarks[:1], len(log.landmarks), axis=0)
    wrong = objective.nearest_pass_accuracy(log, params, true_centre_poses(log), piled,
                                            log.landmark_ids)
    assert wrong < 0.5


def test_oracle_fixed_point_row(log):
    params = GtsamParams.from_log(log)
    row = objective.fixed_point(log, params, oracle=True)
    assert row["status"] == "ok" and row["run"] == "oracle"
    # the oracle gives no factor to the observations of no landmark (clutter), only to them
    assert row["accuracy"] == 1.0 and row["dropped"] == np.count_nonzero(log.truth_ids < 0)
    assert math.isclose(row["penalised"] - row["objective"], clutter(log, params, row["dropped"]))
    assert row["landmarks"] == len(np.unique(log.truth_ids[log.truth_ids >= 0]))
    own = objective.fixed_point(log, params, oracle=False)
    assert own["run"] == "own"
    assert own["penalised"] >= own["objective"]
    assert math.isclose(own["penalised"] - own["objective"], clutter(log, params, own["dropped"]))
    text = objective.markdown([{"log": "arena", **row}, {"log": "arena", **own},
                               {"log": "arena", "run": "truth", "nearest_pass": 0.9}])
    assert text.count("\n") == 4 and "| arena | oracle | " in text


def test_a_failed_run_is_a_row_of_its_own(log):
    text = objective.markdown([{"log": "x", "run": "own", "status": "failed at step 3: boom"}])
    assert "failed: failed at step 3: boom" in text


def test_nearest_pass_of_an_empty_map_is_none(log):
    params = GtsamParams.from_log(log)
    assert objective.nearest_pass_accuracy(log, params, true_centre_poses(log),
                                           np.zeros((0, 2)), np.zeros(0, dtype=int)) is None
