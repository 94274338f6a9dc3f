"""Hostile command lines: extreme values in a native log, ``--robot`` for a log without robots,
``--log`` naming a link loop or a dangling link, and ``sweep --out`` naming something that is
not a sweep's results folder. Each is one line on stderr with exit status 2."""

from __future__ import annotations

import io
import json
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from conftest import LEGO, MRCLAM, require

from comparisons.cli import main
from comparisons.errors import InputError, OutputError
from comparisons.logs import read_log
from comparisons.logs.log import Log
from comparisons.logs.native import write_native
from comparisons.output import MARKER
from comparisons.sweep import parse_sweep, run_sweep
from comparisons.sweep.store import RESULTS
from estimators.models import DifferentialDrive, RangeBearingSensor


def cli(capsys, *argv: str) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = main(list(argv))
    return rc, capsys.readouterr().err.strip().splitlines()


def small_log(folder: Path) -> Path:
    """A valid three-step native log with two observations."""
    log = Log(name="small", length_unit="mm", timestamps=np.array([0.0, 0.2, 0.4]),
              controls=np.array([[10.0, 12.0], [11.0, 11.0], [9.0, 10.0]]),
              obs_start=np.array([0, 1, 1, 2]),
              obs_z=np.array([[500.0, 0.1], [700.0, -0.2]]), motion=DifferentialDrive(155.0),
              sensor=RangeBearingSensor(30.0, 200.0, 0.26),
              start_pose=np.array([0.0, 0.0, 0.0]))
    return write_native(log, folder)


def set_cell(path: Path, row: int, column: int, value: str) -> int:
    """Set field ``column`` of data row ``row`` (0 = the first record); returns its line number."""
    lines = path.read_text().splitlines()
    data = [i for i, line in enumerate(lines) if not line.startswith("#")]
    tokens = lines[data[row]].split()
    tokens[column] = value
    lines[data[row]] = " ".join(tokens)
    path.write_text("\n".join(lines) + "\n")
    return data[row] + 1


def set_manifest(folder: Path, table: str, key: str, value: float) -> None:
    path = folder / "manifest.toml"
    data = tomllib.loads(path.read_text())
    assert key in data[table]
    data[table][key] = value
    path.write_text(tomli_w.dumps(data))


# ------------------------------------------------------------------ extreme native values

# (file, data row, column) of a table value -> the words of the message
TABLE_CASES = {
    "observation range 1e200": ("observations.txt", 1, 1, "1e200", "range must be in [0, 1e+09]"),
    "control 1e308": ("steps.txt", 2, 2, "1e308", "|value| must be <= 1e+09"),
}
MANIFEST_CASES = {
    "sensor offset 1e308": ("sensor", "offset", 1e308, "sensor.offset: must be <= 1e+09"),
    "sigma_bearing 1e300": ("sensor", "sigma_bearing", 1e300,
                            "sensor.sigma_bearing: must be <= 1e+09"),
    "motion factor 1e308": ("motion", "motion_factor", 1e308,
                            "motion.motion_factor: must be <= 1e+09"),
    "sigma_range 1e-300": ("sensor", "sigma_range", 1e-300,
                           "sensor.sigma_range: must be >= 1e-09"),
}


def run_log(capsys, folder: Path, tmp_path: Path) -> tuple[int, list[str]]:
    return cli(capsys, "run", "--log", str(folder), "--estimators", "deadreckoning",
               "--no-report", "--out", str(tmp_path / "out"))


@pytest.mark.parametrize("case", sorted(TABLE_CASES))
def test_extreme_table_value_is_one_line_naming_file_and_line(tmp_path, capsys, case):
    name, row, column, value, words = TABLE_CASES[case]
    folder = small_log(tmp_path / "log")
    line = set_cell(folder / name, row, column, value)
    rc, err = run_log(capsys, folder, tmp_path)
    assert rc == 2 and len(err) == 1, err
    assert f"{folder / name}:{line}: {words}, got '{value}'" in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("case", sorted(MANIFEST_CASES))
