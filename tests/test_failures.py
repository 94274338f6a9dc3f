"""An estimator that fails is recorded as failed; the other estimators go on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from comparisons.cli import main
from comparisons.harness import compare
from estimators import REGISTRY, DeadReckoningParams
from estimators.deadreckoning import DeadReckoning
from estimators.registry import Entry


class Exploding(DeadReckoning):
    """Dead reckoning that raises at step 5."""

    def predict(self, control: np.ndarray) -> None:
        self.steps = getattr(self, "steps", 0) + 1
        if self.steps > 5:
            raise RuntimeError("boom\non two lines")
        super().predict(control)


class Diverging(DeadReckoning):
    """Dead reckoning whose estimate turns NaN at step 3."""

    def predict(self, control: np.ndarray) -> None:
        super().predict(control)
        self.steps = getattr(self, "steps", 0) + 1
        if self.steps > 3:
            self.pose = self.pose * np.nan


@pytest.fixture
def broken(monkeypatch):
    monkeypatch.setitem(REGISTRY, "exploding",
                        Entry(f"{__name__}:Exploding", DeadReckoningParams, "test"))
    monkeypatch.setitem(REGISTRY, "diverging",
                        Entry(f"{__name__}:Diverging", DeadReckoningParams, "test"))


def test_failing_estimators_are_recorded_and_the_others_go_on(broken):
    result = compare("arena", estimators=["exploding", "deadreckoning", "diverging"], seed=0)
    assert result.failures == {
        "exploding": "failed: at step 5: RuntimeError: boom on two lines",
        "diverging": "failed: at step 3: FloatingPointError: non-finite pose estimate"}
    ok = result.metrics["deadreckoning"]
    assert ok["status"] == "ok" and ok["ate_rmse"] > 0
    failed = result.metrics["exploding"]
    # the metrics of the one run, with the aggregation's interval keys and its per-seed record
    assert {k for k in failed if not k.endswith("_ci95") and k != "per_seed"} == {
        "status", "runtime_s", "ms_per_step", "finish_s"}
    assert len(failed["per_seed"]) == 1


def test_a_failed_run_costs_per_step_what_its_steps_cost(broken):
    """A run that fails at step 5 of 300 is timed over the 5 steps it ran, and its run time
    (that of a shorter run) stays out of the means."""
    result = compare("arena", estimators=["exploding", "diverging"], seed=0)
    exploding, diverging = result.traces["exploding"], result.traces["diverging"]
    assert exploding.steps_timed == 5 and np.count_nonzero(exploding.step_seconds) == 5
    assert diverging.steps_timed == 4   # its step 3 ran, then its estimate was not finite
    for name, trace in result.traces.items():
        m = result.metrics[name]
        assert m["ms_per_step"] == pytest.approx(
            1000 * trace.step_seconds.sum() / trace.steps_timed)
        assert m["ms_per_step"] > 1000 * trace.step_seconds.sum() / len(trace.step_seconds)
        assert m["runtime_s"] is None and m["finish_s"] is None


def test_the_fastest_repeat_is_one_that_ran_to_the_end():
    """``slam-compare bench`` keeps the fastest of its repeats; a run that failed early is a
    shorter run, not a faster one."""
    from types import SimpleNamespace

    from comparisons.commands.bench import fastest

    failed = SimpleNamespace(failed=True, ms_per_step=0.1)
    slow, quick = (SimpleNamespace(failed=False, ms_per_step=v) for v in (2.0, 1.0))
    assert fastest([failed, slow, quick]) is quick
    assert fastest([failed]) is failed


class Failing(DeadReckoning):
    """Dead reckoning that raises at its first step."""

    def predict(self, control: np.ndarray) -> None:
        raise RuntimeError("at once")


def test_a_run_that_failed_at_its_first_step_has_no_cost_per_step(monkeypatch):
    monkeypatch.setitem(REGISTRY, "failing",
                        Entry(f"{__name__}:Failing", DeadReckoningParams, "test"))
    result = compare("arena", estimators=["failing", "deadreckoning"], seed=0)
    assert result.traces["failing"].steps_timed == 0
    assert result.metrics["failing"]["ms_per_step"] is None
    assert result.metrics["deadreckoning"]["ms_per_step"] > 0


def test_a_smoother_that_gtsam_refuses_at_once_reports_gtsam_s_reason():
    """Sensor sigmas of 1e-9 (the smallest the schema takes) make GTSAM's first system
    indeterminate; the status names that, not an error of the smoother's own bookkeeping."""
    cfg = {"estimators": {"gtsam": {"sensor": {"sigma_range": 1e-9, "sigma_bearing": 1e-9}}}}
    status = compare("arena", ["gtsam"], cfg, seed=0).metrics["gtsam"]["status"]
    assert status.startswith("failed at step 0: Indeterminate linear system"), status


