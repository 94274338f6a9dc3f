"""The HTML report and the Markdown summary: content, self-containment, the step-through data and
rebuilding from saved results (``slam-compare report DIR``)."""

from __future__ import annotations

import argparse
import base64
import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest
from conftest import SHARED_DATA as DATA
from conftest import require
from test_plots import fake_slam_trace, small_run, synthetic_log

from comparisons.commands import report as report_command
from comparisons.errors import InputError
from comparisons.metrics import ate
from comparisons.plots import align_trace
from comparisons.report import (
    DATA_JSON,
    DATA_NPZ,
    build_report,
    load_run_data,
    save_run_data,
    step_view_data,
    write_report,
)
from comparisons.runner import run_estimator
from comparisons.trace import Trace
from estimators import DeadReckoningParams

EXTERNAL = re.compile(r"""(?:src|href|action|data)\s*=\s*["']?\s*(?:https?:)?//""", re.I)


def metrics_for(traces: dict[str, Trace]) -> dict:
    """A metrics.json-shaped dict with made-up but distinct values."""
    est = {}
    for i, name in enumerate(traces):
        est[name] = {"ate_rmse": 11.25 + i, "ate_rmse_online": 12.5 + i, "rpe_rmse": None,
                     "ate_rmse_unaligned": float("nan"), "landmarks": 6 * i, "spurious": i,
                     "missed": 0, "duplicates": 0, "map_rmse": 17.75 if i else None,
                     "association_accuracy": 0.875 if i else None, "nees_mean": 2.5,
                     "nis_mean": None, "runtime_s": traces[name].runtime_s,
                     "ms_per_step": traces[name].ms_per_step, "custom_figure": 42}
    return {"length_unit": "mm", "log": {"name": "synthetic"}, "estimators": est}


CONFIG = {"scenario": "unit-scenario", "seed": 7, "estimators": ["deadreckoning", "fastslam"],
          "params": {"particles": 25, "association": "likelihood"}}
VALIDATION = {"ok": True, "count": 321, "max_abs_deviation": 2.5e-12,
              "max_rel_deviation": 4.0e-10}


@pytest.fixture(scope="module")
def run():
    return small_run()


@pytest.fixture(scope="module")
def built(run, tmp_path_factory):
    log, traces = run
    out = tmp_path_factory.mktemp("report")
    path = write_report(out, log, traces, metrics_for(traces), CONFIG, validation=VALIDATION)
    return out, path


