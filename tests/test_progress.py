"""Progress of a run on stderr (comparisons/progress.py): a bar on a terminal, plain lines for
a long run elsewhere, nothing for a short one."""

from __future__ import annotations

import io

from comparisons.progress import RunProgress, format_seconds


def drive(progress: RunProgress, steps: int) -> None:
    for _ in range(steps):
        progress.step()
    progress.finishing()
    progress.close()


def test_a_short_run_off_a_terminal_prints_nothing():
    stream = io.StringIO()
    drive(RunProgress("ekf", 50, stream=stream, tty=False, interval=3600.0), 50)
    assert stream.getvalue() == ""


def test_a_long_run_off_a_terminal_prints_plain_lines():
    stream = io.StringIO()
    # interval 0: every step counts as long
    drive(RunProgress("gtsam", 3, stream=stream, tty=False, interval=0.0), 3)
    lines = stream.getvalue().splitlines()
    assert lines[:3] == ["gtsam: step 1/3, 0:00", "gtsam: step 2/3, 0:00", "gtsam: step 3/3, 0:00"]
    assert lines[3] == "gtsam: 3 steps in 0:00; the final solve"
    assert lines[4] == "gtsam: done in 0:00" and len(lines) == 5


def test_a_long_final_solve_off_a_terminal_says_so_while_it_runs():
    """The steps took no time, the final solve does: a line from the timer while it runs."""
    import time

    stream = io.StringIO()
    progress = RunProgress("gtsam", 2, stream=stream, tty=False, interval=0.05)
    progress.step()
    progress.step()
    progress.finishing()
    time.sleep(0.3)
    progress.close()
    lines = stream.getvalue().splitlines()
    assert any(line.startswith("gtsam: final solve, 0:00 so far") for line in lines), lines
    assert lines[-1] == "gtsam: done in 0:00"


def test_a_failed_run_is_not_done_and_a_dead_stream_silences_the_progress():
    stream = io.StringIO()
    progress = RunProgress("ekf", 5, stream=stream, tty=False, interval=0.0)
    progress.step()
    progress.close("failed at step 1: boom")
    assert stream.getvalue().splitlines()[-1] == (
        "ekf: stopped after 1 steps and 0:00: failed at step 1: boom")

    class Gone(io.StringIO):
        def write(self, text: str) -> int:
            raise BrokenPipeError(32, "Broken pipe")

    quiet = RunProgress("ekf", 5, stream=Gone(), tty=False, interval=0.0)
    quiet.step()         # no error: the run goes on
    quiet.close()
    assert quiet.silent


def test_a_terminal_gets_a_bar_that_names_the_final_solve():
    stream = io.StringIO()
    drive(RunProgress("gtsam", 4, stream=stream, tty=True), 4)
    text = stream.getvalue()
    assert "gtsam" in text and "4/4" in text and "final solve" in text


def test_format_seconds():
    assert format_seconds(None) == "?"
    assert format_seconds(59.6) == "1:00"
    assert format_seconds(3725) == "1:02:05"
