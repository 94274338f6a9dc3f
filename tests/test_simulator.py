"""The simulator: determinism, noise statistics equal to the declared models, ground truth
consistent with the sensor, scenarios and their errors, dead reckoning on the arena."""

from __future__ import annotations

import argparse
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats

from comparisons.commands import simulate as simulate_command
from comparisons.errors import ConfigError
from comparisons.logs.log import CLUTTER, Log
from comparisons.logs.native import read_native
from comparisons.runner import run_estimator
from comparisons.simulator import (
    SCENARIO_DIR,
    default_log,
    load_scenario,
    parse_scenario,
    scenario_names,
    simulate,
    simulate_seeded,
)
from comparisons.simulator.world import distance_to_segments, path_segments
from estimators import DeadReckoningParams
from estimators.models import (
    DifferentialDrive,
    expected_measurement,
    measurement_residual,
    wrap_angle,
)


def raw(name: str) -> dict[str, Any]:
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


def variant(name: str, **sections: dict[str, Any]) -> Any:
    """A shipped scenario with some keys replaced (section "" = top level)."""
    data = raw(name)
    for section, values in sections.items():
        target = data if section == "top" else data.setdefault(section, {})
        target.update(values)
    return parse_scenario(data, source=f"{name}-variant")


def run_cli(tmp: Path, *argv: str) -> int:
    parser = argparse.ArgumentParser()
    simulate_command.add_arguments(parser)
    return simulate_command.main(parser.parse_args(list(argv)))


def true_poses_before(log: Log) -> np.ndarray:
    """The true pose before each step's control (T, 3): start pose, then the truth of k - 1."""
    poses = np.column_stack([log.truth_xy, log.truth_heading])
    return np.vstack([log.start_pose, poses[:-1]])


# ------------------------------------------------------------------------------ determinism

def test_simulate_command_is_byte_identical_and_seed_matters(tmp_path: Path) -> None:
    for name, seed in (("A", "1"), ("B", "1"), ("C", "2")):
        assert run_cli(tmp_path, "--scenario", "arena", "--seed", seed,
                       "--out", str(tmp_path / name)) == 0
    files = sorted(p.name for p in (tmp_path / "A").iterdir())
    assert files == [".slam-compare-run", "landmarks.txt", "manifest.toml", "observations.txt",
                     "steps.txt", "truth.txt"]
    for f in files:
        assert (tmp_path / "A" / f).read_bytes() == (tmp_path / "B" / f).read_bytes(), f
    differ = [f for f in files
              if (tmp_path / "A" / f).read_bytes() != (tmp_path / "C" / f).read_bytes()]
    assert {"steps.txt", "observations.txt", "truth.txt"} <= set(differ)


def test_simulate_is_registered_in_the_cli() -> None:
    from comparisons.cli import COMMANDS

    assert ("simulate", "simulate") in {(c[0], c[1]) for c in COMMANDS}


def test_written_log_reads_back_as_simulated(tmp_path: Path) -> None:
    run_cli(tmp_path, "--scenario", "dense", "--seed", "3", "--out", str(tmp_path / "d"))
    log = simulate_seeded("dense", 3)
    back = read_native(tmp_path / "d")
    for name in ("controls", "obs_z", "obs_start", "truth_xy", "truth_heading", "truth_ids",
                 "landmarks", "timestamps"):
        assert getattr(back, name).tobytes() == getattr(log, name).tobytes(), name
    assert back.info["seed"] == 3 and back.info["scenario"] == "dense"


def test_default_log_is_the_arena() -> None:
    a, b = default_log(seed=4), simulate_seeded("arena", 4)
    assert a.name == "arena" and a.length_unit == "mm" and a.min_likelihood is None
    assert a.obs_z.tobytes() == b.obs_z.tobytes()
    assert a.obs_z.shape != default_log(seed=5).obs_z.shape or not np.array_equal(
        a.obs_z, default_log(seed=5).obs_z)


# ------------------------------------------------------------------------- noise statistics

@pytest.fixture(scope="module")
def long_arena() -> Log:
    """The arena driven for 6000 steps, range noise small against the ranges (no truncation)."""
    sc = variant("arena", top={"steps": 6000},
                 sensor={"sigma_range": 20.0, "sigma_bearing_deg": 2.0, "min_range": 300.0,
                         "clutter_rate": 3.0, "detection_probability": 0.7})
    return simulate(sc, np.random.default_rng(11))


