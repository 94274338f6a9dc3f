"""Repeated runs with t-intervals, per-step consistency in the results, map GOSPA and the log's
association ceiling in metrics.json, and the Monte Carlo NEES test on the simulator."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import stats
from scipy.stats import chi2

from comparisons.cli import main as cli_main
from comparisons.harness import DEFAULT_SEEDS, compare, estimator_seeds
from comparisons.metrics.aggregate import aggregate_runs, mean_ci
from comparisons.metrics.difficulty import ceiling_summary, log_association_ceiling
from comparisons.metrics.evaluate import (
    evaluate,
    map_gate,
    monte_carlo_nees,
    nees_series,
    trajectory_alignment,
)
from comparisons.metrics.gospa import map_gospa
from comparisons.metrics.monte_carlo import particle_pose_moments
from comparisons.runner import run_estimator
from comparisons.simulator import load_scenario, simulate_seeded
from comparisons.trace import Trace
from estimators import ESTIMATORS, REGISTRY, is_stochastic, nis_includes_pose
from estimators.registry import params_class


@pytest.fixture(scope="module")
def short_log():
    return simulate_seeded(dataclasses.replace(load_scenario("arena"), steps=60), 3)


# ------------------------------------------------------------------ aggregation


@pytest.mark.parametrize("n", [2, 3, 5])
def test_aggregate_is_the_mean_with_the_t_interval(n):
    rng = np.random.default_rng(n)
    runs = [{"status": "ok", "ate": float(rng.normal(10, 2)), "count": int(rng.integers(0, 9)),
             "name": "x", "undefined": None} for _ in range(n)]
    out = aggregate_runs(runs)
    ate = [r["ate"] for r in runs]
    lo, hi = stats.t.interval(0.95, n - 1, loc=np.mean(ate), scale=stats.sem(ate))
    assert out["ate"] == pytest.approx(np.mean(ate))
    assert out["ate_ci95"] == pytest.approx([lo, hi])
    assert out["count"] == pytest.approx(np.mean([r["count"] for r in runs]))
    assert out["undefined"] is None and out["undefined_ci95"] is None  # no run defines it
    assert out["name"] == "x" and out["status"] == "ok"
    assert out["per_seed"] == runs


def test_aggregate_of_one_run_has_no_interval_and_the_same_keys():
    one = aggregate_runs([{"status": "ok", "ate": 3.0, "acc": None}])
    two = aggregate_runs([{"status": "ok", "ate": 3.0, "acc": 0.5},
                          {"status": "ok", "ate": 5.0, "acc": None}])
    assert one["ate"] == 3.0 and one["ate_ci95"] is None
    assert set(one) == set(two) == {"status", "ate", "ate_ci95", "acc", "acc_ci95", "per_seed"}
    assert two["acc"] == 0.5 and two["acc_ci95"] is None  # one defined value: no interval
    assert mean_ci([1.0, None, math.nan, 3.0]).n == 2


def test_aggregate_reports_failed_runs():
    out = aggregate_runs([{"status": "ok", "ate": 1.0}, {"status": "failed at step 3: x"}])
    assert out["status"] == "failed in 1 of 2 runs: failed at step 3: x"
    with pytest.raises(ValueError):
        aggregate_runs([])


# ------------------------------------------------------------------ repeated runs


def test_the_stochastic_flag_says_whether_the_generator_matters(short_log):
    """The registry's flag is a fact about the estimator type: a deterministic estimator gives
    the same trace with any generator, a stochastic one does not."""
    for name in ESTIMATORS:
        params = params_class(name).from_log(short_log)
        a = run_estimator(short_log, name, params, np.random.default_rng(1))
        b = run_estimator(short_log, name, params, np.random.default_rng(2))
        same = np.array_equal(a.poses, b.poses) and np.array_equal(a.final.trajectory,
                                                                   b.final.trajectory)
        assert same != is_stochastic(name), name
    assert REGISTRY["fastslam"].stochastic and not REGISTRY["ekf"].stochastic


def test_compare_repeats_stochastic_estimators_over_seeds(short_log):
    result = compare(short_log, ["fastslam", "ekf"], seed=7, seeds=3, progress=False)
    assert result.seeds == {"fastslam": [7, 8, 9], "ekf": [7]}
    assert len(result.runs["fastslam"]) == 3 and len(result.runs["ekf"]) == 1
    assert result.traces["fastslam"] is result.runs["fastslam"][0]
    fs = result.metrics["fastslam"]
    per = fs["per_seed"]
    assert [p["seed"] for p in per] == [7, 8, 9]
    ates = [p["ate_rmse"] for p in per]
    assert len(set(ates)) == 3  # different estimator seeds, the same log
    assert fs["ate_rmse"] == pytest.approx(np.mean(ates))
    lo, hi = stats.t.interval(0.95, 2, loc=np.mean(ates), scale=stats.sem(ates))
    assert fs["ate_rmse_ci95"] == pytest.approx([lo, hi])
    assert result.metrics["ekf"]["ate_rmse_ci95"] is None
    assert len(result.metrics["ekf"]["per_seed"]) == 1
    # run 0 is the single run of that seed
    single = compare(short_log, ["fastslam"], seed=7, seeds=1, progress=False)
    assert {k: v for k, v in single.metrics["fastslam"]["per_seed"][0].items()
            if k not in ("runtime_s", "ms_per_step", "finish_s")} == {
        k: v for k, v in per[0].items() if k not in ("runtime_s", "ms_per_step", "finish_s")}
    # the keys are the same for every estimator and every number of runs
    assert set(fs) == set(result.metrics["ekf"]) == set(single.metrics["fastslam"])


def test_estimator_seeds_default():
    assert estimator_seeds("fastslam", 4) == list(range(4, 4 + DEFAULT_SEEDS))
    assert estimator_seeds("gtsam", 4, 10) == [4]
    from comparisons.errors import ConfigError

    with pytest.raises(ConfigError, match="--seeds"):
        estimator_seeds("fastslam", 0, 0)


def test_run_writes_means_intervals_per_seed_and_the_ceiling(tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    scenario.write_text('base = "arena"\nname = "short"\nsteps = 40\n')
    out = tmp_path / "out"
    assert cli_main(["run", "--scenario", str(scenario), "--estimators", "fastslam,ekf",
                     "--no-report", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "±" in printed and "association ceiling" in printed
    data = json.loads((out / "metrics.json").read_text())
    fs, ekf = data["estimators"]["fastslam"], data["estimators"]["ekf"]
    assert len(fs["per_seed"]) == DEFAULT_SEEDS and len(ekf["per_seed"]) == 1
    assert [p["seed"] for p in fs["per_seed"]] == list(range(DEFAULT_SEEDS))
    lo, hi = fs["ate_rmse_ci95"]
    assert lo < fs["ate_rmse"] < hi
    assert ekf["ate_rmse_ci95"] is None
    ceiling = data["log"]["association_ceiling"]
    assert 0.0 < ceiling["nearest"] <= 1.0 and ceiling["scored"] > 0
    assert ceiling["clutter_gated"] is None or 0.0 <= ceiling["clutter_gated"] <= 1.0
    config = json.loads((out / "config.json").read_text())
    assert config["estimator_seeds"]["fastslam"] == list(range(DEFAULT_SEEDS))
    assert cli_main(["run", "--scenario", str(scenario), "--seeds", "0", "--no-report",
                     "--out", str(out)]) == 2


# ------------------------------------------------------------------ consistency in the results


def test_nees_share_is_the_per_step_chi2_band(short_log):
    trace = compare(short_log, ["ekf"], seeds=1, progress=False).traces["ekf"]
    m = evaluate(short_log, trace)
    nees, scored = nees_series(short_log, trace.poses, trace.pose_covs)
    lo, hi = chi2.ppf([0.025, 0.975], 3)
    inside = scored & (nees >= lo) & (nees <= hi)
    assert m["nees_share_in_band"] == pytest.approx(inside.sum() / scored.sum())
    assert m["nees_mean"] == pytest.approx(np.nanmean(nees[scored]))
    assert "nees_bounds" not in m and "nis_bounds" not in m
    # NIS: per step, the sum over the step's updates against chi2(2 n_k)
    step = short_log.obs_step
    ok = np.isfinite(trace.nis)
    sums = np.bincount(step[ok], trace.nis[ok], minlength=short_log.num_steps)
    n = np.bincount(step[ok], minlength=short_log.num_steps)
    has = n > 0
    inside = [chi2.ppf(0.025, 2 * k) <= s <= chi2.ppf(0.975, 2 * k)
              for s, k in zip(sums[has], n[has], strict=True)]
    assert m["nis_share_in_band"] == pytest.approx(np.mean(inside))


def test_fastslam_nis_is_left_out_and_its_pose_moments_are_the_particles(short_log):
    assert not nis_includes_pose("fastslam") and nis_includes_pose("ekf")
    result = compare(short_log, ["fastslam"], seeds=1, record_maps=True, progress=False)
    m = result.metrics["fastslam"]
    assert m["nis_mean"] is None and m["nis_share_in_band"] is None
    assert m["nees_share_in_band"] is not None
    trace = result.traces["fastslam"]
    # estimate() is the weighted mean and covariance of the particles (after the step's
    # resampling the weights are equal); 25 particles are all recorded as samples
    for k in (5, 30, 59):
        samples = trace.samples[k]
        assert len(samples) == 25
        mean, cov = particle_pose_moments(samples, np.zeros(len(samples)))
        np.testing.assert_allclose(trace.poses[k], mean, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(trace.pose_covs[k], cov, rtol=1e-9, atol=1e-12)


def test_map_gospa_after_the_alignment_and_its_parts(short_log):
    trace = compare(short_log, ["ekf"], seeds=1, progress=False).traces["ekf"]
    m = evaluate(short_log, trace)
    c = map_gate(short_log)
    g = map_gospa(trace.final.landmarks, short_log.landmarks, c=c,
                  transform=trajectory_alignment(short_log, trace.final.trajectory))
    assert m["map_gospa"] == pytest.approx(g.total)
    assert (m["map_gospa_missed"], m["map_gospa_false"]) == (g.missed, g.false)
    assert m["map_gospa"] ** 2 == pytest.approx(
        m["map_gospa_localisation"] ** 2 + c**2 / 2 * (g.missed + g.false))
    assert m["map_rmse"] is not None  # still there, as a secondary key


def test_ceiling_summary_is_json_safe(short_log):
    summary = ceiling_summary(short_log)
    assert summary == log_association_ceiling(short_log).to_dict()
    json.dumps(summary, allow_nan=False)
    assert summary["clutter_gated"] is None or math.isfinite(summary["clutter_gated"])
    no_truth = dataclasses.replace(short_log, truth_ids=None)
    assert ceiling_summary(no_truth) is None
    empty = log_association_ceiling(dataclasses.replace(
        short_log, truth_ids=np.full(short_log.num_observations, -1)))
    assert empty.to_dict()["nearest"] is None  # nothing scored: NaN becomes None


# ------------------------------------------------------------------ Monte Carlo NEES


def _dead_reckoning(logs) -> list[Trace]:
    return [compare(log, ["deadreckoning"], seeds=1, progress=False).traces["deadreckoning"]
            for log in logs]


@pytest.mark.slow
def test_dead_reckoning_passes_the_monte_carlo_nees_test():
    """30 independent simulated logs: dead reckoning's covariance comes from the motion model
    the simulator draws from, so the NEES averaged over the runs lies in the bounds of
    chi2(3 R) / R at (about) 95 % of the steps; the same runs reporting half their covariance
    fail."""
    logs = [simulate_seeded("arena", s) for s in range(1, 31)]
    traces = _dead_reckoning(logs)
    mc = monte_carlo_nees(logs, traces)
    lo, hi = chi2.ppf([0.025, 0.975], 90) / 30
    assert mc.lower[10] == pytest.approx(lo) and mc.upper[10] == pytest.approx(hi)
    assert mc.share_inside >= 0.90
    overconfident = [dataclasses.replace(t, pose_covs=t.pose_covs * 0.5) for t in traces]
    assert monte_carlo_nees(logs, overconfident).share_inside < 0.5


def test_monte_carlo_needs_runs_of_one_length(short_log):
    longer = simulate_seeded(dataclasses.replace(load_scenario("arena"), steps=61), 3)
    with pytest.raises(ValueError, match="same number of steps"):
        monte_carlo_nees([short_log, longer], _dead_reckoning([short_log, longer]))


def test_sweep_report_shows_the_monte_carlo_nees_over_its_seeds(tmp_path):
    """The sweep's seeds of a simulated log are independent logs: its NEES figure is the Monte
    Carlo test over them, the same as monte_carlo_nees on those logs."""
    import io

    from comparisons.sweep import load_sweep, read_results, run_sweep
    from comparisons.sweep.analysis import nees_curves
    from comparisons.sweep.report import build_sweep_report

    (tmp_path / "short.toml").write_text('base = "arena"\nname = "short"\nsteps = 40\n')
    (tmp_path / "sweep.toml").write_text(
        '[sweep]\nname = "mc"\nseeds = 4\nestimators = ["deadreckoning", "ekf"]\n'
        '[sweep.grid]\nclutter_rate = [0.0, 1.0]\n'
        '[[sweep.logs]]\nscenario = "short.toml"\nlabel = "short"\n')
    sweep = load_sweep(tmp_path / "sweep.toml")
    run_sweep(sweep, tmp_path / "out", workers=1, stream=io.StringIO(), tty=False)
    records = read_results(tmp_path / "out")
    got = {c.line: c.test for c in nees_curves(records)}
    assert set(got) == {"deadreckoning", "ekf"}
    seeds = sorted({r["seed"] for r in records})
    logs = [simulate_seeded(load_scenario(str(tmp_path / "short.toml")), s) for s in seeds]
    traces = [compare(log, ["ekf"], seed=s, seeds=1, progress=False).traces["ekf"]
              for log, s in zip(logs, seeds, strict=True)]
    want = monte_carlo_nees(logs, traces)  # the easiest cell: no injected clutter
    np.testing.assert_allclose(got["ekf"].statistic, want.statistic)
    assert got["ekf"].share_inside == want.share_inside
    assert int(got["ekf"].runs.max()) == 4
    paths = build_sweep_report(tmp_path / "out")
    page = paths["html"].read_text()
    assert 'id="fig-short_nees"' in page and "chi2(3 R) / R" in page


def test_sweep_monte_carlo_nees_keeps_a_run_that_failed_on_the_way():
    """A seed whose estimator failed at step 2 takes part in the sweep's NEES test: from its
    failure on its NEES is NaN, and those steps count as outside the band."""
    from comparisons.sweep.analysis import nees_curves

    def record(seed, nees, status="ok"):
        return {"label": "S", "line": "ekf", "seed": seed, "grid": {}, "status": status,
                "log": {"scenario_seed": seed},
                "series": {"nees": nees, "nees_scored": [True] * len(nees)}}

    good = [record(s, [3.0] * 5) for s in range(3)]
    broken = record(3, [3.0, 3.0, None, None, None], status="failed")
    (with_it,) = nees_curves([*good, broken])
    (without,) = nees_curves(good)
    assert int(with_it.test.runs.max()) == 4 and int(without.test.runs.max()) == 3
    assert without.test.share_inside == 1.0
    assert with_it.test.share_inside == pytest.approx(2 / 5)
