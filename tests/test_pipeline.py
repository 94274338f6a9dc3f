"""The pipeline and its layers: one path from inputs to metrics for run, sweep and the Python
API; the estimator packages never import the harness."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from comparisons.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"runtime_s", "ms_per_step", "finish_s"}


def test_estimator_packages_import_nothing_of_comparisons():
    code = ("import pkgutil, importlib, sys, estimators, fastslam\n"
            "for pkg in (estimators, fastslam):\n"
            "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
            "        importlib.import_module(m.name)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'comparisons'))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120, check=True).stdout
    assert out.strip() == "[]"


CONCRETE = {"estimators.deadreckoning", "estimators.ekf_slam", "estimators.gtsam_smoother",
            "fastslam.estimator", "fastslam.particles", "fastslam.landmark_ekf"}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_harness_reaches_concrete_estimators_only_through_the_registry():
    for path in (ROOT / "comparisons").rglob("*.py"):
        bad = _imports(path) & CONCRETE
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_metrics_import_the_trace_type_not_the_runner():
    for path in (ROOT / "comparisons" / "metrics").rglob("*.py"):
        assert "comparisons.runner" not in _imports(path)
        assert "comparisons.harness" not in _imports(path)


def _untimed(m: dict) -> dict:
    """A metrics dict without the timing keys, in it and in its per-seed runs."""
    out = {k: v for k, v in m.items() if k not in TIMING and k.removesuffix("_ci95") not in TIMING}
    if "per_seed" in out:
        out["per_seed"] = [_untimed(r) for r in out["per_seed"]]
    return out


def _metrics(path: Path) -> dict:
    data = json.loads(path.read_text())["estimators"]
    return {n: _untimed(m) for n, m in data.items()}


def test_sweep_trial_and_run_give_identical_metrics(tmp_path):
    """A sweep trial is a run configuration plus a seed: the same cell run with
    ``slam-compare run`` gives the same numbers."""
    from comparisons.sweep.config import parse_sweep
    from comparisons.sweep.trial import job_of, run_trial

    cfg = tmp_path / "run.toml"
    cfg.write_text("[params]\nassociation = 'mahalanobis'\n[estimators.fastslam]\nparticles = 8\n")
    sweep = parse_sweep({"sweep": {"name": "t", "seeds": [2], "estimators": ["fastslam", "ekf"],
                                   "config": "run.toml", "grid": {"clutter_rate": [1.0]},
                                   "logs": [{"scenario": "arena"}]}},
                        source=str(tmp_path / "s.toml"), base_dir=tmp_path)
    records = {}
    for trial in sweep.trials():
        rec = run_trial(job_of(trial, cwd=tmp_path))
        assert rec["status"] == "ok", rec["error"]
        records[rec["estimator"]] = _untimed(rec["metrics"])
    assert set(records) == {"fastslam", "ekf"}
    out = tmp_path / "run"
    # one estimator seed, as in a trial (a run repeats FastSLAM over 5 seeds by default)
    assert cli_main(["run", "--scenario", "arena", "--scenario-seed", "2", "--seed", "2",
                     "--seeds", "1", "--estimators", "fastslam,ekf", "--clutter", "1",
                     "--config", str(cfg), "--no-report", "--out", str(out)]) == 0
    assert _metrics(out / "metrics.json") == records


def test_python_api_as_in_the_readme(tmp_path):
    from comparisons import compare

    result = compare("arena", estimators=["deadreckoning", "ekf"], seed=0)
    table = result.table()
    assert list(table.index) == ["deadreckoning", "ekf"]
    assert table.loc["ekf", "ate_rmse"] < table.loc["deadreckoning", "ate_rmse"]
    assert result.traces["ekf"].poses.shape == (result.log.num_steps, 3)
    result.write(tmp_path / "out", report=False)
    assert _metrics(tmp_path / "out" / "metrics.json")["ekf"]["ate_rmse"] == pytest.approx(
        table.loc["ekf", "ate_rmse"])


def test_python_api_checks_its_configuration():
    from comparisons import compare
    from comparisons.errors import ConfigError

    with pytest.raises(ConfigError, match=r"estimators\.gtsam\.robust_kernel"):
        compare("arena", estimators=["gtsam"], config={"estimators": {"gtsam": {"robust_kernel": -1}}})
    with pytest.raises(ConfigError, match="unknown estimator"):
        compare("arena", estimators=["magic"])
    # a misspelt field is refused, not passed over as another estimator's
    with pytest.raises(ConfigError, match="min_likelihod: no estimator has this parameter"):
        compare("arena", estimators=["ekf"], min_likelihod=3.0)


def test_python_api_applies_a_field_to_the_estimators_that_have_it():
    from comparisons import compare
    from comparisons.harness import LogSpec, build_log

    log = build_log(LogSpec(scenario="arena"), 0).head(5)
    result = compare(log, estimators=["deadreckoning", "fastslam"], seed=0, particles=7, seeds=1)
    assert result.params["fastslam"].particles == 7
    assert not hasattr(result.params["deadreckoning"], "particles")


def test_sweep_variant_is_its_estimator_with_the_variant_fields(tmp_path):
    """A [sweep.variants] line runs its estimator with the variant's fields, as a run with those
    fields in [estimators.<name>] does."""
    from comparisons.sweep.config import parse_sweep
    from comparisons.sweep.trial import job_of, run_trial

    sweep = parse_sweep({"sweep": {
        "name": "v", "seeds": [1], "estimators": ["ekf", "ekf-jcbb"],
        "variants": {"ekf-jcbb": {"estimator": "ekf", "association": "jcbb"}},
        "logs": [{"scenario": "arena_hard"}]}}, source=str(tmp_path / "s.toml"),
        base_dir=tmp_path)
    trials = sweep.trials()
    assert [t.line for t in trials] == ["ekf", "ekf-jcbb"]
    assert trials[0].trial_id != trials[1].trial_id
    metrics = {}
    for t in trials:
        rec = run_trial(job_of(t, cwd=tmp_path))
        assert rec["status"] == "ok", rec["error"]
        metrics[t.line] = {k: v for k, v in rec["metrics"].items()
                           if k.removesuffix("_ci95") not in TIMING}
    assert metrics["ekf"] != metrics["ekf-jcbb"]
    cfg = tmp_path / "jcbb.toml"
    cfg.write_text("[estimators.ekf]\nassociation = 'jcbb'\n")
    out = tmp_path / "run"
    assert cli_main(["run", "--scenario", "arena_hard", "--scenario-seed", "1", "--seed", "1",
                     "--estimators", "ekf", "--config", str(cfg), "--no-report",
                     "--out", str(out)]) == 0
    run = {k: v for k, v in _metrics(out / "metrics.json")["ekf"].items()
           if k.removesuffix("_ci95") not in TIMING}
    run.pop("per_seed", None)
    metrics["ekf-jcbb"].pop("per_seed", None)
    assert run == metrics["ekf-jcbb"]


def test_the_readme_configuration_example_is_a_valid_configuration():
    from comparisons.config import parse_config

    text = (ROOT / "README.md").read_text()
    start = text.index("[params]                     # common fields")
    block = text[start:text.index("```", start)]
    cfg = parse_config(__import__("tomllib").loads(block), "README.md")
    assert cfg.estimators["ekf"]["calibrate"] == ["range_scale"]