def test_observation_noise_matches_the_sensor(long_arena: Log) -> None:
    log = long_arena
    ids = log.truth_ids
    real = ids >= 0
    poses = np.column_stack([log.truth_xy, log.truth_heading])[log.obs_step[real]]
    z_hat = expected_measurement(poses, log.landmarks[ids[real]], log.sensor.offset)
    err = measurement_residual(log.obs_z[real], z_hat)
    n = len(err)
    assert n > 15000
    cov = np.cov(err.T)
    sig = np.array([log.sensor.sigma_range, log.sensor.sigma_bearing])
    assert np.allclose(np.diag(cov), sig**2, rtol=0.04), (np.sqrt(np.diag(cov)), sig)
    assert abs(cov[0, 1] / math.sqrt(cov[0, 0] * cov[1, 1])) < 4 / math.sqrt(n)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * sig / math.sqrt(n))


def test_control_noise_matches_the_motion_model(long_arena: Log) -> None:
    """Recover the true wheel travel from consecutive true poses; (true - logged) / sigma ~ N(0,1)."""
    log = long_arena
    motion = log.motion
    assert isinstance(motion, DifferentialDrive)
    before = true_poses_before(log)
    after = np.column_stack([log.truth_xy, log.truth_heading])
    alpha = wrap_angle(after[:, 2] - before[:, 2])
    chord = np.hypot(*(after[:, :2] - before[:, :2]).T)
    travel = chord / np.sinc(alpha / (2 * np.pi))
    direction = np.arctan2(*(after[:, :2] - before[:, :2])[:, ::-1].T) - before[:, 2] - alpha / 2
    travel = np.where(np.cos(direction) < 0, -travel, travel)
    true_u = np.column_stack([travel - alpha * motion.wheel_gauge / 2,
                              travel + alpha * motion.wheel_gauge / 2])
    assert np.allclose(motion.move(before, true_u), after, atol=1e-6)  # recovered exactly
    sd = np.sqrt(np.diagonal(motion.control_covariance(log.controls), axis1=-2, axis2=-1))
    normalised = (true_u - log.controls) / sd
    assert np.allclose(normalised.var(axis=0), 1.0, atol=0.06)
    assert np.all(np.abs(normalised.mean(axis=0)) < 4 / math.sqrt(len(normalised)))


def test_odometry_control_noise_matches_the_motion_model() -> None:
    sc = variant("dense", top={"steps": 4000})
    log = simulate(sc, np.random.default_rng(2))
    before = true_poses_before(log)
    after = np.column_stack([log.truth_xy, log.truth_heading])
    c, s = np.cos(before[:, 2]), np.sin(before[:, 2])
    d = after[:, :2] - before[:, :2]
    true_u = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1],
                              wrap_angle(after[:, 2] - before[:, 2])])
    sd = np.sqrt(np.diagonal(log.motion.control_covariance(log.controls), axis1=-2, axis2=-1))
    normalised = (true_u - log.controls) / sd
    assert np.allclose(normalised.var(axis=0), 1.0, atol=0.07)
    assert np.all(np.abs(normalised.mean(axis=0)) < 4 / math.sqrt(len(normalised)))


def test_clutter_is_poisson_and_uniform_in_the_field_of_view(long_arena: Log) -> None:
    log = long_arena
    is_clutter = log.truth_ids == CLUTTER
    per_step = np.bincount(log.obs_step[is_clutter], minlength=log.num_steps)
    rate, T = 3.0, log.num_steps
    assert abs(per_step.mean() - rate) < 4 * math.sqrt(rate / T)
    assert per_step.var() / per_step.mean() == pytest.approx(1.0, abs=0.08)  # Poisson dispersion
    z = log.obs_z[is_clutter]
    lo, hi = 300.0, log.sensor.max_range
    assert stats.kstest(z[:, 0], stats.uniform(lo, hi - lo).cdf).pvalue > 1e-3
    fov = log.sensor.fov_min, log.sensor.fov_max
    assert stats.kstest(z[:, 1], stats.uniform(fov[0], fov[1] - fov[0]).cdf).pvalue > 1e-3


def test_detection_probability(long_arena: Log) -> None:
    log = long_arena
    poses = np.column_stack([log.truth_xy, log.truth_heading])
    z_hat = expected_measurement(poses[:, None], log.landmarks[None], log.sensor.offset)
    visible = log.sensor.in_field_of_view(z_hat) & (z_hat[..., 0] >= 300.0)
    real = log.truth_ids >= 0
    detected = np.zeros_like(visible)
    detected[log.obs_step[real], log.truth_ids[real]] = True
    n = int(visible.sum())
    assert not np.any(detected & ~visible)
    assert detected.sum() / n == pytest.approx(0.7, abs=4 * math.sqrt(0.21 / n))
    # no landmark is detected twice in one step
    pairs = log.obs_step[real] * len(log.landmarks) + log.truth_ids[real]
    assert len(np.unique(pairs)) == len(pairs)


