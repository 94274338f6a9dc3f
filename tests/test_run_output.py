"""``slam-compare run`` writes its folder whole or not at all."""

from __future__ import annotations

import json

import pytest

from comparisons.cli import main


def run(out, *extra):
    return main(["run", "--estimators", "deadreckoning,ekf", "--no-report", "--out", str(out),
                 *extra])


def test_second_run_replaces_the_first_whole(tmp_path, lego_path):
    out = tmp_path / "out"
    assert run(out) == 0                                   # the simulated arena
    assert (out / "trajectories" / "ekf.tum").is_file()
    assert main(["run", "--log", str(lego_path), "--estimators", "deadreckoning", "--no-report",
                 "--out", str(out)]) == 0
    assert not (out / "trajectories" / "ekf.tum").exists()  # nothing of the old run stays
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics["estimators"]) == ["deadreckoning"] and metrics["length_unit"] == "mm"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_interrupted_run_leaves_the_previous_one_intact(tmp_path, monkeypatch):
    out = tmp_path / "out"
    assert run(out) == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("comparisons.results.write_json", interrupted)
    monkeypatch.setattr("comparisons.run_output.write_json", interrupted)
    assert run(out, "--seed", "3") == 130
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


@pytest.mark.parametrize("kind", ["file", "foreign", "proc"])
def test_bad_output_folder_refused_before_any_work(tmp_path, capsys, kind):
    target = {"file": tmp_path / "f", "foreign": tmp_path / "mine", "proc": "/proc/x"}[kind]
    if kind == "file":
        target.write_text("keep me")
    if kind == "foreign":
        target.mkdir()
        (target / "thesis.tex").write_text("keep me")
    assert run(target) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0]
    if kind == "file":
        assert target.read_text() == "keep me"
    if kind == "foreign":
        assert [p.name for p in target.iterdir()] == ["thesis.tex"]
