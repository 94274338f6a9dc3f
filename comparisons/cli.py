"""The ``slam-compare`` command line. Each subcommand lives in ``comparisons/commands/<name>.py``
with ``add_arguments(parser)`` and ``main(args) -> int``.

Bad input (an :class:`InputError`) is printed as one line on stderr with exit status 2. Ctrl-C
and SIGTERM end a command with one line and exit status 130 and 143, after the same clean-up
(an unfinished output folder removed, a sweep's workers stopped, its records whole).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading
from typing import Any, TextIO

from .errors import InputError

# (command, module under comparisons.commands, one-line help)
COMMANDS: list[tuple[str, str, str]] = [
    ("run", "run", "run estimators on a log and write metrics, trajectories and a report"),
    ("validate-ekf", "validate_ekf", "replay FastSLAM's landmark EKF updates through filterpy"),
    ("bench", "bench", "FastSLAM milliseconds per step at 25 to 10000 particles"),
    ("simulate", "simulate", "generate a simulated log of a scenario (data/scenarios)"),
    ("report", "report", "rebuild report.html and summary.md from saved results"),
    ("sweep", "sweep", "run a resumable Monte Carlo sweep (local processes or Dask) and report"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slam-compare",
        description="Compare 2-D landmark SLAM estimators side by side on the same logs.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module, help_text in COMMANDS:
        mod = importlib.import_module(f"comparisons.commands.{module}")
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.add_arguments(p)
        p.set_defaults(_main=mod.main)
    return parser


class _PipeTolerantStdout:
    """sys.stdout that, once its reader has gone (``slam-compare run | head``), drops what is
    printed instead of raising BrokenPipeError: the command goes on and writes its results."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._detach()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._detach()

    def _detach(self) -> None:
        # once the reader has gone, later writes and the interpreter's flush at exit go to
        # /dev/null
        devnull = os.open(os.devnull, os.O_WRONLY)
        with contextlib.suppress(OSError, ValueError):
            os.dup2(devnull, self._stream.fileno())
        os.close(devnull)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, ``timeout``), raised where Ctrl-C's KeyboardInterrupt is: what cleans
    up after an interrupt (an output folder's temporary folder, a sweep's worker pool) cleans
    up after a termination too."""


def _terminate(signum: int, frame: Any) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # in the main thread only (signal's rule); the sweep's workers are spawned, without it
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        return _with_stdout(args)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def _with_stdout(args: argparse.Namespace) -> int:
    stdout = sys.stdout
    # None: Python's stdout when file descriptor 1 is closed (print then writes nothing)
    wrapped = stdout is not None and not isinstance(stdout, _PipeTolerantStdout)
    if wrapped:
        sys.stdout = _PipeTolerantStdout(stdout)  # type: ignore[assignment]
    try:
        return _run(args)
    finally:
        if wrapped:
            # what is still buffered goes out through the wrapper, which drops it if the
            # reader has gone: the interpreter's own flush at exit would raise
            sys.stdout.flush()
            sys.stdout = stdout


def _run(args: argparse.Namespace) -> int:
    try:
        from .commands.options import check_options

        check_options(args)
        return int(args._main(args) or 0)
    except InputError as exc:
        print(f"slam-compare: error: {exc}", file=sys.stderr)
        return 2
    except Terminated:
        print("slam-compare: terminated", file=sys.stderr)
        return 143   # 128 + SIGTERM, the shell's status of a terminated command
    except KeyboardInterrupt:
        print("slam-compare: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