@pytest.mark.parametrize("name", ["arena", "clutter", "dense", "large"])
def test_truth_ids_point_to_visible_landmarks_or_clutter(name: str) -> None:
    sc = load_scenario(name)
    log = simulate_seeded(sc, 7)
    ids = log.truth_ids
    assert np.all((ids == CLUTTER) | ((ids >= 0) & (ids < len(log.landmarks))))
    real = ids >= 0
    poses = np.column_stack([log.truth_xy, log.truth_heading])[log.obs_step[real]]
    z_hat = expected_measurement(poses, log.landmarks[ids[real]], log.sensor.offset)
    assert np.all(log.sensor.in_field_of_view(z_hat))
    assert np.all(z_hat[:, 0] >= sc.min_range)
    z = log.obs_z
    assert np.all(z[:, 0] >= 0) and np.all((z[:, 1] >= -math.pi) & (z[:, 1] < math.pi))
    cz = z[~real]
    assert np.all((cz[:, 0] >= sc.min_range) & (cz[:, 0] <= sc.sensor.max_range))
    assert np.all((cz[:, 1] >= sc.sensor.fov_min) & (cz[:, 1] <= sc.sensor.fov_max))
    for k in range(0, log.num_steps, 37):  # sorted by bearing within a step
        assert np.all(np.diff(log.observations(k)[:, 1]) >= 0)


# ------------------------------------------------------------------------------- scenarios

def test_shipped_scenarios() -> None:
    assert {"arena", "arena_hard", "dense", "clutter", "large"} <= set(scenario_names())
    arena = load_scenario("arena")
    assert arena.length_unit == "mm" and len(arena.landmarks) == 6 and arena.layout is None
    assert 250 <= arena.steps <= 350 and arena.min_likelihood is None
    # the Lego model and geometry, with the real robot's motion noise (see arena.toml)
    assert arena.motion == DifferentialDrive(155.0, 0.05, 0.1)
    assert arena.sensor.sigma_range == 200.0
    assert arena.sensor.sigma_bearing == pytest.approx(math.radians(5.0))
    assert np.ptp(arena.landmarks, axis=0).max() <= 2000.0
    # arena_hard: the same arena with the lecture filter's bearing noise
    hard = load_scenario("arena_hard")
    assert hard.sensor.sigma_range == 200.0
    assert hard.sensor.sigma_bearing == pytest.approx(math.radians(15.0))
    assert hard.landmarks.tobytes() == arena.landmarks.tobytes() and hard.motion == arena.motion
    clutter = load_scenario("clutter")  # arena_hard (base) with more clutter
    assert clutter.clutter_rate > 5 * hard.clutter_rate
    assert clutter.landmarks.tobytes() == hard.landmarks.tobytes()
    assert clutter.sensor.sigma_bearing == hard.sensor.sigma_bearing
    assert load_scenario("large").layout.count >= 1000


def test_arena_drives_loops_through_every_waypoint() -> None:
    sc = load_scenario("arena")
    log = simulate_seeded(sc, 1)
    assert np.ptp(log.truth_xy, axis=0).max() <= 2000.0
    for wp in sc.waypoints:
        near = np.hypot(*(log.truth_xy - wp).T) < sc.waypoint_radius
        visits = np.count_nonzero(np.diff(near.astype(int)) == 1) + int(near[0])
        assert visits >= 2, wp  # at least two loops


def test_random_layout_respects_spacing_and_clearance() -> None:
    sc = load_scenario("dense")
    log = simulate_seeded(sc, 1)
    lm = log.landmarks
    assert len(lm) == sc.layout.count
    d = np.hypot(*(lm[:, None] - lm[None]).transpose(2, 0, 1))
    d[np.diag_indices(len(lm))] = np.inf
    assert d.min() >= sc.layout.min_spacing
    # dense means ambiguous: the typical nearest neighbour is a few range sigmas away
    assert np.median(d.min(axis=1)) < 5 * sc.sensor.sigma_range
    seg = path_segments(sc.waypoints, sc.loop, sc.start)
    assert distance_to_segments(lm, *seg).min() >= sc.layout.clearance
    x0, y0, x1, y1 = sc.layout.bounds
    assert np.all((lm >= [x0, y0]) & (lm <= [x1, y1]))


def test_edited_copy_of_a_scenario(tmp_path: Path) -> None:
    text = (SCENARIO_DIR / "arena.toml").read_text().replace("steps = 300", "steps = 40")
    (tmp_path / "mine.toml").write_text(text)
    (tmp_path / "child.toml").write_text('base = "mine.toml"\nname = "child"\n'
                                         "[sensor]\nclutter_rate = 0.0\n")
    log = simulate_seeded(str(tmp_path / "child.toml"), 1)
    assert log.num_steps == 40 and log.name == "child"
    assert not np.any(log.truth_ids == CLUTTER)