def test_smoother_under_a_huge_noise_scale_goes_on(tmp_path):
    """GTSAM under a 10^5 noise scale: the smoother goes on (QR where Cholesky gives up, in
    the updates and in the final marginals) and ends "ok" beside dead reckoning."""
    out = tmp_path / "o"
    code = main(["run", "--estimators", "deadreckoning,gtsam", "--noise-scale", "100000",
                 "--no-report", "--out", str(out)])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())["estimators"]
    assert metrics["gtsam"]["status"] == "ok"
    assert metrics["deadreckoning"]["ate_rmse"] is not None


def test_cli_records_a_degraded_smoother_and_exits_0(tmp_path, monkeypatch):
    """A smoother whose final marginals fail (a GTSAM error QR cannot mend) ends without them;
    its status says so, in metrics.json and the report, beside the other estimators' metrics
    (an estimator that raises: the test below)."""
    import estimators.gtsam_smoother as gs

    def broken_marginals(*args):
        raise RuntimeError("injected failure of the marginals")

    monkeypatch.setattr(gs, "Marginals", broken_marginals)
    out = tmp_path / "o"
    code = main(["run", "--estimators", "deadreckoning,gtsam", "--out", str(out)])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())["estimators"]
    status = metrics["gtsam"]["status"]
    assert status.startswith("final marginals failed: injected failure")
    assert metrics["gtsam"]["ate_rmse"] is not None
    assert metrics["deadreckoning"]["ate_rmse"] is not None
    assert status.split(":")[0] in (out / "report.html").read_text()


def test_cli_records_a_failed_estimator_and_exits_0(tmp_path, capsys, broken):
    out = tmp_path / "o"
    assert main(["run", "--estimators", "deadreckoning,exploding", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())["estimators"]
    assert metrics["exploding"]["status"].startswith("failed: ")
    assert metrics["deadreckoning"]["ate_rmse"] is not None
    assert "exploding failed: " in capsys.readouterr().err
    assert "failed: at step 5" in (out / "report.html").read_text()


def test_cli_exits_1_when_every_estimator_failed(tmp_path, broken):
    assert main(["run", "--estimators", "exploding", "--no-report",
                 "--out", str(tmp_path / "o")]) == 1


def test_sweep_trial_records_the_failure(broken, tmp_path):
    from comparisons.sweep.config import parse_sweep
    from comparisons.sweep.trial import job_of, run_trial

    sweep = parse_sweep({"sweep": {"name": "f", "seeds": 1, "estimators": ["exploding"],
                                   "logs": [{"scenario": "arena"}]}}, source="s.toml",
                        base_dir=tmp_path)
    (trial,) = sweep.trials()
    rec = run_trial(job_of(trial, cwd=tmp_path))
    assert rec["status"] == "failed" and rec["error"].startswith("failed: at step 5")


def test_a_run_whose_only_estimator_failed_plots_without_warnings(tmp_path, broken):
    """The report's figures with no successful estimator: no legend of nothing (matplotlib's
    UserWarning), the report written."""
    import warnings

    out = tmp_path / "o"
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        assert main(["run", "--estimators", "exploding", "--out", str(out)]) == 1
    assert (out / "report.html").exists()
