"""Run configuration: checked keys, effective parameters, CLI errors with exit status 2."""

from __future__ import annotations

import subprocess
import sys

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
particles = 50
association = "mahalanobis"
[sensor]
sigma_range = 600.0
[estimators.fastslam]
particles = 10
"""))
    p = build_params(lego_log, cfg, "fastslam")
    assert p.particles == 10 and p.association == "mahalanobis"
    assert p.sensor.sigma_range == 600.0 and p.sensor.offset == 30.0
    assert build_params(lego_log, cfg, "ekf").particles == 50
    assert build_params(lego_log, cfg, "ekf", particles=7).particles == 7
    # the threshold keeps its Mahalanobis radius when the noise changes: 0.001 at 200 mm
    assert p.min_likelihood == pytest.approx(0.001 / 3)
    assert build_params(lego_log, load_config(None), "ekf").min_likelihood == 0.001


@pytest.mark.parametrize("text, key", [
    ("[params]\nparticle = 3\n", "params.particle"),
    ("[params]\nparticles = 'many'\n", "params.particles"),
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
    cfg = write(tmp_path, "[params]\nparticles = 0\n")
    proc = subprocess.run([sys.executable, "-m", "comparisons.cli", "run", "--log", str(lego_path),
                           "--estimators", "deadreckoning", "--config", str(cfg),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "params.particles" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_cli_unknown_estimator_exit_2(tmp_path, lego_path):
    proc = subprocess.run([sys.executable, "-m", "comparisons.cli", "run", "--log", str(lego_path),
                           "--estimators", "deadreckoning,magic", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "magic" in proc.stderr and "Traceback" not in proc.stderr
