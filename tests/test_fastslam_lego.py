"""FastSLAM on the real Lego log (read from ../shared/data beside the checkout)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import LEGO, require

from comparisons import cli
from comparisons.harness import stream_rng, validate_landmark_ekf
from comparisons.logs import read_log
from comparisons.logs.log import Log
from comparisons.metrics.evaluate import evaluate, map_gate, trajectory_alignment
from comparisons.metrics.mapping import match_map
from comparisons.runner import run_estimator
from estimators import FastSLAMParams
from fastslam.validate import compare_updates

SEEDS = (1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def lego() -> Log:
    require(LEGO)
    return read_log(LEGO, format="lego")


@pytest.fixture(scope="module")
def lecture_runs(lego: Log) -> list[tuple[dict, float]]:
    """evaluate() of the lecture set-up (25 particles, lecture constants) for seeds 1..5, with
    the random stream of ``slam-compare run --seed S``, and the map RMSE after the alignment of
    the online (weighted-mean) trajectory."""
    out = []
    for seed in SEEDS:
        # the lecture's rule: each observation decided alone, in order
        params = FastSLAMParams.from_log(lego, particles=25, assignment="sequential")
        trace = run_estimator(lego, "fastslam", params, stream_rng(seed, "fastslam"))
        m = evaluate(lego, trace)
        online = match_map(trace.final.landmarks, lego.landmarks, map_gate(lego),
                           trajectory_alignment(lego, trace.poses))
        out.append((m, online.rmse))
    return out


@pytest.mark.slow
def test_lecture_figures(lecture_runs: list[tuple[dict, float]]) -> None:
    metrics = [m for m, _ in lecture_runs]
    # The lecture's program: ATE 80.1 mm mean (76-88), 6 landmarks, 0 spurious, map RMSE 46 mm.
    assert np.mean([m["ate_rmse_online"] for m in metrics]) <= 85.0
    assert all(m["landmarks"] == 6 for m in metrics)
    assert all(m["spurious"] == 0 for m in metrics)
    assert all(m["missed"] == 0 for m in metrics)
    # evaluate() aligns the map with the best particle's path (one sample of the smoothing
    # distribution); the spread over seeds is large (about 42-60 mm per seed).
    assert np.mean([m["map_rmse"] for m in metrics]) <= 50.0
    # The lecture's program writes only its mean trajectory: its map after that alignment.
    assert np.mean([rmse for _, rmse in lecture_runs]) <= 50.0
    assert np.mean([m["ate_rmse"] for m in metrics]) <= 90.0
    for m in metrics:
        assert m["status"] == "ok" and m["ms_per_step"] > 0


def test_validate_ekf_on_a_short_log(lego: Log) -> None:
    result = validate_landmark_ekf(lego.head(60), particles=10, seed=3)
    assert result.updates > 100
    assert result.ok and result.max_rel <= 1e-9


def test_validation_detects_a_wrong_update(lego: Log) -> None:
    from comparisons.runner import run_estimator as run

    short = lego.head(40)
    params = FastSLAMParams.from_log(short, particles=5, record_updates=True)
    updates = run(short, "fastslam", params, np.random.default_rng(0)).final.info["updates"]
    assert compare_updates(updates, params.sensor.Q, params.sensor.offset).ok
    bad = {k: v.copy() for k, v in updates.items()}
    bad["cov"][len(bad["cov"]) // 2] *= 1.0 + 1e-6
    result = compare_updates(bad, params.sensor.Q, params.sensor.offset)
    assert not result.ok and result.max_rel_cov == pytest.approx(1e-6, rel=1e-3)


def test_updates_are_recorded_only_on_request(lego: Log) -> None:
    short = lego.head(10)
    trace = run_estimator(short, "fastslam", FastSLAMParams.from_log(short, particles=3),
                          np.random.default_rng(0))
    assert "updates" not in trace.final.info


@pytest.mark.slow
def test_validate_ekf_command_exits_0_on_the_lego_log(capsys: pytest.CaptureFixture[str]) -> None:
    require(LEGO)
    code = cli.main(["validate-ekf", "--log", str(LEGO), "--particles", "5", "--seed", "2"])
    out = capsys.readouterr().out
    assert code == 0
    assert "updates compared with filterpy" in out and "OK" in out


def test_bench_command_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    require(LEGO)
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "--log", str(LEGO), "--particles", "5", "20", "--repeat", "1",
                     "--plain-particles", "3", "--plain-steps", "20", "--per-step", "ekf",
                     "--json", str(out)]) == 0
    import json

    got = json.loads(out.read_text())
    rows = got["rows"]
    assert [(r["estimator"], r["kernel"], r["particles"]) for r in rows] == [
        ("fastslam", "numba", 5), ("fastslam", "numba", 20), ("fastslam", "numpy", 5),
        ("fastslam", "numpy", 20), ("fastslam2", "numpy", 5), ("fastslam2", "numpy", 20)]
    assert all(r["ms_per_step"] > 0 for r in rows)
    plain = got["plain"]
    assert (plain["particles"], plain["steps"]) == (3, 20) and plain["us_per_particle_step"] > 0
    # each FastSLAM 1.0 row's factor is the plain figure over its own, both measured in this
    # run; FastSLAM 2.0 is another filter than the plain one, and gets none
    for r in rows:
        if r["estimator"] == "fastslam":
            assert r["speedup"] == pytest.approx(plain["us_per_particle_step"]
                                                 / r["us_per_particle_step"])
        else:
            assert r["speedup"] is None
    assert got["warm_up_s"] > 0
    assert [r["estimator"] for r in got["per_step"]] == ["ekf"]
    assert got["per_step"][0]["ms_per_step"] > 0 and got["per_step"][0]["status"] == "ok"
    printed = capsys.readouterr().out
    assert "ms/step" in printed and "plain per-particle" in printed and "warm-up" in printed
    assert cli.main(["bench", "--log", str(LEGO), "--estimators", "ekf"]) == 2
    assert cli.main(["bench", "--log", str(LEGO), "--per-step", "fastslam"]) == 2
    assert cli.main(["bench", "--log", str(LEGO), "--plain-steps", "0"]) == 2
