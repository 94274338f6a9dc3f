"""Sweep progress: trials done, failed and remaining, with an estimate of the time left.

On a terminal a tqdm bar; otherwise (logs, CI) one plain line every ``interval`` seconds and a
last one at the end, so a redirected sweep log stays short and readable.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from comparisons.progress import format_seconds


class Progress:
    """Counts of a sweep of ``total`` trials, ``done`` and ``failed`` of them already recorded
    (``done`` includes ``failed``). The ETA is the remaining count times this session's mean
    time per finished trial (trials finished by earlier, resumed sessions do not count)."""

    def __init__(self, total: int, done: int = 0, failed: int = 0, *,
                 stream: TextIO | None = None, tty: bool | None = None,
                 interval: float = 10.0) -> None:
        self.total, self.done, self.failed = total, done, failed
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.interval = interval
        self.start = time.monotonic()
        self.session_done = 0
        self._last_print = self.start
        self._bar: Any = None
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, unit="trial", desc="sweep",
                             file=self.stream, dynamic_ncols=True)
            self._bar.set_postfix(failed=failed)

    @property
    def remaining(self) -> int:
        return self.total - self.done

    def eta(self) -> float | None:
        if self.remaining == 0:
            return 0.0
        if self.session_done == 0:
            return None
        return (time.monotonic() - self.start) / self.session_done * self.remaining

    def line(self) -> str:
        return (f"sweep: {self.done}/{self.total} done, {self.failed} failed, "
                f"{self.remaining} remaining, elapsed {format_seconds(time.monotonic() - self.start)}"
                f", ETA {format_seconds(self.eta())}")

    def update(self, record: dict[str, Any]) -> None:
        self.done += 1
        self.session_done += 1
        if record.get("status") != "ok":
            self.failed += 1
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(failed=self.failed)
            return
        now = time.monotonic()
        if now - self._last_print >= self.interval:
            self._last_print = now
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        print(self.line(), file=self.stream, flush=True)
