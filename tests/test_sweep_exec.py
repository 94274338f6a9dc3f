"""Sweep execution: 1 worker, 2 local processes and a real Dask LocalCluster give identical
records; a sweep killed with SIGKILL half-way resumes with every trial exactly once; the CLI."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from comparisons.sweep import comparable, load_sweep, read_results, run_sweep

ROOT = Path(__file__).resolve().parents[1]

SWEEP = """
[sweep]
name = "exec"
seeds = 2
estimators = ["fastslam", "ekf"]
particles = [5]
diverged_ate = 300.0
[sweep.grid]
clutter_rate = [0.0, 1.0]
[[sweep.logs]]
scenario = "short.toml"
label = "short"
"""


def make_sweep(tmp_path: Path, steps: int = 40, seeds: int = 2, extra: str = "") -> Path:
    (tmp_path / "short.toml").write_text(f'base = "arena"\nname = "short"\nsteps = {steps}\n')
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP.replace("seeds = 2", f"seeds = {seeds}") + extra)
    return path


def by_id(folder: Path) -> dict[str, dict]:
    return {r["trial_id"]: comparable(r) for r in read_results(folder)}


@pytest.mark.slow
def test_one_worker_two_workers_and_dask_give_identical_records(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.chdir(tmp_path)
    sweep = load_sweep(make_sweep(tmp_path))
    expected_ids = {t.trial_id for t in sweep.trials()}
    assert len(expected_ids) == 8
    results = {}
    for name, kw in (("serial", {"workers": 1}), ("pool", {"workers": 2}),
                     ("dask", {"workers": 2, "dask": "local"})):
        outcome = run_sweep(sweep, tmp_path / name, stream=io.StringIO(), tty=False, **kw)
        assert outcome.ran == 8 and outcome.failed == 0
        results[name] = by_id(tmp_path / name)
        assert set(results[name]) == expected_ids
    assert results["pool"] == results["serial"]
    assert results["dask"] == results["serial"]
    # the parallel runs really ran elsewhere: other processes than this one, more than one
    for name in ("pool", "dask"):
        workers = {r["worker"] for r in read_results(tmp_path / name)}
        assert len(workers) == 2, workers
        assert all(not w.endswith(f":{os.getpid()}") for w in workers)
    # and the records hold real, seed-dependent results
    accs = {r["metrics"]["association_accuracy"] for r in results["serial"].values()}
    assert len(accs) > 4


def children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _cli(*args: str, cwd: Path, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    return subprocess.Popen([sys.executable, "-m", "comparisons.cli", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.slow
def test_sigkill_half_way_then_resume_runs_every_trial_exactly_once(tmp_path):
    config = make_sweep(tmp_path, steps=80, seeds=4)
    expected = {t.trial_id for t in load_sweep(config).trials()}
    assert len(expected) == 16
    out = tmp_path / "S"
    results = out / "results.jsonl"
    proc = _cli("sweep", str(config), "--out", str(out), "--workers", "2", "--no-report",
                cwd=tmp_path)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if results.exists() and results.read_bytes().count(b"\n") >= 3:
            break
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.01)
    workers = children(proc.pid)
    assert len(workers) >= 2  # the pool workers (and multiprocessing's resource tracker)
    os.kill(proc.pid, signal.SIGKILL)  # the sweep process only: its workers must not linger
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 20
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(p) for p in workers), "worker processes outlived the killed sweep"
    data = results.read_bytes()
    lines = data.split(b"\n")
    complete = [json.loads(x) for x in lines[:-1]]
    assert 3 <= len(complete) < len(expected), "the kill came too late to test a resume"
    assert lines[-1] == b"" or not lines[-1].endswith(b"}")  # nothing but whole lines or a torn tail
    first_ids = [r["trial_id"] for r in complete]

    proc = _cli("sweep", str(config), "--out", str(out), "--workers", "2", cwd=tmp_path)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert "resuming" in stderr
    assert f"{len(expected) - len(complete)} run now" in stdout
    ids = [json.loads(x)["trial_id"] for x in results.read_text().splitlines()]
    assert len(ids) == len(set(ids)) == len(expected)
    assert set(ids) == expected
    assert ids[: len(first_ids)] == first_ids  # earlier lines untouched
    assert all(r["status"] == "ok" for r in read_results(out))
    assert (out / "report.html").is_file() and (out / "summary.md").is_file()


def test_cli_bad_config_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[sweep]\nname = "x"\nestimators = ["nope"]\n[[sweep.logs]]\nscenario = "arena"\n')
    proc = _cli("sweep", str(bad), "--out", str(tmp_path / "o"), cwd=tmp_path)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert stderr.strip().count("\n") == 0 and "sweep.estimators" in stderr
    proc = _cli("sweep", str(bad), "--out", str(tmp_path / "o"), "--workers", "0", cwd=tmp_path)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "--workers" in stderr
