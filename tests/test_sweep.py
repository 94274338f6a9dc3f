"""Sweeps: configuration checks, trial expansion and ids, the crash-safe store, statistics,
progress, an in-process sweep with a failing trial, resume, and the report."""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from comparisons.errors import ConfigError, InputError
from comparisons.sweep import (
    ResultStore,
    build_sweep_report,
    is_sweep_folder,
    load_sweep,
    parse_sweep,
    read_results,
    run_sweep,
)
from comparisons.sweep.analysis import (
    curves,
    mean_ci,
    metric_value,
    overview,
    paired,
    paired_findings,
)
from comparisons.sweep.progress import Progress
from comparisons.sweep.trial import extras_summary

EXPERIMENTS = Path(__file__).resolve().parents[1] / "data" / "experiments"

SHORT_SCENARIO = 'base = "arena"\nname = "short"\nsteps = 40\n'


def write_sweep(tmp_path: Path, body: str) -> Path:
    (tmp_path / "short.toml").write_text(SHORT_SCENARIO)
    path = tmp_path / "sweep.toml"
    path.write_text(body)
    return path


TINY = """
[sweep]
name = "tiny"
seeds = 2
estimators = ["deadreckoning", "ekf", "ekf-nn"]
compare = [["ekf", "ekf-nn"]]
diverged_ate = 300.0
[sweep.variants]
ekf-nn = { estimator = "ekf", assignment = "sequential" }
[[sweep.logs]]
scenario = "short.toml"
label = "short"
grid = [{ clutter_rate = [0.0, 2.0] }]
[[sweep.logs]]
path = "no/such/log/folder"
label = "missing"
estimators = ["deadreckoning"]
[sweep.logs.grid]
detection_probability = [1.0]
"""


def minimal(**sweep: object) -> dict:
    base = {"name": "t", "seeds": 1, "estimators": ["deadreckoning"],
            "logs": [{"scenario": "arena"}]}
    base.update(sweep)
    return {"sweep": base}


# ------------------------------------------------------------------ configuration


@pytest.mark.parametrize(("data", "key"), [
    ({"sweep": {"name": "t", "logs": [{"scenario": "arena"}], "colour": 1}}, "sweep.colour"),
    ({"other": {}}, "other"),
    (minimal(name=""), "sweep.name"),
    (minimal(seeds=0), "sweep.seeds"),
    (minimal(seeds=[1, 1]), "sweep.seeds"),
    (minimal(estimators=["nope"]), "sweep.estimators"),
    (minimal(particles=[0]), "sweep.particles"),
    (minimal(diverged_ate=-1), "sweep.diverged_ate"),
    (minimal(oracle="yes"), "sweep.oracle"),
    (minimal(logs=[]), "sweep.logs"),
    (minimal(logs=[{"scenario": "arena", "path": "x"}]), "sweep.logs[0]"),
    (minimal(logs=[{"scenario": "no-such-scenario"}]), "sweep.logs[0].scenario"),
    (minimal(logs=[{"scenario": "arena", "robot": 2}]), "sweep.logs[0].robot"),
    (minimal(logs=[{"path": "x", "format": "csv"}]), "sweep.logs[0].format"),
    (minimal(logs=[{"path": "x", "grid": {"landmark_spacing": [1.0]}}]),
     "sweep.logs[0].grid.landmark_spacing"),
    (minimal(logs=[{"scenario": "arena", "grid": {"landmark_spacing": [1.0]}}]),
     "sweep.logs[0].grid"),
    (minimal(grid={"clutter": [1]}), "sweep.grid.clutter"),
    (minimal(grid={"noise_scale": [0.5]}), "sweep.grid.noise_scale"),
    (minimal(grid={"detection_probability": [1.5]}), "sweep.grid.detection_probability"),
    (minimal(grid={"clutter_rate": ["a"]}), "sweep.grid.clutter_rate"),
    (minimal(grid={"clutter_rate": [1, 1]}), "sweep.grid.clutter_rate"),
    (minimal(grid={"scenario.nonsense": [1]}), "sweep.grid.scenario.nonsense"),
    (minimal(logs=[{"scenario": "arena"}, {"scenario": "arena"}]), "sweep.logs[1].label"),
    (minimal(compare=[["deadreckoning", "ekf"]]), "sweep.compare[0]"),
    (minimal(compare=[["deadreckoning", "deadreckoning"]]), "sweep.compare[0]"),
    (minimal(compare=[["deadreckoning"]]), "sweep.compare[0][1]"),
    (minimal(estimators=["fastslam"], particles=[10], compare=[["fastslam", "fastslam-10"]]),
     "sweep.compare[0]"),
    (minimal(estimators=["deadreckoning", "ekf"],
             compare=[["ekf", "deadreckoning"], ["ekf", "deadreckoning"]]), "sweep.compare[1]"),
    (minimal(estimators=["deadreckoning"],
             logs=[{"scenario": "arena"}, {"scenario": "clutter", "estimators": ["ekf"]}],
             compare=[["ekf", "deadreckoning"]]), "sweep.compare[0]"),
])
def test_bad_config_names_the_key(data, key):
    with pytest.raises(ConfigError) as err:
        parse_sweep(data, source="s.toml")
    assert err.value.key == key, str(err.value)
    assert str(err.value).startswith("s.toml: ")


