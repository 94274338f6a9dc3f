"""Uncalibrated twins: an estimator that calibrates also runs without its calibration in the same
comparison (comparisons/harness.py, "Uncalibrated twins"), in metrics.json and in the report's
with/without table; a comparison in which nothing calibrates runs and writes nothing more."""

from __future__ import annotations

import dataclasses
import json

import pytest

from comparisons import harness
from comparisons.cli import main as cli_main
from comparisons.config import parse_config
from comparisons.harness import build_params, compare, score, stream_rng
from comparisons.metrics.aggregate import PER_SEED, UNCALIBRATED
from comparisons.report import build_report, load_run_data
from comparisons.report.html import calibration_table, format_metric, uncalibrated_table
from comparisons.runner import run_estimator
from comparisons.simulator import load_scenario, simulate_seeded

CALIBRATING = {"estimators": {"ekf": {"calibrate": ["range_scale"],
                                      "calibration_sigmas": {"range_scale": 0.05}}}}


@pytest.fixture(scope="module")
def cal_log():
    """The miscalibrated arena (ranges 3 % long), short."""
    return simulate_seeded(dataclasses.replace(load_scenario("arena_calibration"), steps=120), 1)


@pytest.fixture(scope="module")
def written(cal_log, tmp_path_factory):
    result = compare(cal_log, ["deadreckoning", "ekf"], CALIBRATING, seed=3, progress=False,
                     record_maps=True)
    return result, result.write(tmp_path_factory.mktemp("twin"))


def _section(text: str, start: str) -> str:
    part = text[text.index(start):]
    return part[:part.index("</section>")]


def test_a_calibrating_estimator_also_runs_without_its_calibration(cal_log, written):
    result, out = written
    metrics = json.loads((out / "metrics.json").read_text())["estimators"]
    ekf, twin = metrics["ekf"], metrics["ekf"][UNCALIBRATED]
    assert "calibration_range_scale" in ekf
    assert not any(k.startswith("calibration_") for k in twin)
    assert twin["status"] == "ok" and [r["seed"] for r in twin[PER_SEED]] == [3]
    assert UNCALIBRATED not in metrics["deadreckoning"]       # it calibrates nothing
    assert list(result.uncalibrated) == ["ekf"]
    assert json.loads((out / "config.json").read_text())["uncalibrated"] == ["ekf"]
    # The twin is the same estimator with calibrate emptied, on the same random stream.
    params = build_params(cal_log, parse_config(CALIBRATING), "ekf")
    plain = run_estimator(cal_log, "ekf", params.replace(calibrate=[], calibration_sigmas={}),
                          stream_rng(3, "ekf"))
    assert twin["ate_rmse"] == pytest.approx(score(cal_log, plain)["ate_rmse"], rel=1e-12)
    assert twin["ate_rmse"] != pytest.approx(ekf["ate_rmse"], rel=1e-3)


def test_the_report_shows_each_calibrating_estimator_with_and_without(written):
    _, out = written
    text = (out / "report.html").read_text()
    section = _section(text, '<section id="calibration">')
    assert 'id="uncalibrated-table"' in section and "--no-uncalibrated" in section
    assert ">ekf, with range_scale</th>" in section and ">ekf, without</th>" in section
    assert "deadreckoning" not in section
    metrics = json.loads((out / "metrics.json").read_text())["estimators"]["ekf"]
    ate_row = section[section.index(">ATE [mm]</th>"):]
    ate_row = ate_row[:ate_row.index("</tr>")]
    for m in (metrics, metrics[UNCALIBRATED]):
        assert f'<td class="num">{format_metric(m, "ate_rmse")}</td>' in ate_row
    for label in ("ATE scale-aligned [mm]", "association accuracy", "map RMSE [mm]",
                  "map GOSPA [mm]", "landmarks / spurious", "run time [s]"):
        assert f">{label}</th>" in section, label
    # the twin is no column of the metrics table, and "also run without calibration" is said
    assert UNCALIBRATED not in _section(text, '<section id="metrics">')
    assert "also run without calibration" in _section(text, '<section id="run">')
    summary = (out / "summary.md").read_text()
    assert "With and without calibration" in summary
    # the estimates too, as the report's Calibration table gives them
    _, rows = calibration_table(load_run_data(out))
    assert rows and all("| " + " | ".join(row) + " |" in summary for row in rows)
    assert any(row[:2] == ["ekf", "range_scale"] for row in rows)
    # rebuilt from the saved results, with no estimator run
    context = load_run_data(out)
    assert uncalibrated_table(context) is not None
    assert build_report(out / "again", context).read_text() == text


def test_a_run_without_calibrate_adds_nothing(cal_log, tmp_path, monkeypatch):
    calls = []

    def counted(*args, **kwargs):
        calls.append(args[1])
        return run_estimator(*args, **kwargs)

    monkeypatch.setattr(harness, "run_estimator", counted)
    result = compare(cal_log, ["deadreckoning", "ekf"], None, seed=3, progress=False)
    assert calls == ["deadreckoning", "ekf"]
    assert result.uncalibrated == {}
    assert not any(UNCALIBRATED in m for m in result.metrics.values())
    out = result.write(tmp_path / "out")
    assert 'id="calibration"' not in (out / "report.html").read_text()
    assert "With and without" not in (out / "summary.md").read_text()
    assert json.loads((out / "config.json").read_text())["uncalibrated"] == []


def test_no_uncalibrated_leaves_the_twin_out(tmp_path):
    scenario = tmp_path / "short.toml"
    scenario.write_text('base = "arena_calibration"\nname = "short"\nsteps = 40\n')
    config = tmp_path / "cal.toml"
    config.write_text('[estimators.ekf]\ncalibrate = ["range_scale"]\n')
    for flag, out in (([], tmp_path / "with"), (["--no-uncalibrated"], tmp_path / "without")):
        assert cli_main(["run", "--scenario", str(scenario), "--estimators", "ekf", "--config",
                         str(config), "--no-validate", "--out", str(out), *flag]) == 0
    on = json.loads((tmp_path / "with" / "metrics.json").read_text())["estimators"]["ekf"]
    off = json.loads((tmp_path / "without" / "metrics.json").read_text())["estimators"]["ekf"]
    assert UNCALIBRATED in on and UNCALIBRATED not in off
    assert off["ate_rmse"] == on["ate_rmse"]     # the calibrated run itself is unchanged
    section = _section((tmp_path / "without" / "report.html").read_text(),
                       '<section id="calibration">')
    assert "uncalibrated-table" not in section and "did not also run" in section


def test_a_stochastic_twin_runs_on_the_same_estimator_seeds(cal_log, monkeypatch):
    # no stochastic estimator calibrates: FastSLAM made to accept (and ignore) calibrate
    from estimators.params import FastSLAMParams

    monkeypatch.setattr(FastSLAMParams, "ESTIMATES_CALIBRATION", True)
    cfg = {"estimators": {"fastslam": {"calibrate": ["range_scale"], "particles": 10}}}
    log = cal_log
    result = compare(log, ["fastslam"], cfg, seed=5, seeds=2, progress=False)
    twin = result.metrics["fastslam"][UNCALIBRATED]
    assert [r["seed"] for r in twin[PER_SEED]] == [5, 6] == result.seeds["fastslam"]
    params = build_params(log, parse_config(cfg), "fastslam").replace(calibrate=[])
    for r, seed in enumerate((5, 6)):
        trace = run_estimator(log, "fastslam", params, stream_rng(seed, "fastslam"))
        assert twin[PER_SEED][r]["ate_rmse"] == pytest.approx(score(log, trace)["ate_rmse"],
                                                              rel=1e-12)
