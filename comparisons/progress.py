"""Progress of long work on stderr: one estimator run's steps and its final solve.

On a terminal a tqdm bar per run, which says when the run has moved on to its final solve
(``finish``: the smoother's batch solve, re-association and map search, which take a minute or
more on MRCLAM). Otherwise (logs, CI, ``nohup``) plain lines, and only for a run that takes
long: a line every ``interval`` seconds with the step reached, and during the final solve with
the time it has taken (from a timer thread: the solve reports nothing itself), then one at the
end. A run shorter than ``interval`` prints nothing, so a redirected short run's stderr stays
empty. A stream that cannot be written (its reader gone, a full disk) silences the progress,
never the run.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, TextIO


def format_seconds(seconds: float | None) -> str:
    """``m:ss`` or ``h:mm:ss``; "?" for None."""
    if seconds is None:
        return "?"
    seconds = round(seconds)
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class RunProgress:
    """The progress of one run of ``steps`` steps named ``label`` (module docstring): call
    :meth:`step` after each step, :meth:`finishing` before the final solve and :meth:`close`
    at the end, also when the run failed or was interrupted."""

    def __init__(self, label: str, steps: int, *, stream: TextIO | None = None,
                 tty: bool | None = None, interval: float = 10.0) -> None:
        self.label, self.steps = label, steps
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.interval = interval
        self.start = self._last = time.monotonic()
        self.done = 0
        self.spoke = False         # a plain line was printed
        self.silent = False        # the stream could not be written: no more lines
        self.solving: float | None = None    # when the final solve started
        self._stop = threading.Event()
        self._timer: threading.Thread | None = None
        self._lock = threading.Lock()
        self._bar: Any = None
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=steps, desc=f"{label:>13}", unit="step", leave=True,
                             file=self.stream)

    def _say(self, text: str) -> None:
        with self._lock:
            if self.silent:
                return
            self.spoke = True
            self._last = time.monotonic()
            try:
                print(f"{self.label}: {text}", file=self.stream, flush=True)
            except (OSError, ValueError):   # ValueError: a closed stream
                self.silent = True

    def _elapsed(self, since: float | None = None) -> str:
        return format_seconds(time.monotonic() - (self.start if since is None else since))

    def step(self) -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.update()
        elif time.monotonic() - self._last >= self.interval:
            self._say(f"step {self.done}/{self.steps}, {self._elapsed()}")

    def finishing(self) -> None:
        self.solving = time.monotonic()
        if self._bar is not None:
            self._bar.set_postfix_str("final solve", refresh=True)
            return
        if self.spoke:
            self._say(f"{self.done} steps in {self._elapsed()}; the final solve")
        if self.interval > 0:      # (0: every step is a line; a timer would spin)
            self._timer = threading.Thread(target=self._beat, daemon=True)
            self._timer.start()

    def _beat(self) -> None:
        while not self._stop.wait(self.interval):
            self._say(f"final solve, {self._elapsed(self.solving)} so far")

    def close(self, status: str = "ok") -> None:
        """End the progress; ``status`` is the run's ("ok" or its failure)."""
        self._stop.set()
        if self._timer is not None:
            self._timer.join()
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.spoke or time.monotonic() - self.start >= self.interval:
            self._say(f"done in {self._elapsed()}" if status == "ok" else
                      f"stopped after {self.done} steps and {self._elapsed()}: {status}")


__all__ = ["RunProgress", "format_seconds"]