def test_bad_file_and_run_config(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_sweep(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sweep\n")
    with pytest.raises(ConfigError) as err:
        load_sweep(bad)
    assert err.value.key == "<syntax>"
    (tmp_path / "run.toml").write_text("[params]\nparticles = 0\n")
    path = write_sweep(tmp_path, '[sweep]\nname = "t"\nconfig = "run.toml"\n'
                       '[[sweep.logs]]\nscenario = "arena"\n')
    with pytest.raises(ConfigError) as err:
        load_sweep(path)
    assert err.value.key == "params.particles"


def test_expansion_ids_and_paired_logs(tmp_path):
    text = TINY.replace('["deadreckoning", "ekf", "ekf-nn"]', '["fastslam", "ekf", "ekf-nn"]').replace(
        "diverged_ate = 300.0", "diverged_ate = 300.0\nparticles = [5, 7]")
    sweep = load_sweep(write_sweep(tmp_path, text))
    trials = sweep.trials()
    # short: 2 clutter x 2 seeds x (fastslam 5, fastslam 7, ekf, ekf-nn); missing: 1 x 2 x
    # deadreckoning
    assert len(trials) == 2 * 2 * 4 + 2
    ids = [t.trial_id for t in trials]
    assert len(set(ids)) == len(ids)
    assert {t.line for t in trials} == {"fastslam-5", "fastslam-7", "ekf", "ekf-nn",
                                        "deadreckoning"}
    # stable: the same file gives the same ids; a relabel does not change them
    again = load_sweep(write_sweep(tmp_path, (tmp_path / "sweep.toml").read_text()
                                   .replace('label = "short"', 'label = "renamed"')))
    assert [t.trial_id for t in again.trials()] == ids
    # a different seed list changes exactly the new seed's trials
    more = load_sweep(write_sweep(tmp_path, (tmp_path / "sweep.toml").read_text()
                                  .replace("seeds = 2", "seeds = [0, 1, 5]")))
    new_ids = {t.trial_id for t in more.trials()}
    assert set(ids) < new_ids
    assert all(t.params["seed"] == 5 for t in more.trials() if t.trial_id not in set(ids))
    # key order inside a table does not matter (canonical JSON)
    p = trials[0].params
    from comparisons.sweep.config import trial_id

    assert trial_id(dict(reversed(list(p.items())))) == trials[0].trial_id
    assert trial_id({**p, "seed": p["seed"] + 1}) != trials[0].trial_id


def test_shipped_experiments_load():
    smoke = load_sweep(EXPERIMENTS / "smoke.toml")
    trials = smoke.trials()
    assert len(trials) >= 8
    study = load_sweep(EXPERIMENTS / "association_robustness.toml")
    labels = {t.label for t in study.trials()}
    assert len(labels) >= 4
    axes = {k for t in study.trials() for k in t.params["grid"]}
    assert {"clutter_rate", "landmark_spacing", "noise_scale"} <= axes
    lines = {t.line for t in study.trials()}
    assert sum(ln.startswith("fastslam-") for ln in lines) >= 3
    # the joint criteria next to each estimator's default association
    assert {"ekf", "ekf-jcbb", "gtsam", "gtsam-jcbb", "gtsam-jcbb-revise", "gtsam-jcbb-search"} <= lines
    by_label = {t.label: set() for t in study.trials()}
    for t in study.trials():
        by_label[t.label].add(t.line)
    assert "gtsam-jcbb-search" not in by_label["mrclam"]
    assert by_label["mrclam_tuned"] == {"deadreckoning", "fastslam-10", "fastslam-25",
                                        "fastslam-100", "ekf", "gtsam"}
    criteria = load_sweep(EXPERIMENTS / "association_criteria.toml")
    assert {t.line for t in criteria.trials()} == {
        "ekf-nn", "ekf", "ekf-jcbb", "gtsam", "gtsam-jcbb", "gtsam-jcbb-revise",
        "gtsam-jcbb-reassociate", "gtsam-jcbb-search", "fastslam-sequential-25", "fastslam-25"}


# ------------------------------------------------------------------ store


def test_store_lines_torn_tail_and_lock(tmp_path):
    with ResultStore(tmp_path) as store:
        store.append({"trial_id": "a", "status": "ok", "x": 1.5})
        store.append({"trial_id": "b", "status": "failed", "error": "line\nbreak"})
        with pytest.raises(InputError, match="another sweep"), ResultStore(tmp_path):
            pass
    data = (tmp_path / "results.jsonl").read_bytes()
    assert data.count(b"\n") == 2 and data.endswith(b"\n")
    # a kill during a write: half a line without its newline
    with open(tmp_path / "results.jsonl", "ab") as f:
        f.write(b'{"trial_id": "c", "sta')
    assert [r["trial_id"] for r in read_results(tmp_path)] == ["a", "b"]
    with ResultStore(tmp_path) as store:  # reopening cuts the torn tail off
        store.append({"trial_id": "d", "status": "ok"})
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert [json.loads(x)["trial_id"] for x in lines] == ["a", "b", "d"]
    assert read_results(tmp_path)[1]["error"] == "line\nbreak"
    with ResultStore(tmp_path) as store, pytest.raises(ValueError):
        store.append({"trial_id": "e", "v": math.nan})  # NaN is not JSON


def test_store_append_is_one_write_on_an_append_fd(tmp_path, monkeypatch):
    calls = []
    real_write = os.write

    def spy(fd, data):
        calls.append((os.get_blocking(fd), bytes(data)))
        return real_write(fd, data)

    with ResultStore(tmp_path) as store:
        monkeypatch.setattr(os, "write", spy)
        store.append({"trial_id": "a", "payload": "x" * 10000})
        monkeypatch.setattr(os, "write", real_write)
        import fcntl

        assert fcntl.fcntl(store._fd, fcntl.F_GETFL) & os.O_APPEND
    assert len(calls) == 1 and calls[0][1].endswith(b"\n") and calls[0][1].count(b"\n") == 1


# ------------------------------------------------------------------ statistics


@pytest.mark.parametrize("n", [2, 3, 7])
def test_mean_ci_is_the_t_interval(n):
    values = list(np.random.default_rng(n).normal(3.0, 2.0, n))
    s = mean_ci(values)
    lo, hi = stats.t.interval(0.95, n - 1, loc=np.mean(values), scale=stats.sem(values))
    assert s.n == n
    assert s.mean == pytest.approx(np.mean(values))
    assert s.mean - s.half_width == pytest.approx(lo)
    assert s.mean + s.half_width == pytest.approx(hi)


def test_mean_ci_edge_cases():
    assert mean_ci([]).n == 0
    one = mean_ci([2.0])
    assert one.mean == 2.0 and math.isnan(one.half_width)
    assert mean_ci([1.0, None, math.inf, 3.0]).n == 2


def _record(label, line, seed, grid, **metrics):
    return {"trial_id": f"{label}{line}{seed}{grid}", "status": "ok", "label": label,
            "line": line, "seed": seed, "grid": grid, "diverged_ate": 10.0,
            "log": {"name": label, "has_truth_positions": True, "length_unit": "m"},
            "metrics": {"status": "ok", **metrics}, "extras": {}}


def test_curves_fix_other_axes_at_the_easiest_value():
    recs = []
    for seed in range(3):
        for c in (0.0, 1.0, 2.0):
            for p in (1.0, 0.5):
                # accuracy falls with clutter and with missed detections
                recs.append(_record("L", "ekf", seed, {"clutter_rate": c,
                                                        "detection_probability": p},
                                    association_accuracy=1 - 0.1 * c - (1 - p) - 0.01 * seed,
                                    ate_rmse=5.0 + c * 4, spurious=seed, duplicates=0))
    recs.append({**recs[0], "trial_id": "failed", "status": "failed", "metrics": None})
    by_axis = {c.axis: c for c in curves(recs)}
    assert set(by_axis) == {"clutter_rate", "detection_probability"}
    acc = by_axis["clutter_rate"].stats["ekf"]["association_accuracy"]
    assert [s.n for s in acc] == [3, 3, 3]  # detection probability held at 1.0, failed left out
    assert [s.mean for s in acc] == pytest.approx([0.99, 0.89, 0.79])
    det = by_axis["detection_probability"]
    assert det.xs == [0.5, 1.0]
    assert [s.mean for s in det.stats["ekf"]["association_accuracy"]] == pytest.approx(
        [0.49, 0.99])  # clutter held at 0
    div = by_axis["clutter_rate"].stats["ekf"]["diverged"]
    assert [s.mean for s in div] == pytest.approx([0.0, 0.0, 1.0])  # ATE 5, 9, 13 vs 10
    ov = overview(recs)
    assert len(ov) == 1 and ov[0].trials == 19 and ov[0].failed == 1


def test_paired_differences_are_by_seed():
    rng = np.random.default_rng(3)
    recs = []
    for seed in (0, 1, 2, 4, 5):
        for c in (2.0, 0.0):
            # a shared per-seed offset that pairing removes; b is better by 0.05 + 0.01 seed at
            # clutter 2 and equal at 0 up to alternating noise
            shared = 0.2 * seed
            recs.append(_record("L", "a", seed, {"clutter_rate": c},
                                association_accuracy=0.1 + shared, ate_rmse=1.0 + seed))
            gain = (0.05 + 0.01 * seed) if c else 0.01 * (-1) ** seed
            recs.append(_record("L", "b", seed, {"clutter_rate": c},
                                association_accuracy=0.1 + shared + gain,
                                ate_rmse=None if seed == 5 else 1.5 + seed))
    recs.append(_record("L", "b", 9, {"clutter_rate": 0.0}, association_accuracy=0.0))  # no a
    # a failed run's metrics are not used, whatever they hold
    recs.append({**_record("L", "a", 4, {"clutter_rate": 2.0}, association_accuracy=-5.0),
                 "trial_id": "failed", "status": "failed"})
    recs = [recs[i] for i in rng.permutation(len(recs))]  # seeds meet by number, not position
    cells = paired(recs, [("b", "a")])
    acc = [c for c in cells if c.metric == "association_accuracy"]
    assert [c.cell for c in acc] == [{"clutter_rate": 0.0}, {"clutter_rate": 2.0}]
    assert [c.difference.n for c in acc] == [5, 5]
    assert [c.unpaired for c in acc] == [1, 0]  # seed 9 has no partner
    d = np.array([0.05, 0.06, 0.07, 0.09, 0.10])
    hw = stats.t.ppf(0.975, 4) * d.std(ddof=1) / np.sqrt(5)
    assert acc[1].difference.mean == pytest.approx(d.mean())
    assert acc[1].difference.half_width == pytest.approx(hw)
    assert acc[1].line_mean == pytest.approx(0.1 + 0.2 * 12 / 5 + d.mean())
    assert acc[1].verdict == "higher"
    assert acc[0].difference.mean == pytest.approx(0.002)
    assert acc[0].verdict == "no difference resolved"
    # unpaired, the shared offset (0 .. 1) hides the difference in the lines' own intervals
    assert mean_ci([0.1 + 0.2 * s for s in (0, 1, 2, 4, 5)]).half_width > d.mean()
    ate = [c for c in cells if c.metric == "ate_rmse"]
    # b's seed 5 has no ATE: the difference is over the other four, and the cell says so
    assert all(c.difference.n == 4 and c.unpaired == 1 for c in ate)
    assert all(c.difference.mean == pytest.approx(0.5) and not c.repeated for c in ate)
    assert all(c.verdict == "higher" for c in ate)  # the same difference on every seed
    text = paired_findings(cells)
    assert text[0] == ("b against a, association accuracy on L: higher in 2 of 2 cells (1 with "
                       "the interval above 0), lower in 0 (0 with it below 0)")


def _run(label, line, seed, estimator, varies, **metrics):
    r = _record(label, line, seed, {}, **metrics)
    return {**r, "estimator": estimator, "log": {**r["log"], "varies_with_seed": varies}}


def test_paired_seeds_that_repeat_one_run_count_once():
    # deterministic lines on a log the seed does not change: five copies of one difference
    recs = [_run("R", line, seed, "ekf" if line == "a" else "gtsam", False,
                 association_accuracy=0.5 + 0.01 * (line == "b"))
            for seed in range(5) for line in ("a", "b")]
    (cell,) = paired(recs, [("b", "a")], metrics=("association_accuracy",))
    assert cell.repeated and cell.difference.n == 1 and cell.cell == {}
    assert cell.difference.mean == pytest.approx(0.01)
    assert cell.verdict == "no interval (n < 2)"
    assert paired_findings([cell])[0].endswith("; 1 of one run, without an interval")


def test_paired_seeds_are_copies_only_when_nothing_varies_with_them():
    """Equal values on every seed are not copies where the log changes with the seed (a
    simulated log) or an estimator draws random numbers: five samples, not one."""
    for varies, estimator in ((True, "ekf"), (False, "fastslam")):
        recs = [_run("S", line, seed, estimator if line == "b" else "ekf", varies,
                     association_accuracy=1.0) for seed in range(5) for line in ("a", "b")]
        (cell,) = paired(recs, [("b", "a")], metrics=("association_accuracy",))
        assert not cell.repeated and cell.difference.n == 5
        assert cell.verdict == "no difference resolved"
    # a trial that died before its log (no "log") does not make copies independent
    recs = [_run("R", line, seed, "ekf", False, association_accuracy=0.5 + 0.01 * (line == "b"))
            for seed in range(5) for line in ("a", "b")]
    recs.append({**_run("R", "b", 7, "ekf", False), "status": "failed", "log": None,
                 "metrics": None})
    (cell,) = paired(recs, [("b", "a")], metrics=("association_accuracy",))
    assert cell.repeated and cell.difference.n == 1
    # a results file without varies_with_seed: the values decide, as they did
    old = [_record("O", line, seed, {}, association_accuracy=1.0)
           for seed in range(5) for line in ("a", "b")]
    (cell,) = paired(old, [("b", "a")], metrics=("association_accuracy",))
    assert cell.repeated


def test_a_trial_s_log_varies_with_its_seed_when_simulated_or_perturbed():
    from comparisons.harness import LogSpec
    from comparisons.sweep.trial import varies_with_seed

    assert not varies_with_seed(LogSpec(path="x"))
    assert not varies_with_seed(LogSpec(path="x", perturb={"clutter_rate": 0.0,
                                                           "detection_probability": 1.0}))
    assert varies_with_seed(LogSpec(path="x", perturb={"clutter_rate": 2.0}))
    assert varies_with_seed(LogSpec(path="x", perturb={"detection_probability": 0.8}))
    assert varies_with_seed(LogSpec(path="x", perturb={"noise_scale": 1.5}))
    assert varies_with_seed(LogSpec(scenario="arena", scenario_seed=3))


def test_compare_does_not_change_trial_ids(tmp_path):
    with_pairs = load_sweep(write_sweep(tmp_path, TINY))
    without = load_sweep(write_sweep(tmp_path, TINY.replace('compare = [["ekf", "ekf-nn"]]\n', "")))
    assert with_pairs.compare == (("ekf", "ekf-nn"),) and without.compare == ()
    assert [t.trial_id for t in with_pairs.trials()] == [t.trial_id for t in without.trials()]


def test_diverged_needs_truth_and_threshold():
    r = _record("L", "ekf", 0, {}, ate_rmse=None)
    assert metric_value(r, "diverged") == 1.0  # truth positions but no finite ATE
    assert metric_value({**r, "log": {"has_truth_positions": False}}, "diverged") is None
    assert metric_value({**r, "diverged_ate": None}, "diverged") is None


def test_the_diverged_figure_counts_every_bar():
    """A share of 0 draws no bar: each bar says its count, so an empty panel reads as "none"."""
    from comparisons.sweep.analysis import overview
    from comparisons.sweep.plots import diverged_figure

    recs = [_record("L", "ekf", s, {}, ate_rmse=a) for s, a in enumerate((1.0, 20.0, 2.0))]
    recs += [_record("L", "gtsam", s, {}, ate_rmse=1.0) for s in range(3)]
    ax = diverged_figure(overview(recs)).axes[0]
    assert sorted(t.get_text() for t in ax.texts) == ["0/3", "1/3"]


def test_a_run_whose_estimator_failed_diverged():
    """An estimator that failed on the way (a non-finite pose ends the run as a failure) counts
    as diverged; a trial that failed before its estimator ran is not scored; neither has the
    other metrics."""
    ok = _record("L", "ekf", 0, {}, ate_rmse=3.0, association_accuracy=0.9)
    failed = {**ok, "status": "failed", "metrics": {"status": "failed: at step 3: ..."}}
    assert metric_value(ok, "diverged") == 0.0
    assert metric_value(failed, "diverged") == 1.0
    assert metric_value({**failed, "metrics": None}, "diverged") is None
    assert metric_value(failed, "association_accuracy") is None
    # a failure of the metrics, or of the trial after them, is not the estimator's
    metrics_bug = {**failed, "metrics": {"status": "failed: in the metrics: KeyError: 'x'"}}
    assert metric_value(metrics_bug, "diverged") is None
    after = {**ok, "status": "failed", "error": "ValueError: in the extras"}
    assert metric_value(after, "diverged") is None
    # nor is one before the estimator ran: a parameter it refused, a start it could not take
    for status in ("failed: at the start: ValueError: bad", "failed at the start pose prior: x"):
        assert metric_value({**failed, "metrics": {"status": status}}, "diverged") is None


def test_extras_summary_means_finite_values():
    out = extras_summary({"choices": np.array([1.0, 3.0, np.nan]), "empty": np.array([np.nan])})
    assert out == {"choices_mean": 2.0, "empty_mean": None}


def test_progress_plain_lines():
    buf = io.StringIO()
    p = Progress(5, done=1, failed=0, stream=buf, tty=False, interval=0.0)
    p.update({"status": "ok"})
    p.update({"status": "failed"})
    p.close()
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("sweep: 2/5 done, 0 failed, 3 remaining")
    assert lines[-1].startswith("sweep: 3/5 done, 1 failed, 2 remaining")
    assert "ETA" in lines[-1] and "ETA ?" not in lines[-1]


# ------------------------------------------------------------------ running


def test_in_process_sweep_failure_resume_and_report(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sweep = load_sweep(write_sweep(tmp_path, TINY))
    out = tmp_path / "S"
    buf = io.StringIO()
    first = run_sweep(sweep, out, workers=1, stream=buf, tty=False)
    assert first.total == 14 and first.ran == 14 and first.failed == 2
    records = read_results(out)
    assert len(records) == 14 and len({r["trial_id"] for r in records}) == 14
    failed = [r for r in records if r["status"] == "failed"]
    assert {r["label"] for r in failed} == {"missing"}
    assert all("no/such/log/folder" in r["error"] for r in failed)
    ok = [r for r in records if r["status"] == "ok"]
    # every estimator that associates is scored; dead reckoning associates nothing
    assert all((r["metrics"]["association_accuracy"] is None) == (r["estimator"] == "deadreckoning")
               for r in ok)
    assert {r["grid"]["clutter_rate"] for r in ok} == {0.0, 2.0}
    # the same seed and cell give every estimator the same log
    obs = {(r["seed"], r["grid"]["clutter_rate"], r["log"]["observations"]) for r in ok}
    assert len(obs) == 4
    # clutter was really injected: more observations at clutter 2 than at 0 for each seed
    for seed in (0, 1):
        n = {c: o for s, c, o in obs if s == seed}
        assert n[2.0] > n[0.0]
    # resume: nothing is run twice
    again = run_sweep(sweep, out, workers=1, stream=io.StringIO(), tty=False)
    assert again.ran == 0 and again.skipped == 14
    assert len((out / "results.jsonl").read_text().splitlines()) == 14
    # another sweep may not write into this folder
    other = parse_sweep(minimal(name="other"))
    with pytest.raises(InputError, match="holds results of sweep 'tiny'"):
        run_sweep(other, out, workers=1, stream=io.StringIO(), tty=False)

    assert is_sweep_folder(out) and not is_sweep_folder(tmp_path)
    paths = build_sweep_report(out)
    page = paths["html"].read_text()
    assert page.count("data:image/png;base64,") >= 2
    assert "src=\"http" not in page and "<script src" not in page and "<link" not in page
    # no particle axis: the counts are the run configuration's, not an empty list
    assert "FastSLAM particles as the run configuration gives them" in page
    assert "FastSLAM particles []" not in page
    md = paths["summary"].read_text()
    assert "| short | ekf |" in md and "## Failed trials" in md and "no/such/log/folder" in md
    assert (out / "figures" / "short_clutter_rate.svg").is_file()
    # the compare pair: seed by seed in both cells of the short log, with its figure
    assert "### ekf against ekf-nn" in md and "| short | clutter_rate = 2 | assoc. accuracy | 2 |" in md
    assert "ekf against ekf-nn, association accuracy on short: " in md
    assert 'id="fig-paired_ekf_vs_ekf-nn"' in page
    assert (out / "figures" / "paired_ekf_vs_ekf-nn.png").is_file()
    # rebuilt by `slam-compare report DIR`: the pairs come from sweep.json
    from comparisons.cli import main as cli_main

    (out / "summary.md").unlink()
    assert cli_main(["report", str(out)]) == 0
    assert "### ekf against ekf-nn" in (out / "summary.md").read_text()
    # rebuilt from results.jsonl alone
    for name in ("report.html", "summary.md", "sweep.json"):
        (out / name).unlink()
    build_sweep_report(out)
    assert (out / "report.html").is_file() and "| short | ekf |" in (out / "summary.md").read_text()
    # and by the command line's `slam-compare report DIR`
    (out / "report.html").unlink()
    assert cli_main(["report", str(out)]) == 0
    assert (out / "report.html").is_file()


def test_a_changed_sweep_file_reports_its_own_trials_and_thresholds(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    body = TINY.split("[[sweep.logs]]\npath")[0]          # the short log alone: 3 x 2 x 2 trials
    out = tmp_path / "S"
    run_sweep(load_sweep(write_sweep(tmp_path, body)), out, workers=1, stream=io.StringIO(),
              tty=False)
    assert len(read_results(out)) == 12
    # one seed fewer and a threshold below every ATE: nothing reruns, nothing is deleted ...
    changed = body.replace("seeds = 2", "seeds = 1").replace(
        "diverged_ate = 300.0", "diverged_ate = 1e-6").replace('label = "short"',
                                                                'label = "brief"')
    again = run_sweep(load_sweep(write_sweep(tmp_path, changed)), out, workers=1,
                      stream=io.StringIO(), tty=False)
    assert again.ran == 0 and again.total == 6 and len(read_results(out)) == 12
    # ... and the report is the new file's: its 6 trials, every ATE above its threshold
    md = build_sweep_report(out)["summary"].read_text()
    assert ("6 trials recorded (6 ran, 0 failed) of 6 in the sweep; 6 more in results.jsonl "
            "belong to an earlier version of the sweep file and are left out") in md
    assert "| brief | ekf | 2 | 0 | 0 |" in md and "| 1.00 (2/2) |" in md
    assert "| short |" not in md      # a label is no part of a trial's id: the new one shows
    assert "| 0.00 (" not in md


def test_trial_ids_do_not_depend_on_the_working_directory(tmp_path, monkeypatch):
    path = write_sweep(tmp_path, TINY)
    monkeypatch.chdir(tmp_path)
    here = [t.trial_id for t in load_sweep("sweep.toml").trials()]
    monkeypatch.chdir(tmp_path.parent)
    there = load_sweep(path).trials()
    assert [t.trial_id for t in there] == here
    assert there[0].params["log"] == {"scenario": "short.toml"}
    assert Path(there[0].scenario_file) == (tmp_path / "short.toml").resolve()


def test_a_log_can_bring_its_own_run_config(tmp_path):
    (tmp_path / "strict.toml").write_text('[params]\nassociation = "mahalanobis"\n')
    text = ('[sweep]\nname = "own"\nseeds = 1\nestimators = ["ekf"]\n'
            '[[sweep.logs]]\nscenario = "arena"\nlabel = "plain"\n'
            '[[sweep.logs]]\nscenario = "arena"\nlabel = "strict"\nconfig = "strict.toml"\n')
    sweep = load_sweep(write_sweep(tmp_path, text))
    plain, strict = sweep.trials()
    assert "config" not in plain.params
    assert strict.params["config"]["params"] == {"association": "mahalanobis"}
    assert plain.trial_id != strict.trial_id
    with pytest.raises(ConfigError) as info:
        load_sweep(write_sweep(tmp_path, text.replace('"strict.toml"', "3")))
    assert info.value.key == "sweep.logs[1].config"


@pytest.mark.parametrize(("where", "config_line"), [("sweep", 'config = "tc.toml"\n'),
                                                    ("log", "")])
def test_a_variant_is_checked_in_the_run_configs_it_goes_into(tmp_path, where, config_line):
    # The run configuration's [params] sets the confirmation the smoother inherits, in the
    # sweep's own configuration or in a log's: switching it off is a variant, repeating it
    # is refused at the variant's key.
    (tmp_path / "tc.toml").write_text("[params]\ntrack_confirmation = [2, 4]\n")
    log_config = 'config = "tc.toml"\n' if where == "log" else ""
    text = ('[sweep]\nname = "v"\nseeds = 1\nestimators = ["gtsam"]\n' + config_line
            + '[[sweep.logs]]\nscenario = "arena"\nlabel = "a"\n' + log_config
            + '[sweep.variants.gtsam-mh]\nestimator = "gtsam"\n'
            'hypotheses = [{ track_confirmation = "none" }]\n')
    sweep = load_sweep(write_sweep(tmp_path, text))
    assert sweep.variants["gtsam-mh"][0] == "gtsam"
    with pytest.raises(ConfigError) as info:
        load_sweep(write_sweep(tmp_path, text.replace('"none"', "[2, 4]")))
    assert info.value.key == "sweep.variants.gtsam-mh.hypotheses[0]"
    assert "smoother's own" in info.value.message


def test_variants_of_one_estimator_get_distinct_styles():
    from comparisons.sweep.plots import line_colors, line_styles

    lines = ["ekf", "ekf-nn", "ekf-jcbb", "gtsam", "gtsam-jcbb", "fastslam-10", "fastslam-25"]
    colors, styles = line_colors(lines), line_styles(lines)
    for a in lines:
        for b in lines:
            if a != b and str(colors[a]) == str(colors[b]):
                assert styles[a] != styles[b], (a, b)
    assert styles["ekf"] == styles["gtsam"]    # the first line of each colour: the plain style