def test_report_has_the_table_the_figures_and_the_run(built, run):
    out, path = built
    _, traces = run
    page = path.read_text(encoding="utf-8")
    assert path == out / "report.html"
    table = page[page.index('id="metrics-table"'):page.index("</table>", page.index("metrics-table"))]
    for name in traces:
        assert f"{name}</th>" in table
    assert "11.25" in table and "12.25" in table and "17.75" in table and "0.875" in table
    assert "ATE [mm]" in table and "custom_figure" in table  # extra scalar metrics are kept
    imgs = re.findall(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    figures = sorted(p.stem for p in (out / "figures").glob("*.png"))
    assert len(imgs) == len(figures) == 7  # FIGURES, with the consistency figure
    assert sorted(p.stem for p in (out / "figures").glob("*.svg")) == figures
    for b64 in imgs:
        assert base64.b64decode(b64)[:8] == b"\x89PNG\r\n\x1a\n"
    for text in ("unit-scenario", "numpy", "filterpy", "gtsam", "scipy", "matplotlib",
                 "python", "particles&quot;: 25"):
        assert text in page
    assert 'id="validation-status">passed<' in page and "321" in page


def test_report_is_self_contained(built):
    _, path = built
    page = path.read_text(encoding="utf-8")
    assert not EXTERNAL.search(page)
    assert "http://" not in page and "https://" not in page
    assert not re.search(r"<script[^>]*\bsrc=", page)
    assert not re.search(r"<link\b", page)
    assert "@import" not in page and "@font-face" not in page
    assert "<canvas" in page and 'id="step-data"' in page


def test_embedded_step_data_is_strict_json(built):
    _, path = built
    page = path.read_text(encoding="utf-8")
    m = re.search(r'<script type="application/json" id="step-data">(.*?)</script>', page, re.S)
    payload = json.loads(m.group(1), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert set(payload["colors"]) == {"deadreckoning", "fastslam"}
    assert len(payload["view"]["steps"]) == 60


def test_the_report_writes_configurations_as_the_json_files_do(run, tmp_path):
    """An infinite value (a sensor of unlimited range, as the Lego log's) is null, as in
    config.json and metrics.json, not JavaScript's Infinity."""
    import dataclasses

    log, traces = run
    log = dataclasses.replace(log, sensor=dataclasses.replace(log.sensor, max_range=math.inf))
    page = write_report(tmp_path, log, traces, metrics_for(traces),
                        {**CONFIG, "limit": math.inf}).read_text(encoding="utf-8")
    run_section = page[page.index('<section id="run">'):]
    run_section = run_section[:run_section.index("</section>")]
    assert "&quot;max_range&quot;: null" in run_section       # the sensor row
    assert "&quot;limit&quot;: null" in run_section           # the effective configuration
    assert "Infinity" not in run_section and "NaN" not in run_section


def test_summary_markdown_has_the_table(built, run):
    out, _ = built
    _, traces = run
    md = (out / "summary.md").read_text(encoding="utf-8")
    lines = md.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("| estimator |"))
    assert lines[header + 1].startswith("|---|---:")
    rows = lines[header + 2 : header + 2 + len(traces)]
    assert [r.split("|")[1].strip() for r in rows] == list(traces)
    cols = len(lines[header].split("|"))
    assert all(len(r.split("|")) == cols for r in rows)
    assert "| 12.25 |" in rows[1] and "–" in rows[0]  # NaN and null both shown as missing
    assert "passed" in md


def test_report_is_rebuilt_identically_from_saved_data(built, tmp_path):
    out, path = built
    context = load_run_data(out)
    rebuilt = build_report(tmp_path, context)
    assert rebuilt.read_bytes() == path.read_bytes()
    assert (tmp_path / "summary.md").read_text() == (out / "summary.md").read_text()


def test_saved_data_round_trips_the_traces_and_log(built, run):
    out, _ = built
    log, traces = run
    ctx = load_run_data(out)
    assert list(ctx.traces) == list(traces)
    for name, t in traces.items():
        r = ctx.traces[name]
        for f in ("poses", "pose_covs", "associations", "is_new", "nis", "step_seconds"):
            np.testing.assert_array_equal(getattr(r, f), getattr(t, f))
        assert set(r.extras) == set(t.extras)
        for k in t.extras:
            np.testing.assert_array_equal(r.extras[k], t.extras[k])
        np.testing.assert_array_equal(r.final.trajectory, t.final.trajectory)
        np.testing.assert_array_equal(r.final.landmark_covs, t.final.landmark_covs)
        assert r.finish_seconds == t.finish_seconds and r.final.status == t.final.status
        assert r.maps is None  # the step view is stored reduced instead
    for f in ("timestamps", "controls", "obs_start", "obs_z", "truth_xy", "truth_ids",
              "landmarks"):
        np.testing.assert_array_equal(getattr(ctx.log, f), getattr(log, f))
    assert ctx.log.motion == log.motion and ctx.log.sensor == log.sensor
    assert ctx.validation == VALIDATION and ctx.config == CONFIG
    assert math.isnan(ctx.metrics["estimators"]["fastslam"]["ate_rmse_unaligned"])


def test_step_view_poses_are_aligned_and_compact(run):
    log, traces = run
    view = step_view_data(log, traces, max_frames=25, max_particles=7)
    assert len(view["steps"]) == 25 and view["steps"][0] == 0 and view["steps"][-1] == 59
    est = {e["name"]: e for e in view["estimators"]}
    fs = est["fastslam"]
    assert fs["has_maps"] and fs["has_samples"]
    steps = np.array(view["steps"])
    pose = np.array(fs["pose"], dtype=float)
    tf = align_trace(log, traces["fastslam"]).online_tf
    expect = tf.apply(traces["fastslam"].poses[steps, :2])
    np.testing.assert_allclose(pose[:, :2], expect, atol=0.51)  # rounded to 1 mm here
    # The rounded numbers are integers for a scene of a few metres in mm.
    assert all(isinstance(v, int) for v in fs["pose"][3][:2])
    assert all(s is not None and len(s) == 2 * 7 for s in fs["samples"])
    lm = fs["landmarks"][-1]
    assert len(lm) == 5 * len(traces["fastslam"].maps[-1].landmarks)
    # Landmark ellipse semi-axes of the fake map's last covariance (2 sigma).
    major = 2.0 * math.sqrt(np.linalg.eigvalsh(traces["fastslam"].maps[-1].landmark_covs[0])[1])
    assert abs(lm[2] - major) <= 0.51
    dr = est["deadreckoning"]
    assert dr["has_samples"] is False and all(s is None for s in dr["samples"])
    json.dumps(view, allow_nan=False)


def test_step_view_without_maps_shows_poses_only(run, tmp_path):
    log, traces = run
    plain = {n: replace(t, maps=None, samples=None) for n, t in traces.items()}
    view = step_view_data(log, plain)
    assert not any(e["has_maps"] or e["has_samples"] for e in view["estimators"])
    assert all(f is None for e in view["estimators"] for f in e["landmarks"])
    page = write_report(tmp_path, log, plain, metrics_for(plain), CONFIG).read_text()
    assert "maps were not recorded" in page
    assert 'id="validation-status">not run<' in page  # no validation passed in


def test_failed_or_missing_validation_is_shown(run, tmp_path):
    log, traces = run
    bad = {**VALIDATION, "ok": False}
    page = write_report(tmp_path, log, traces, metrics_for(traces), CONFIG,
                        validation=bad).read_text()
    assert 'id="validation-status">FAILED<' in page
    assert "FAILED" in (tmp_path / "summary.md").read_text()


def test_report_for_a_log_without_ground_truth(tmp_path):
    full = synthetic_log()
    trace = fake_slam_trace(full)
    log = replace(full, truth_xy=None, truth_heading=None, truth_ids=None)
    path = write_report(tmp_path, log, {"x": trace}, {"estimators": {"x": {"ate_rmse": None}}},
                        {})
    page = path.read_text()
    assert page.count("<img ") == 7
    assert "unaligned" in page or "no ground" in page
    build_report(tmp_path / "again", load_run_data(tmp_path))


def test_load_errors_are_one_line_input_errors(built, tmp_path):
    out, _ = built
    with pytest.raises(InputError, match="no such results folder"):
        load_run_data(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no saved report data"):
        load_run_data(tmp_path / "empty")
    bad = tmp_path / "bad_json"
    bad.mkdir()
    (bad / DATA_JSON).write_text("{not json")
    (bad / DATA_NPZ).write_bytes((out / DATA_NPZ).read_bytes())
    with pytest.raises(InputError, match="corrupt report data") as err:
        load_run_data(bad)
    assert "\n" not in str(err.value)
    bad_npz = tmp_path / "bad_npz"
    bad_npz.mkdir()
    (bad_npz / DATA_JSON).write_text((out / DATA_JSON).read_text())
    (bad_npz / DATA_NPZ).write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(InputError, match="corrupt report data") as err:
        load_run_data(bad_npz)
    assert "\n" not in str(err.value)
    # A valid npz with an array missing.
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / DATA_JSON).write_text((out / DATA_JSON).read_text())
    with np.load(out / DATA_NPZ) as npz:
        arrays = {k: npz[k] for k in npz.files if k != "est1/poses"}
    np.savez_compressed(partial / DATA_NPZ, **arrays)
    with pytest.raises(InputError, match="corrupt report data"):
        load_run_data(partial)


def test_report_command_rebuilds_into_dir(built, tmp_path, capsys):
    out, path = built
    args = argparse.Namespace(results=out, out=tmp_path)
    assert report_command.main(args) == 0
    assert capsys.readouterr().out.strip() == (f"wrote {tmp_path / 'report.html'} and "
                                               f"{tmp_path / 'summary.md'}")
    assert (tmp_path / "report.html").read_bytes() == path.read_bytes()


def test_cli_report_errors_exit_2(tmp_path, capsys):
    from comparisons.cli import main

    assert main(["report", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("slam-compare: error:") and "no such results folder" in err
    assert len(err.splitlines()) == 1


@pytest.mark.slow
def test_report_on_the_lego_log(tmp_path):
    require(DATA / "lego_robot")
    from comparisons.logs.lego import read_lego

    log = read_lego(DATA / "lego_robot")
    dr = run_estimator(log, "deadreckoning", DeadReckoningParams.from_log(log), np.random.default_rng(0),
                       record_maps=True)
    traces = {"deadreckoning": dr}
    ctx = save_run_data(tmp_path, log, traces, metrics_for(traces), {"log": str(DATA)})
    path = build_report(tmp_path, ctx)
    page = path.read_text()
    assert "lego_robot" in page and "278 steps" in page.replace("\n", " ")
    view = ctx.step_view
    assert view["num_steps"] == 278 and view["unit"] == "mm"
    # Drawn aligned like the metric: the shown sensor positions have the online ATE as RMSE.
    pose = np.array(view["estimators"][0]["pose"], dtype=float)
    shown = pose[:, :2] + 30.0 * np.column_stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])])
    rmse = np.sqrt(np.mean(np.sum((shown - log.truth_xy) ** 2, axis=1)))
    expect = ate(log.truth_point_of(dr.poses), log.truth_xy)
    assert abs(rmse - expect) < 1.0
    raw = np.sqrt(np.mean(np.sum((log.truth_point_of(dr.poses) - log.truth_xy) ** 2, axis=1)))
    assert raw > expect + 1.0  # the alignment did something
    assert build_report(tmp_path / "again", load_run_data(tmp_path)).read_bytes() == \
        path.read_bytes()


