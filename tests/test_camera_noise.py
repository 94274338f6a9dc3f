"""benchmarks/camera_noise.py: the residual table recovers the noise a log was made with."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np

from comparisons.simulator import load_scenario, simulate

_SPEC = importlib.util.spec_from_file_location(
    "camera_noise", Path(__file__).resolve().parents[1] / "benchmarks" / "camera_noise.py")
camera_noise = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(camera_noise)


def test_range_table_recovers_a_spread_that_grows_with_range() -> None:
    rng = np.random.default_rng(3)
    r = rng.uniform(1.0, 6.0, 40_000)
    sd_r, bias_b = 0.04 * r, -0.005
    e = np.column_stack([rng.normal(0.0, sd_r), rng.normal(bias_b, 0.014, len(r))])
    rows = camera_noise.range_table(r, e, (1.0, 2.0, 4.0, 6.0))
    assert [(row["lo"], row["hi"]) for row in rows] == [(1.0, 2.0), (2.0, 4.0), (4.0, 6.0)]
    for row in rows:
        sel = (r >= row["lo"]) & (r < row["hi"])
        assert row["count"] == np.count_nonzero(sel)
        true_sd = 0.04 * np.sqrt(np.mean(r[sel] ** 2))     # the spread of the bin's mixture
        assert abs(row["r_rms"] - true_sd) < 0.03 * true_sd
        assert abs(row["r_median"]) < 0.01
        assert abs(row["b_median"] - bias_b) < 0.001
        assert abs(row["b_robust"] - 0.014) < 0.001
    # a bin with fewer than MIN_COUNT residuals is left out
    assert camera_noise.range_table(r, e, (6.0, 7.0)) == []


def test_truth_residuals_of_a_simulated_log_have_its_sensor_noise() -> None:
    scenario = load_scenario("arena")
    log = simulate(scenario, np.random.default_rng(1))
    ranges, dz = camera_noise.truth_residuals(log)
    assert len(ranges) > 500 and dz.shape == (len(ranges), 2)
    np.testing.assert_array_less(-1e-9, ranges)
    sr, sb = scenario.sensor.sigma_range, scenario.sensor.sigma_bearing
    assert abs(np.std(dz[:, 0]) - sr) < 0.1 * sr
    assert abs(np.std(dz[:, 1]) - sb) < 0.1 * sb
    assert abs(np.mean(dz[:, 1])) < 4.0 * sb / math.sqrt(len(dz))   # unbiased: 4 standard errors
