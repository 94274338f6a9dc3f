"""Output safety (comparisons/output.py) and ``simulate --out`` / ``--seed`` through the CLI."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from comparisons import output
from comparisons.cli import main
from comparisons.output import MARKER, OutputError, output_folder, prepare_output

REPO = Path(__file__).resolve().parents[1]


def tree(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (relative path -> content)."""
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def write_run(target: Path, files: dict[str, str]) -> None:
    with output_folder(target) as tmp:
        for name, text in files.items():
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp / name).write_text(text)


def beside(target: Path) -> list[str]:
    """What sits in the target's parent besides the target (temporary or old folders)."""
    return sorted(p.name for p in target.parent.iterdir() if p.name != target.name)


# ------------------------------------------------------------------------ prepare_output

def test_missing_target_is_accepted_and_not_created(tmp_path):
    target = tmp_path / "a" / "b"
    assert prepare_output(target) == target
    assert not (tmp_path / "a").exists()


def test_empty_folder_is_accepted(tmp_path):
    (tmp_path / "out").mkdir()
    write_run(tmp_path / "out", {"x.txt": "1"})
    assert tree(tmp_path / "out").keys() == {"x.txt", MARKER}


@pytest.mark.parametrize("make, words", [
    (lambda p: p.write_text("data"), "is a file, not a folder"),
    (lambda p: (p.mkdir(), (p / "thesis.tex").write_text("mine")), "is a non-empty folder"),
], ids=["file", "foreign folder"])
def test_file_or_foreign_folder_is_refused_and_untouched(tmp_path, make, words):
    target = tmp_path / "out"
    make(target)
    before = tree(target) if target.is_dir() else target.read_bytes()
    with pytest.raises(OutputError) as info:
        prepare_output(target, "--out")
    assert str(info.value).startswith(f"--out {target}: {words}")
    with pytest.raises(OutputError):
        write_run(target, {"x.txt": "1"})
    assert (tree(target) if target.is_dir() else target.read_bytes()) == before
    assert beside(target) == []


@pytest.mark.parametrize("path", ["/proc/x", "/proc/x/y", "/sys/slam-compare-test"])
def test_folder_that_cannot_be_created_is_refused(path):
    with pytest.raises(OutputError) as info:
        prepare_output(path, "--out")
    assert str(info.value).startswith(f"--out {path}: cannot be created")
    assert not os.path.exists(path)


def test_parent_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="is not a folder"):
        prepare_output(tmp_path / "f" / "out")


# ------------------------------------------------------------------------ output_folder