def test_calibration_has_its_own_table_with_sigma_nominal_and_truth(run, tmp_path):
    from comparisons.metrics.evaluate import calibration_metrics

    log, traces = run
    metrics = metrics_for(traces)
    name = next(iter(traces))
    flat = calibration_metrics(
        {"range_scale": {"estimate": 1.0289, "sigma": 0.0031, "nominal": 1.0},
         "bearing_offset": {"estimate": 0.0347, "sigma": 0.0005, "nominal": 0.0}},
        {"calibration_truth": {"range_scale": 1.03}})
    assert flat["calibration_range_scale_true"] == 1.03
    assert flat["calibration_bearing_offset_true"] is None       # not in the log's truth
    assert calibration_metrics(None, {}) == {}
    metrics["estimators"][name].update(flat)
    text = write_report(tmp_path, log, traces, metrics, CONFIG).read_text()
    section = text[text.index('<section id="calibration">'):]
    section = section[:section.index("</section>")]
    for cell in ("range_scale", "1.0289", "0.0031", "1.0300", "bearing_offset", "0.03470"):
        assert f"<td>{cell}</td>" in section, cell
    # the calibration keys are not repeated as columns of the metrics table
    metrics_part = text[text.index('<section id="metrics">'):text.index('<section id="calibration">')]
    assert "calibration_range_scale" not in metrics_part


def test_no_calibration_section_without_calibrating_estimators(built):
    _, path = built
    assert 'id="calibration"' not in path.read_text()