@pytest.mark.parametrize(("edit", "key", "match"), [
    ({"top": {"colour": "red"}}, "colour", "unknown key"),
    ({"sensor": {"sigma_rnage": 1.0}}, "sensor.sigma_rnage", "unknown key"),
    ({"motion": {"wheel_gage": 1.0}}, "motion.wheel_gage", "unknown constant"),
    ({"world": {"random": {"count": 3, "bounds": [0, 0, 1, 1], "min_spacing": 0.1,
                           "density": 2}}}, "world.random.density", "unknown key"),
    ({"top": {"steps": "300"}}, "steps", "integer"),
    ({"top": {"steps": 30.0}}, "steps", "integer"),
    ({"sensor": {"max_range": "far"}}, "sensor.max_range", "number"),
    ({"path": {"loop": 1}}, "path.loop", "true or false"),
    ({"path": {"waypoints": [[1, 2], [3]]}}, "path.waypoints", "same length|pairs"),
    ({"robot": {"start": [1.0, 2.0, 3.0]}}, "robot.start", "2 numbers"),
    ({"top": {"steps": 0}}, "steps", ">= 1"),
    ({"sensor": {"sigma_range": -1.0}}, "sensor.sigma_range", ">= 1e-09"),
    ({"sensor": {"detection_probability": 1.5}}, "sensor.detection_probability", "<= 1"),
    ({"sensor": {"clutter_rate": -0.1}}, "sensor.clutter_rate", ">= 0"),
    ({"sensor": {"max_range": math.inf}}, "sensor.max_range", "finite"),
    ({"sensor": {"fov_min_deg": 90.0, "fov_max_deg": 10.0}}, "sensor.fov_min_deg", "fov"),
    ({"motion": {"motion_factor": -0.3}}, "motion.motion_factor", ">= 0"),
    ({"motion": {"model": "hover"}}, "motion.model", "unknown motion model"),
    ({"world": {"random": {"count": 500, "bounds": [0, 0, 100, 100], "min_spacing": 50.0}}},
     "world.random.count", "could place only"),
])
def test_bad_scenario_names_the_key(edit: dict, key: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        sc = variant("arena", **edit)
        simulate(sc, np.random.default_rng(0))
    assert info.value.key == key
    assert key in str(info.value)


@pytest.mark.parametrize(("section", "key"), [("top", "name"), ("sensor", "sigma_range"),
                                              ("robot", "speed"), ("path", "waypoints"),
                                              ("top", "sensor"), ("world", "landmarks")])
def test_missing_scenario_key(section: str, key: str) -> None:
    data = raw("arena")
    del (data if section == "top" else data[section])[key]
    with pytest.raises(ConfigError, match="missing") as info:
        parse_scenario(data, "x")
    assert info.value.key == (key if section == "top" else f"{section}.{key}")


def test_bad_scenario_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no shipped scenario"):
        load_scenario("nowhere")
    with pytest.raises(ConfigError, match="file not found"):
        load_scenario(tmp_path / "absent.toml")
    (tmp_path / "broken.toml").write_text("name = \n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_scenario(tmp_path / "broken.toml")
    (tmp_path / "loop.toml").write_text('base = "loop.toml"\nname = "x"\n')
    with pytest.raises(ConfigError, match="base"):
        load_scenario(tmp_path / "loop.toml")


# -------------------------------------------------------------------------- dead reckoning

def test_dead_reckoning_runs_on_the_arena() -> None:
    log = default_log(seed=1)
    trace = run_estimator(log, "deadreckoning", DeadReckoningParams.from_log(log), np.random.default_rng(0))
    assert trace.poses.shape == (log.num_steps, 3)
    assert trace.final.trajectory.shape == (log.num_steps, 3)
    assert np.all(np.isfinite(trace.poses))
    # the logged controls are noisy, so dead reckoning drifts off the truth
    assert np.hypot(*(trace.poses[-1, :2] - log.truth_xy[-1])) > 1.0


def test_without_motion_noise_dead_reckoning_is_the_truth() -> None:
    """Checks the step convention: truth[k] is the pose after control k, from the start pose."""
    sc = variant("arena", motion={"motion_factor": 0.0, "turn_factor": 0.0})
    log = simulate(sc, np.random.default_rng(3))
    trace = run_estimator(log, "deadreckoning", DeadReckoningParams.from_log(log), np.random.default_rng(0))
    assert np.allclose(trace.poses[:, :2], log.truth_xy, atol=1e-9)
    assert np.allclose(wrap_angle(trace.poses[:, 2] - log.truth_heading), 0.0, atol=1e-12)
