"""benchmarks/camera_noise.py: the residuals are those of the shared model at the true pose and
landmark, and the table recovers the noise they were made with."""

from __future__ import annotations

import importlib.util
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from comparisons.logs.log import CLUTTER, UNKNOWN
from comparisons.simulator import load_scenario, simulate
from estimators.models.measurement import expected_measurement, sensor_position

_SPEC = importlib.util.spec_from_file_location(
    "camera_noise", Path(__file__).resolve().parents[1] / "benchmarks" / "camera_noise.py")
camera_noise = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(camera_noise)


def _log_with_known_residuals(rng: np.random.Generator):
    """A simulated log rewritten so that its residuals are known exactly: landmark ids that are
    neither contiguous nor in order, truth at the sensor point (offset 30), a clutter and an
    unknown observation, and one bearing a whole turn away from its residual."""
    log = simulate(load_scenario("arena"), rng)
    assert log.sensor.offset != 0.0
    n_lm = len(log.landmark_ids)
    order = rng.permutation(n_lm)
    new_ids = 9 + 3 * np.arange(n_lm)[order]             # id of the landmark stored at row i
    landmarks = log.landmarks[order]
    old_row = {int(j): i for i, j in enumerate(log.landmark_ids)}
    new_row = {int(order[i]): i for i in range(n_lm)}
    truth = np.array([new_ids[new_row[old_row[int(t)]]] if t >= 0 else t
                      for t in log.truth_ids])
    truth[[3, 7]] = CLUTTER, UNKNOWN
    mapped = np.flatnonzero(truth >= 0)
    centre = np.column_stack([log.truth_xy, log.truth_heading])
    m = landmarks[[int(np.flatnonzero(new_ids == t)[0]) for t in truth[mapped]]]
    z_true = expected_measurement(centre[log.obs_step[mapped]], m, log.sensor.offset)
    dz = np.column_stack([rng.normal(0.0, 5.0, len(mapped)), rng.normal(0.0, 0.02, len(mapped))])
    z = log.obs_z.copy()
    z[mapped] = z_true + dz
    # one bearing written a turn away (the same direction): its residual is dz, not dz + 2 pi
    z[mapped[0], 1] += 2.0 * math.pi
    sensor_xy = sensor_position(centre, log.sensor.offset)
    out = replace(log, obs_z=z, truth_ids=truth, landmark_ids=new_ids, landmarks=landmarks,
                  truth_xy=sensor_xy, truth_point="sensor")
    return out, z_true, dz, mapped


def test_truth_residuals_are_the_shared_model_at_the_true_pose_and_landmark() -> None:
    log, z_true, dz, mapped = _log_with_known_residuals(np.random.default_rng(5))
    ranges, got = camera_noise.truth_residuals(log)
    assert len(ranges) == len(mapped)                  # clutter and unknown ones left out
    np.testing.assert_allclose(ranges, z_true[:, 0], rtol=0, atol=1e-9)   # true ranges
    np.testing.assert_allclose(got, dz, rtol=0, atol=1e-9)


def test_range_table_recovers_a_spread_that_grows_with_range() -> None:
    rng = np.random.default_rng(3)
    r = rng.uniform(1.0, 6.0, 40_000)
    bias_b, sd_b = -0.005, 0.014
    e = np.column_stack([rng.normal(0.0, 0.04 * r), rng.normal(bias_b, sd_b, len(r))])
    rows = camera_noise.range_table(r, e, (1.0, 2.0, 4.0, 6.0))
    assert [(row["lo"], row["hi"]) for row in rows] == [(1.0, 2.0), (2.0, 4.0), (4.0, 6.0)]
    for row in rows:
        sel = (r >= row["lo"]) & (r < row["hi"])
        assert row["count"] == np.count_nonzero(sel)
        true_rms = 0.04 * np.sqrt(np.mean(r[sel] ** 2))     # the spread of the bin's mixture
        assert abs(row["r_rms"] - true_rms) < 0.03 * true_rms
        assert abs(row["r_median"]) < 0.01
        assert abs(row["b_median"] - bias_b) < 0.001
        assert abs(row["b_robust"] - sd_b) < 0.001                       # about the median
        assert abs(row["b_rms"] - math.hypot(sd_b, bias_b)) < 0.001      # about zero
    narrow = camera_noise.range_table(r, e, (3.0, 3.1))[0]   # nearly one Gaussian: MAD = sd
    assert abs(narrow["r_robust"] - 0.04 * 3.05) < 0.1 * 0.04 * 3.05


def test_range_table_bins_are_half_open_and_sparse_bins_left_out() -> None:
    k = camera_noise.MIN_COUNT
    r = np.concatenate([np.full(k - 1, 1.0), np.full(k, 2.0)])   # exactly on the edges
    e = np.zeros((len(r), 2))
    rows = camera_noise.range_table(r, e, (1.0, 2.0, 3.0))
    assert [(row["lo"], row["count"]) for row in rows] == [(2.0, k)]
    with pytest.raises(ValueError, match="increasing"):
        camera_noise.range_table(r, e, (1.0, 1.0, 3.0))


def test_bearing_line_recovers_a_latency_and_a_bias() -> None:
    """Bearings written as tau omega + b0 + noise against the true heading's rate: the line
    finds tau and b0, and an outlier beyond MAX_BEARING_RESIDUAL does not move it."""
    rng = np.random.default_rng(2)
    log = simulate(load_scenario("arena"), rng)
    centre = np.column_stack([log.truth_xy, log.truth_heading])
    assert log.truth_point == "centre"
    omega = np.gradient(np.unwrap(log.truth_heading), log.timestamps)
    assert np.std(omega) > 0.05                        # the arena turns
    mapped = np.flatnonzero(log.truth_ids >= 0)
    order = {int(j): i for i, j in enumerate(log.landmark_ids)}
    m = log.landmarks[[order[int(t)] for t in log.truth_ids[mapped]]]
    z_true = expected_measurement(centre[log.obs_step[mapped]], m, log.sensor.offset)
    tau, b0 = 0.04, -0.012
    z = log.obs_z.copy()
    z[mapped] = z_true
    z[mapped, 1] += tau * omega[log.obs_step[mapped]] + b0 + rng.normal(0, 0.002, len(mapped))
    z[mapped[5], 1] += 1.0                             # an outlier
    fit = camera_noise.bearing_against_yaw_rate(replace(log, obs_z=z))
    assert fit["count"] == len(mapped) - 1
    assert abs(fit["tau"] - tau) < 0.004 and abs(fit["b0"] - b0) < 0.001
    assert fit["rms_about_line"] < 0.0025 < fit["rms"]
    exact = log.obs_z.copy()
    exact[mapped] = z_true
    exact[mapped, 1] += b0                             # a bias and no latency
    flat = camera_noise.bearing_against_yaw_rate(replace(log, obs_z=exact))
    assert abs(flat["tau"]) < 1e-9 and abs(flat["b0"] - b0) < 1e-9