def test_extreme_manifest_value_is_one_line_naming_the_key(tmp_path, capsys, case):
    table, key, value, words = MANIFEST_CASES[case]
    folder = small_log(tmp_path / "log")
    set_manifest(folder, table, key, value)
    rc, err = run_log(capsys, folder, tmp_path)
    assert rc == 2 and len(err) == 1, err
    assert f"{folder / 'manifest.toml'}: {words}" in err[0]
    assert not (tmp_path / "out").exists()


def test_the_unedited_small_log_runs(tmp_path, capsys):
    """The cases above fail because of the one edited value."""
    rc, err = run_log(capsys, small_log(tmp_path / "log"), tmp_path)
    assert rc == 0, err


def test_a_log_without_observations_runs(tmp_path, capsys):
    """A valid log whose steps saw nothing (``counts.observations = 0``): every estimator runs,
    the association ceiling, which no observation defines, prints as "-"."""
    import dataclasses

    from comparisons.harness import LogSpec, build_log

    log = build_log(LogSpec(scenario="arena", scenario_changes={"scenario.steps": 3}), 0)
    blind = dataclasses.replace(log, obs_start=np.zeros(log.num_steps + 1, dtype=int),
                                obs_z=np.zeros((0, 2)), truth_ids=np.zeros(0, dtype=int))
    folder = write_native(blind, tmp_path / "blind")
    capsys.readouterr()
    rc = main(["run", "--log", str(folder), "--estimators", "deadreckoning,ekf,gtsam",
               "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "nearest neighbour -, the estimators' rule -" in out
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())["estimators"]
    assert {m["status"] for m in metrics.values()} == {"ok"}


def test_scenario_seed_for_a_log_is_refused(tmp_path, capsys):
    rc, err = cli(capsys, "run", "--log", str(small_log(tmp_path / "log")), "--scenario-seed",
                  "5", "--estimators", "deadreckoning", "--out", str(tmp_path / "out"))
    assert rc == 2 and len(err) == 1, err
    assert "run: --scenario-seed: seeds the scenario a run simulates (--scenario)" in err[0]
    assert not (tmp_path / "out").exists()


def test_the_help_names_the_default_estimators(capsys):
    from comparisons.commands.run import DEFAULT_SCENARIO_SEED
    from comparisons.harness import DEFAULT_ESTIMATORS, LogSpec

    assert LogSpec(scenario="arena").scenario_seed == DEFAULT_SCENARIO_SEED

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default: {','.join(DEFAULT_ESTIMATORS)};" in text


def test_bench_per_step_names_its_own_option(capsys):
    rc, err = cli(capsys, "bench", "--per-step", "nope")
    assert rc == 2 and len(err) == 1 and "--per-step: nope: unknown estimator" in err[0], err


@pytest.mark.parametrize("change, hint", [(1, False), (-1, True)], ids=["long", "short"])
def test_a_line_with_the_wrong_field_count(tmp_path, capsys, change, hint):
    """Only a line with too few fields is suggested to be cut short."""
    folder = small_log(tmp_path / "log")
    path = folder / "observations.txt"
    lines = path.read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    tokens = lines[row].split()
    n = len(tokens)
    lines[row] = " ".join([*tokens, "1"][:n + change])
    path.write_text("\n".join(lines) + "\n")
    rc, err = run_log(capsys, folder, tmp_path)
    assert rc == 2 and len(err) == 1, err
    assert f"observations.txt:{row + 1}: expected {n} fields, got {n + change}" in err[0]
    assert ("truncated line?" in err[0]) == hint


# ------------------------------------------------------------------ --robot

def robot_run(capsys, tmp_path: Path, *argv: str) -> tuple[int, list[str]]:
    return cli(capsys, "run", *argv, "--estimators", "deadreckoning", "--no-report",
               "--out", str(tmp_path / "out"))


@pytest.mark.parametrize("kind", ["lego", "native", "scenario"])
@pytest.mark.parametrize("robot", ["1", "2"])
def test_robot_for_a_log_without_robots_is_refused(tmp_path, capsys, kind, robot):
    if kind == "lego":
        source = ["--log", str(require(LEGO))]
    elif kind == "native":
        source = ["--log", str(small_log(tmp_path / "log"))]
    else:
        source = ["--scenario", "arena"]
    rc, err = robot_run(capsys, tmp_path, *source, "--robot", robot)
    assert rc == 2 and len(err) == 1, err
    assert "run: --robot: only an MRCLAM log" in err[0]
    if kind != "scenario":
        assert f"is in the {kind} format" in err[0]
    assert not (tmp_path / "out").exists()


def test_robot_for_the_isam_dataset_is_refused(tmp_path, capsys):
    rc, err = robot_run(capsys, tmp_path, "--log", "victoria-park", "--robot", "1")
    assert rc == 2 and len(err) == 1, err
    assert "victoria-park is in the isam format" in err[0]


def test_robot_for_a_forced_format_is_refused(tmp_path, capsys):
    folder = small_log(tmp_path / "log")
    rc, err = robot_run(capsys, tmp_path, "--log", str(folder), "--format", "native",
                        "--robot", "3")
    assert rc == 2 and "only an MRCLAM log" in err[0]


def test_mrclam_keeps_robot_1_by_default_and_takes_another(tmp_path, capsys):
    folder = require(MRCLAM)
    rc, err = robot_run(capsys, tmp_path, "--log", str(folder))
    assert rc == 0, err
    log_1 = json.loads((tmp_path / "out" / "metrics.json").read_text())["log"]
    rc, err = robot_run(capsys, tmp_path, "--log", str(folder), "--robot", "2")
    assert rc == 0, err
    log_2 = json.loads((tmp_path / "out" / "metrics.json").read_text())["log"]
    assert log_1["steps"] == read_log(folder, robot=1).num_steps
    assert log_2["steps"] == read_log(folder, robot=2).num_steps
    assert log_1["observations"] != log_2["observations"]


def test_no_robot_for_lego_still_runs(tmp_path, capsys):
    rc, err = robot_run(capsys, tmp_path, "--log", str(require(LEGO)))
    assert rc == 0, err


# ------------------------------------------------------------------ --log links

def test_log_that_is_a_link_loop(tmp_path, capsys):
    link = tmp_path / "loop"
    os.symlink(link.name, link)
    rc, err = robot_run(capsys, tmp_path, "--log", str(link))
    assert rc == 2 and len(err) == 1, err
    assert f"{link}: is a symbolic link loop, not a log folder or file" in err[0]


def test_log_that_is_a_two_link_loop(tmp_path, capsys):
    os.symlink("b", tmp_path / "a")
    os.symlink("a", tmp_path / "b")
    rc, err = robot_run(capsys, tmp_path, "--log", str(tmp_path / "a"))
    assert rc == 2 and "is a symbolic link loop" in err[0]


def test_log_that_is_a_dangling_link(tmp_path, capsys):
    link = tmp_path / "log"
    os.symlink(tmp_path / "gone", link)
    rc, err = robot_run(capsys, tmp_path, "--log", str(link))
    assert rc == 2 and len(err) == 1, err
    assert f"{link}: is a dangling symbolic link (to {tmp_path / 'gone'})" in err[0]
    assert "no such file" not in err[0]


def test_missing_log_is_still_no_such_file(tmp_path, capsys):
    rc, err = robot_run(capsys, tmp_path, "--log", str(tmp_path / "none"))
    assert rc == 2 and err == [f"slam-compare: error: {tmp_path / 'none'}: no such file or folder"]


def test_link_to_a_log_still_reads(tmp_path):
    folder = small_log(tmp_path / "log")
    os.symlink(folder, tmp_path / "link")
    assert read_log(tmp_path / "link").num_steps == 3


# ------------------------------------------------------------------ sweep --out

SWEEP = {"sweep": {"name": "s", "seeds": 1, "estimators": ["deadreckoning"],
                   "logs": [{"scenario": "arena"}]}}


def write_sweep(tmp_path: Path) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(tomli_w.dumps(SWEEP))
    return path


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.mark.parametrize("kind, words", [
    ("file", "is a file, not a folder"),
    ("foreign", f"is a non-empty folder that holds no sweep results (no {RESULTS} file)"),
    ("run folder", "holds the output of 'slam-compare run', which 'slam-compare sweep' does not replace"),
    ("proc", "cannot be created"),
])
def test_sweep_out_that_is_no_sweep_folder_is_refused_before_any_trial(tmp_path, capsys,
                                                                     monkeypatch, kind, words):
    import comparisons.sweep.execute as execute

    ran = []
    monkeypatch.setattr(execute, "_run_serial", lambda jobs: ran.append(jobs) or iter(()))
    out = {"file": tmp_path / "f", "foreign": tmp_path / "mine", "run folder": tmp_path / "run",
           "proc": Path("/proc/x")}[kind]
    if kind == "file":
        out.write_text("keep me")
    elif kind == "foreign":
        out.mkdir()
        (out / "thesis.tex").write_text("keep me")
    elif kind == "run folder":
        out.mkdir()
        (out / MARKER).write_text('{"tool": "slam-compare", "command": "run"}\n')
        (out / "metrics.json").write_text("{}")
    before = (tree(out) if out.is_dir() else out.read_bytes()) if kind != "proc" else None
    rc, err = cli(capsys, "sweep", str(write_sweep(tmp_path)), "--out", str(out),
                  "--workers", "1")
    assert rc == 2 and len(err) == 1, err
    assert f"--out {out}: {words}" in err[0]
    assert ran == []
    if kind == "proc":
        assert not out.exists()
    else:
        assert (tree(out) if out.is_dir() else out.read_bytes()) == before


def test_sweep_results_folder_is_resumed_and_an_empty_one_used(tmp_path):
    sweep = parse_sweep(SWEEP)
    out = tmp_path / "S"
    out.mkdir()  # empty: used
    first = run_sweep(sweep, out, workers=1, stream=io.StringIO(), tty=False)
    assert first.ran == 1 and (out / RESULTS).is_file()
    (out / "notes.txt").write_text("a note beside the results")  # still a sweep's folder
    again = run_sweep(sweep, out, workers=1, stream=io.StringIO(), tty=False)
    assert again.ran == 0 and again.skipped == 1


def test_run_sweep_names_the_option_it_is_given(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match=r"^out .*: is a file"):
        run_sweep(parse_sweep(SWEEP), tmp_path / "f", workers=1, stream=io.StringIO(),
                  tty=False, option="out")
    assert issubclass(OutputError, InputError)


@pytest.mark.parametrize("lines", [1, 2])
def test_a_reader_that_stops_early_does_not_stop_the_run(tmp_path, lines):
    """``slam-compare run | head -1``: the run goes on after its reader has gone and writes
    its results; nothing on stderr, also from the flush of what was still buffered."""
    import subprocess
    import sys

    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "comparisons.cli", "run", "--estimators",
                             "deadreckoning", "--seeds", "1", "--no-report", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=Path(__file__).resolve().parents[1],
                            # buffered, as for a user: the first line comes at once (flushed),
                            # the rest when the run ends, seconds after the pipe closed
                            env={k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"})
    assert proc.stdout is not None and proc.stderr is not None
    # the lines a run flushes before its estimators run: the log, the association ceiling
    first = [proc.stdout.readline() for _ in range(lines)]
    assert first[0].startswith(b"log arena:")
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 0, err
    assert err == ""
    assert (out / "metrics.json").is_file()


def test_a_closed_stdout_is_no_error(tmp_path):
    """``slam-compare simulate ... >&-``: Python's stdout is None, and print writes nothing."""
    import subprocess
    import sys

    out = tmp_path / "log"
    proc = subprocess.run([sys.executable, "-c", "import sys; from comparisons.cli import main; "
                           f"sys.stdout = None; sys.exit(main(['simulate', '--out', {str(out)!r}]))"],
                          capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert (out / "manifest.toml").is_file()


def test_report_out_for_a_sweep_is_refused(tmp_path, capsys):
    """A sweep's report is rebuilt in its own folder: an --out would be ignored."""
    folder = tmp_path / "sweep"
    folder.mkdir()
    (folder / RESULTS).write_text("")
    rc, err = cli(capsys, "report", str(folder), "--out", str(tmp_path / "elsewhere"))
    assert rc == 2 and len(err) == 1 and "a sweep's report is rebuilt in its own folder" in err[0]
    assert not (tmp_path / "elsewhere").exists()
