"""Run configuration: checked keys, effective parameters, CLI errors with exit status 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from comparisons.config import build_params, load_config
from comparisons.errors import ConfigError


def write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_effective_parameters_layer_in_order(tmp_path, lego_log):
    cfg = load_config(write(tmp_path, """
[params]
association = "mahalanobis"
gate_probability = 0.95
[sensor]
sigma_range = 600.0
[estimators.fastslam]
particles = 10
[estimators.ekf]
gate_probability = 0.9
"""))
    p = build_params(lego_log, cfg, "fastslam")
    assert p.particles == 10 and p.association == "mahalanobis" and p.gate_probability == 0.95
    assert p.sensor.sigma_range == 600.0 and p.sensor.offset == 30.0
    ekf = build_params(lego_log, cfg, "ekf", particles=7)
    assert ekf.gate_probability == 0.9 and not hasattr(ekf, "particles")
    assert build_params(lego_log, cfg, "fastslam", particles=7).particles == 7
    # the threshold keeps its Mahalanobis radius when the noise changes: 0.001 at 200 mm
    assert p.min_likelihood == pytest.approx(0.001 / 3)
    assert build_params(lego_log, load_config(None), "ekf").min_likelihood == 0.001


@pytest.mark.parametrize("text, key", [
    ("[params]\nparticle = 3\n", "params.particle"),
    ("[params]\nparticles = 3\n", "params.particles"),       # FastSLAM's own field
    ("[estimators.fastslam]\nparticles = 'many'\n", "estimators.fastslam.particles"),
    ("[params]\nassociation = 'nearest'\n", "params.association"),
    ("[sensor]\nsigma = 3.0\n", "sensor.sigma"),
    ("[perturb]\nclutter_rate = 'x'\n", "perturb.clutter_rate"),
    ("[nonsense]\na = 1\n", "nonsense"),
    ("[params\n", "<syntax>"),
])
def test_bad_config_names_the_key(tmp_path, text, key):
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, text))
    assert info.value.key == key


def test_cli_config_error_is_one_line_exit_2(tmp_path, lego_path):
    cfg = write(tmp_path, "[estimators.fastslam]\nparticles = 0\n")
    proc = subprocess.run([sys.executable, "-m", "comparisons.cli", "run", "--log", str(lego_path),
                           "--estimators", "deadreckoning", "--config", str(cfg),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "estimators.fastslam.particles" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_cli_unknown_estimator_exit_2(tmp_path, lego_path):
    proc = subprocess.run([sys.executable, "-m", "comparisons.cli", "run", "--log", str(lego_path),
                           "--estimators", "deadreckoning,magic", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "magic" in proc.stderr and "Traceback" not in proc.stderr


# Every value the schema refuses, with the dotted key and the rule it breaks. The estimator-table
# cases are checked by the estimator's own parameter type (estimators/params.py).
BAD_VALUES = [
    ("[estimators.ekff]\ngate_probability = 0.9\n", "estimators.ekff", "unknown estimator"),
    ("[estimators.fastslam]\noptions = {x = 1}\n", "estimators.fastslam.options", "unknown key"),
    ("[estimators.gtsam]\nprefilterr = false\n", "estimators.gtsam.prefilterr", "unknown key"),
    ("[estimators.ekf]\nmotion = 1\n", "estimators.ekf.motion", "comes from the log"),
    ("[estimators.ekf]\nsensor = 1\n", "estimators.ekf.sensor", "must be a table"),
    ("[estimators.ekf.sensor]\nsigma_rang = 1\n", "estimators.ekf.sensor.sigma_rang", "unknown"),
    ("[sensor]\nsigma_range = nan\n", "sensor.sigma_range", "finite"),
    ("[sensor]\nsigma_range = 0\n", "sensor.sigma_range", ">= 1e-09"),
    ("[metrics]\nmap_gate = -5\n", "metrics.map_gate", "> 0"),
    ("[params]\nmin_likelihood = inf\n", "params.min_likelihood", "finite"),
    ("[motion]\nmotion_factor = -1\n", "motion.motion_factor", ">= 0"),
    ("[estimators.fastslam]\nresample_threshold = -3\n",
     "estimators.fastslam.resample_threshold", ">= 0"),
    ("[params]\ngate_probability = 1\n", "params.gate_probability", "< 1"),
    ("[estimators.gtsam]\nrobust_kernel = -1\n", "estimators.gtsam.robust_kernel", "> 0"),
    ("[estimators.fastslam]\nparticles = 0\n", "estimators.fastslam.particles", ">= 1"),
    ("[estimators.fastslam]\nparticles = true\n", "estimators.fastslam.particles", "got True"),
    ("[perturb]\ndetection_probability = 1.5\n", "perturb.detection_probability", "<= 1"),
    ("[perturb]\nnoise_scale = 1e200\n", "perturb.noise_scale", "<= 1e+06"),
]


@pytest.mark.parametrize("text, key, rule", BAD_VALUES, ids=[c[1] for c in BAD_VALUES])
def test_bad_value_names_file_and_key(tmp_path, text, key, rule):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == key
    assert str(info.value).startswith(f"{path}: {key}: ") and rule in str(info.value)


def test_inverted_field_of_view_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="fov_min < fov_max") as info:
        load_config(write(tmp_path, "[sensor]\nfov_min = 1.0\nfov_max = -1.0\n"))
    assert info.value.key == "sensor"


@pytest.mark.parametrize("text, key", [
    ("[motion]\nwheel_gaugee = 3.0\n", "motion.wheel_gaugee"),
])
def test_values_that_need_the_log_are_checked_against_it(tmp_path, lego_log, text, key):
    cfg = load_config(write(tmp_path, text))
    with pytest.raises(ConfigError) as info:
        build_params(lego_log, cfg, "ekf")
    assert info.value.key.startswith(key)


@pytest.mark.parametrize("text, key", [(c[0], c[1]) for c in BAD_VALUES[:3]] + [
    ("[sensor]\nsigma_range = nan\n", "sensor.sigma_range"),
    ("[estimators.gtsam]\nrobust_kernel = -1\n", "estimators.gtsam.robust_kernel"),
])
def test_cli_bad_value_one_line_exit_2(tmp_path, text, key):
    from comparisons.cli import main

    cfg = write(tmp_path, text)
    proc = subprocess.run([sys.executable, "-m", "comparisons.cli", "run", "--estimators",
                           "deadreckoning", "--config", str(cfg), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert main is not None
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and f"{cfg}: {key}:" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "o").exists()


@pytest.mark.parametrize("option, value", [
    ("--seed", "-1"), ("--scenario-seed", "-1"), ("--particles", "0"),
    ("--particles", "1000000000"), ("--clutter", "-1"), ("--clutter", "1e12"),
    ("--detection-probability", "1.5"), ("--noise-scale", "1e200"), ("--noise-scale", "nan"),
])
def test_cli_numeric_option_one_line_exit_2(tmp_path, option, value):
    proc = subprocess.run([sys.executable, "-m", "comparisons.cli", "run", "--estimators",
                           "deadreckoning", option, value, "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and option in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "o").exists()


def test_an_estimator_may_assume_its_own_sensor_noise(tmp_path, lego_log):
    cfg = load_config(write(tmp_path, """
[sensor]
sigma_range = 300.0
[estimators.ekf.sensor]
sigma_bearing = 0.5
"""))
    ekf, gtsam = build_params(lego_log, cfg, "ekf"), build_params(lego_log, cfg, "gtsam")
    assert (ekf.sensor.sigma_range, ekf.sensor.sigma_bearing) == (300.0, 0.5)
    assert gtsam.sensor.sigma_range == 300.0
    assert gtsam.sensor.sigma_bearing == lego_log.sensor.sigma_bearing


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "data" / "configs")
                                        .glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_configuration_parses(path):
    """Each file of data/configs is a valid run configuration for every estimator."""
    from comparisons.simulator import simulate_seeded
    from estimators import ESTIMATORS

    cfg = load_config(path)
    log = simulate_seeded("arena", 1)
    for name in ESTIMATORS:
        build_params(log, cfg, name)