@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two renames"])
def test_second_run_replaces_the_first_whole(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(output, "_exchange", lambda a, b: False)
    target = tmp_path / "out"
    write_run(target, {"old.txt": "1", "sub/deep.txt": "2", "same.txt": "old"})
    write_run(target, {"new.txt": "3", "same.txt": "new"})
    assert tree(target) == {"new.txt": b"3", "same.txt": b"new",
                            MARKER: (target / MARKER).read_bytes()}
    assert beside(target) == []


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_interrupted_run_leaves_the_previous_one_intact(tmp_path, exc):
    target = tmp_path / "out"
    write_run(target, {"metrics.json": "{}", "sub/a.tum": "1 2 3"})
    before = tree(target)
    with pytest.raises(exc), output_folder(target) as tmp:
        (tmp / "metrics.json").write_text("{\"half\": ")
        raise exc()
    assert tree(target) == before
    assert beside(target) == []


def test_interrupted_first_run_leaves_nothing(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt), output_folder(target) as tmp:
        (tmp / "x").write_text("1")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_written_folder_has_ordinary_permissions(tmp_path):
    write_run(tmp_path / "out", {"x": "1"})
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o777 & ~mask


def test_target_turned_foreign_during_the_run_keeps_the_results(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(OutputError) as info, output_folder(target) as tmp:
        (tmp / "result.txt").write_text("hours of work")
        target.mkdir()
        (target / "someone-elses.txt").write_text("x")
    assert str(tmp) in str(info.value)
    assert (tmp / "result.txt").read_text() == "hours of work"
    assert tree(target) == {"someone-elses.txt": b"x"}


def test_sigint_is_held_back_during_the_move():
    done = []
    # Python's own handler, also where pytest was started in the background (SIGINT ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt), output._sigint_held():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            done.append(True)  # reached: the signal waits for the end of the block
    finally:
        signal.signal(signal.SIGINT, previous)
    assert done == [True]


CHILD = """
import sys, time
from comparisons.output import output_folder
with output_folder(sys.argv[1]) as tmp:
    (tmp / "metrics.json").write_text("partial")
    print(tmp, flush=True)
    time.sleep(60)
"""


def signalled_while_writing(child: str, target: Path, sig: int, prefix: str = ""
                            ) -> tuple[subprocess.Popen, Path, str]:
    """Run ``child`` (a script given ``target``) until it prints ``prefix`` and the temporary
    folder it writes into, check the partial file there, send ``sig``; (process, the temporary
    folder, stderr). The child starts with SIGINT's default disposition (Python then raises
    KeyboardInterrupt), also where pytest runs in the background, which ignores SIGINT."""
    proc = subprocess.Popen([sys.executable, "-c", child, str(target)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = ""
        while not line.startswith(prefix) or not line.strip():
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
        tmp = Path(line[len(prefix):].strip())    # the child is now inside the with body
        assert (tmp / "metrics.json").read_text() == "partial"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc, tmp, err


def test_real_sigint_during_writing_leaves_the_previous_run(tmp_path):
    target = tmp_path / "out"
    write_run(target, {"metrics.json": "complete"})
    before = tree(target)
    proc, tmp, err = signalled_while_writing(CHILD, target, signal.SIGINT)
    assert proc.returncode != 0 and "KeyboardInterrupt" in err
    assert tree(target) == before
    assert beside(target) == [] and not tmp.exists()


# ------------------------------------------------------------------------ simulate --out

def simulate(capsys, *argv: str) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = main(["simulate", "--scenario", "arena", *argv])
    return rc, capsys.readouterr().err.strip().splitlines()


def test_simulate_twice_replaces_the_log_whole(tmp_path, capsys):
    out = tmp_path / "log"
    assert simulate(capsys, "--seed", "1", "--out", str(out))[0] == 0
    (out / "stray.txt").write_text("left by hand inside the earlier run")
    first = tree(out)
    assert simulate(capsys, "--seed", "2", "--out", str(out))[0] == 0
    second = tree(out)
    assert "stray.txt" not in second and second.keys() == first.keys() - {"stray.txt"}
    assert second["steps.txt"] != first["steps.txt"]
    assert beside(out) == []


@pytest.mark.parametrize("make, words", [
    (lambda p: p.write_text("x"), "is a file"),
    (lambda p: (p.mkdir(), (p / "notes.md").write_text("mine")), "is a non-empty folder"),
], ids=["file", "foreign folder"])
def test_simulate_refuses_a_file_or_foreign_folder(tmp_path, capsys, make, words):
    out = tmp_path / "log"
    make(out)
    before = tree(out) if out.is_dir() else out.read_bytes()
    rc, err = simulate(capsys, "--out", str(out))
    assert rc == 2 and len(err) == 1, err
    assert f"--out {out}: {words}" in err[0]
    assert (tree(out) if out.is_dir() else out.read_bytes()) == before


def test_simulate_refuses_proc(capsys):
    rc, err = simulate(capsys, "--out", "/proc/x")
    assert rc == 2 and len(err) == 1 and "--out /proc/x: cannot be created" in err[0]


@pytest.mark.parametrize("seed", ["-1", str(2**63)])
def test_simulate_bad_seed_is_one_line(tmp_path, capsys, seed):
    rc, err = simulate(capsys, "--seed", seed, "--out", str(tmp_path / "log"))
    assert rc == 2 and len(err) == 1, err
    assert "simulate: --seed: must be" in err[0] and f"got {seed}" in err[0]
    assert not (tmp_path / "log").exists()


# ------------------------------------------------- a folder another command wrote is kept

def test_a_folder_another_command_wrote_is_refused_and_untouched(tmp_path):
    target = tmp_path / "out"
    with output_folder(target, command="simulate") as tmp:
        (tmp / "steps.txt").write_text("the log")
    before = tree(target)
    with pytest.raises(OutputError, match="holds the output of 'slam-compare simulate', "
                       "which 'slam-compare run' does not replace"):
        prepare_output(target, "--out")
    with pytest.raises(OutputError, match="holds the output of 'slam-compare simulate'"):
        write_run(target, {"metrics.json": "{}"})
    assert tree(target) == before
    # the command that wrote it replaces it
    with output_folder(target, command="simulate") as tmp:
        (tmp / "steps.txt").write_text("the next log")
    assert (target / "steps.txt").read_text() == "the next log"


def test_a_marker_without_a_command_is_not_replaced(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / MARKER).write_text("not json")
    with pytest.raises(OutputError, match=r"holds a \.slam-compare-run file that names no command"):
        prepare_output(target)


def run_cli(capsys, *argv: str) -> tuple[int, list[str]]:
    rc = main(["run", "--estimators", "deadreckoning", "--seeds", "1", "--no-report", *argv])
    return rc, capsys.readouterr().err.strip().splitlines()


def test_run_and_simulate_never_replace_each_others_folders(tmp_path, capsys):
    log, run = tmp_path / "log", tmp_path / "run"
    assert simulate(capsys, "--seed", "1", "--out", str(log))[0] == 0
    assert run_cli(capsys, "--out", str(run))[0] == 0
    logs, runs = tree(log), tree(run)
    rc, err = run_cli(capsys, "--log", str(log), "--out", str(log))
    assert rc == 2 and len(err) == 1 and "holds the output of 'slam-compare simulate'" in err[0]
    rc, err = simulate(capsys, "--seed", "2", "--out", str(run))
    assert rc == 2 and len(err) == 1 and "holds the output of 'slam-compare run'" in err[0]
    assert tree(log) == logs and tree(run) == runs


def test_run_refuses_an_out_folder_that_holds_its_log(tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli(capsys, "--out", str(run))[0] == 0
    log = run / "log"
    assert simulate(capsys, "--seed", "1", "--out", str(log))[0] == 0
    before = tree(run)
    rc, err = run_cli(capsys, "--log", str(log), "--out", str(run))
    assert rc == 2 and len(err) == 1, err
    assert f"--out {run}: holds the log given by --log ({log})" in err[0]
    assert tree(run) == before


# A run whose writing stops half-way: it prints its temporary folder, then waits.
CHILD_RUN = """
import sys, time
import comparisons.run_output as run_output

def slow(tmp, *args, **kwargs):
    (tmp / "metrics.json").write_text("partial")
    print("TMP", tmp, flush=True)
    time.sleep(60)

run_output.write_run = slow
from comparisons.cli import main
sys.exit(main(["run", "--estimators", "deadreckoning", "--seeds", "1", "--no-report",
               "--out", sys.argv[1]]))
"""


def test_sigterm_while_a_run_writes_leaves_the_previous_run_and_says_so(tmp_path):
    """``kill`` / ``timeout`` on ``slam-compare run`` while it writes: one line, exit 143, the
    earlier run intact and the temporary folder removed (the clean-up of Ctrl-C)."""
    target = tmp_path / "out"
    write_run(target, {"metrics.json": "complete"})
    before = tree(target)
    proc, tmp, err = signalled_while_writing(CHILD_RUN, target, signal.SIGTERM, "TMP ")
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == ["slam-compare: terminated"]
    assert tree(target) == before
    assert beside(target) == [] and not tmp.exists()
