"""``slam-compare bench --clutter N``: every estimator on the cluttered arena (a measurement; no
speed is asserted here)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from comparisons.cli import main
from comparisons.commands.bench import clutter_bench


def test_clutter_bench_rows(tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = main(["bench", "--clutter", "20", "--steps", "3", "--estimators", "deadreckoning,ekf",
               "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "arena: 3 steps" in text and "clutter 20 per step" in text
    data = json.loads(out.read_text())
    assert data["steps"] == 3 and data["clutter"] == 20
    rows = {r["estimator"]: r for r in data["rows"]}
    assert list(rows) == ["deadreckoning", "ekf"]
    for r in rows.values():
        assert r["steps"] == 3 and r["status"] == "ok"
        assert np.isfinite(r["ms_per_step"]) and r["ms_per_step"] > 0
        assert r["max_step_ms"] >= r["ms_per_step"]
    assert rows["deadreckoning"]["landmarks"] == 0 and rows["ekf"]["landmarks"] > 0


def test_clutter_is_really_added():
    quiet, _ = clutter_bench(0.0, 5, ["deadreckoning"])
    noisy, _ = clutter_bench(50.0, 5, ["deadreckoning"])
    assert noisy.num_observations > quiet.num_observations + 100


def test_an_estimator_over_the_budget_is_stopped_and_measured_over_its_steps():
    _, (row,) = clutter_bench(20.0, 4, ["ekf"], budget_s=0.0)
    assert row["steps"] == 1 and row["status"] == "stopped after 1 of 4 steps (0 s budget)"
    assert row["ms_per_step"] > 0


@pytest.mark.parametrize("argv, words", [
    (["--steps", "5"], "bench: --steps: only with --clutter"),
    (["--clutter", "-1"], "--clutter"),
    (["--clutter", "1e12"], "--clutter"),
    (["--clutter", "5", "--steps", "0"], "--steps"),
    (["--clutter", "5", "--log", "x"], "bench: --log: --clutter runs on the simulated arena"),
    (["--clutter", "5", "--particles", "10", "20"], "give one particle count"),
    (["--clutter", "5", "--estimators", "nope"], "unknown estimator"),
])
def test_bad_clutter_options_are_one_line(capsys, argv, words):
    rc = main(["bench", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert words in err[0]
