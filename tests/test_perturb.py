"""Perturbations of a log: noise scale, detection probability, clutter."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import LEGO, require
from scipy import stats

from comparisons.errors import ConfigError
from comparisons.logs.log import CLUTTER, Log
from comparisons.logs.native import read_native, write_native
from comparisons.perturb import clutter_range_limits, perturb
from comparisons.simulator import parse_scenario, simulate
from comparisons.simulator.scenario import SCENARIO_DIR
from estimators.models import expected_measurement, measurement_residual


@pytest.fixture(scope="module")
def base() -> Log:
    """A clutter-free simulated arena with small noise, long enough for statistics."""
    import tomllib

    data = tomllib.loads((SCENARIO_DIR / "arena.toml").read_text())
    data["steps"] = 3000
    data["sensor"].update(sigma_range=10.0, sigma_bearing_deg=1.0, min_range=400.0,
                          clutter_rate=0.0, detection_probability=1.0)
    return simulate(parse_scenario(data, "test"), np.random.default_rng(21))


def errors(log: Log) -> np.ndarray:
    real = log.truth_ids >= 0
    poses = np.column_stack([log.truth_xy, log.truth_heading])[log.obs_step[real]]
    z_hat = expected_measurement(poses, log.landmarks[log.truth_ids[real]], log.sensor.offset)
    return measurement_residual(log.obs_z[real], z_hat)


def is_subsequence_per_step(small: Log, big: Log) -> bool:
    """Every step's observations of ``small`` appear in ``big``'s, in the same order."""
    for k in range(big.num_steps):
        it = iter(map(tuple, big.observations(k)))
        if not all(row in it for row in map(tuple, small.observations(k))):
            return False
    return True


def test_no_perturbation_is_the_same_log(base: Log) -> None:
    assert perturb(base, np.random.default_rng(0)) is base


def test_noise_scale_multiplies_the_noise(base: Log) -> None:
    k = 3.0
    out = perturb(base, np.random.default_rng(1), noise_scale=k)
    assert out.num_observations == base.num_observations
    assert np.array_equal(out.truth_ids, base.truth_ids)
    assert out.sensor == base.sensor  # estimators keep assuming the log's sigmas
    var = errors(out).var(axis=0)
    sig = np.array([base.sensor.sigma_range, base.sensor.sigma_bearing])
    assert np.allclose(var / (k * sig) ** 2, 1.0, rtol=0.05), var / (k * sig) ** 2
    assert np.all((out.obs_z[:, 1] >= -math.pi) & (out.obs_z[:, 1] < math.pi))
    rec = out.info["perturbations"][-1]
    assert rec["noise_scale"] == k and rec["discarded_negative_ranges"] == 0


def test_negative_ranges_are_discarded(base: Log) -> None:
    out = perturb(base, np.random.default_rng(1), noise_scale=60.0)  # sigma 600 vs ranges >= 400
    n = out.info["perturbations"][-1]["discarded_negative_ranges"]
    assert n > 0 and out.num_observations == base.num_observations - n
    assert np.all(out.obs_z[:, 0] >= 0)


def test_detection_probability_drops_observations(base: Log) -> None:
    p = 0.6
    out = perturb(base, np.random.default_rng(2), detection_probability=p)
    N = base.num_observations
    assert out.num_observations / N == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / N))
    assert out.info["perturbations"][-1]["dropped_detections"] == N - out.num_observations
    assert is_subsequence_per_step(out, base)
    # surviving observations keep their own truth ids
    lookup = {tuple(z): t for z, t in zip(map(tuple, base.obs_z), base.truth_ids, strict=True)}
    assert all(lookup[tuple(z)] == t for z, t in zip(out.obs_z, out.truth_ids, strict=True))


def test_clutter_is_added_marked_and_poisson(base: Log) -> None:
    rate = 2.5
    out = perturb(base, np.random.default_rng(3), clutter_rate=rate)
    added = out.truth_ids == CLUTTER
    assert not np.any(base.truth_ids == CLUTTER)
    T = base.num_steps
    per_step = np.bincount(out.obs_step[added], minlength=T)
    assert abs(per_step.mean() - rate) < 4 * math.sqrt(rate / T)
    assert per_step.var() / per_step.mean() == pytest.approx(1.0, abs=0.1)
    assert out.info["perturbations"][-1]["added_clutter"] == added.sum()
    # the original observations are all there, in order
    assert out.num_observations == base.num_observations + added.sum()
    assert is_subsequence_per_step(base, out)
    # uniform in the field of view and the range limits
    lo, hi = clutter_range_limits(base)
    assert lo == base.obs_z[:, 0].min() and hi == base.sensor.max_range
    cz = out.obs_z[added]
    assert stats.kstest(cz[:, 0], stats.uniform(lo, hi - lo).cdf).pvalue > 1e-3
    fmin, fmax = base.sensor.fov_min, base.sensor.fov_max
    assert stats.kstest(cz[:, 1], stats.uniform(fmin, fmax - fmin).cdf).pvalue > 1e-3
    # inserted among the step's observations, not appended: often before the step's last real one
    before_last = 0
    for k in range(T):
        t = out.observation_truth(k)
        if np.any(t >= 0) and np.any(t == CLUTTER):
            before_last += np.flatnonzero(t == CLUTTER)[0] < np.flatnonzero(t >= 0)[-1]
    assert before_last > 0.3 * T


def test_all_three_and_determinism(base: Log, tmp_path: Path) -> None:
    kw = {"clutter_rate": 1.0, "detection_probability": 0.8, "noise_scale": 1.5}
    a = perturb(base, np.random.default_rng(4), **kw)
    b = perturb(base, np.random.default_rng(4), **kw)
    c = perturb(base, np.random.default_rng(5), **kw)
    assert a.obs_z.tobytes() == b.obs_z.tobytes()
    assert a.obs_z.shape != c.obs_z.shape or not np.array_equal(a.obs_z, c.obs_z)
    assert a.obs_start[-1] == a.num_observations and len(a.truth_ids) == a.num_observations
    twice = perturb(a, np.random.default_rng(6), clutter_rate=0.5)
    assert len(twice.info["perturbations"]) == 2
    write_native(a, tmp_path / "p")  # a perturbed log is an ordinary log
    back = read_native(tmp_path / "p")
    assert back.obs_z.tobytes() == a.obs_z.tobytes()
    assert back.info["perturbations"][0]["added_clutter"] == a.info["perturbations"][0][
        "added_clutter"]


def test_log_without_truth_ids_stays_without(base: Log) -> None:
    log = replace(base, truth_ids=None, sensor=replace(base.sensor, max_range=math.inf))
    out = perturb(log, np.random.default_rng(7), clutter_rate=1.0, detection_probability=0.9)
    assert out.truth_ids is None
    # infinite max_range: clutter ranges up to the largest observed range
    assert out.obs_z[:, 0].max() <= log.obs_z[:, 0].max()
    lo, hi = 100.0, 200.0
    out = perturb(log, np.random.default_rng(7), clutter_rate=1.0, range_limits=(lo, hi))
    assert out.info["perturbations"][-1]["clutter_range"] == [lo, hi]


def test_lego_log() -> None:
    from comparisons.logs.lego import read_lego

    log = read_lego(require(LEGO))
    out = perturb(log, np.random.default_rng(8), clutter_rate=2.0, detection_probability=0.5)
    assert out.truth_ids is None and out.num_steps == 278
    rec = out.info["perturbations"][0]
    assert out.num_observations == log.num_observations - rec["dropped_detections"] + rec[
        "added_clutter"]


@pytest.mark.parametrize(("kw", "key"), [
    ({"clutter_rate": -1.0}, "clutter_rate"),
    ({"clutter_rate": math.nan}, "clutter_rate"),
    ({"detection_probability": 1.2}, "detection_probability"),
    ({"noise_scale": 0.5}, "noise_scale"),
    ({"clutter_rate": 1.0, "range_limits": (5.0, 1.0)}, "range_limits"),
])
def test_bad_parameters(base: Log, kw: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        perturb(base, np.random.default_rng(0), **kw)
    assert info.value.key == key
