"""The append-only result store ``DIR/results.jsonl``: one JSON line per finished trial.

Crash safety: each record is written as one whole line by a single ``os.write`` on a file
descriptor opened with O_APPEND, then fsync'ed, by the one process that drives the sweep (workers
only return records). A ``kill -9`` at any moment therefore leaves complete lines, plus at worst
one torn last line without its newline; :func:`read_results` ignores such a line and
:class:`ResultStore` cuts it off before appending, so the next record starts on a line of its own.
A complete line that is not a trial's record (a hand edit, a disk error) is skipped too, but
counted: :func:`scan_results` returns the count, and a resumed sweep prints it as a warning
(those trials are run again).
A second sweep on the same folder at the same time is refused (an flock on ``DIR/.lock``).
"""

from __future__ import annotations

import fcntl
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from comparisons.errors import InputError

RESULTS = "results.jsonl"
LOCK = ".lock"


def is_sweep_folder(folder: str | Path) -> bool:
    """True if ``folder`` holds a sweep's results (``results.jsonl``)."""
    return (Path(folder) / RESULTS).is_file()


@dataclass
class ResultsScan:
    """What :func:`scan_results` found in a results file.

    records: the complete records in file order (a trial that occurs twice keeps its first);
    skipped_lines: the line numbers (1-based) of complete, non-blank lines that are not a JSON
    object with a string ``trial_id``; torn_tail: whether the file ends in a line without its
    newline (a write cut short; ignored, and not counted in ``skipped_lines``);
    duplicates: records of a trial already seen (ignored)."""

    records: list[dict[str, Any]] = field(default_factory=list)
    skipped_lines: list[int] = field(default_factory=list)
    torn_tail: bool = False
    duplicates: int = 0

    def warning(self, path: str | Path) -> str | None:
        """One line about the skipped lines, or None when there are none."""
        n = len(self.skipped_lines)
        if not n:
            return None
        shown = ", ".join(map(str, self.skipped_lines[:5])) + (", ..." if n > 5 else "")
        return (f"warning: {path}: skipped {n} unreadable line{'s' if n > 1 else ''} "
                f"(line{'s' if n > 1 else ''} {shown}): not a trial's record; "
                "their trials, if any, run again")


def scan_results(path: str | Path) -> ResultsScan:
    """Read a results file (or ``DIR/results.jsonl``); see :class:`ResultsScan`."""
    path = Path(path)
    if path.is_dir():
        path = path / RESULTS
    scan = ResultsScan()
    if not os.path.lexists(path):
        return scan
    try:
        data = path.read_bytes()
    except OSError as exc:  # a folder or a link loop where the file should be, no permission
        raise InputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    lines = data.split(b"\n")
    scan.torn_tail = lines[-1] != b""
    lines = lines[:-1]  # the part after the last newline: empty or a torn line
    seen: set[str] = set()
    for line_no, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except ValueError:  # not JSON, or not UTF-8
            scan.skipped_lines.append(line_no)
            continue
        if not isinstance(rec, dict) or not isinstance(rec.get("trial_id"), str):
            scan.skipped_lines.append(line_no)
            continue
        if rec["trial_id"] in seen:
            scan.duplicates += 1
            continue
        seen.add(rec["trial_id"])
        scan.records.append(rec)
    return scan


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """Every complete record of a results file (or of ``DIR/results.jsonl``), in file order.

    A last line without its newline (a write cut short) is ignored, and so is any line that is
    not a JSON object with a ``trial_id`` (:func:`scan_results` counts those); a trial that
    occurs twice keeps its first record."""
    return scan_results(path).records


def encode_record(record: dict[str, Any]) -> bytes:
    """One line of JSON (no NaN: non-finite numbers must already be None) with its newline."""
    text = json.dumps(record, sort_keys=True, separators=(",", ":"), allow_nan=False)
    if "\n" in text:  # json.dumps escapes newlines in strings; guard the line format anyway
        raise ValueError("a record must encode to one line")
    return text.encode() + b"\n"


class ResultStore:
    """Appends records to ``DIR/results.jsonl`` (see the module docstring). Use as a context
    manager; holds the folder's lock while open."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / RESULTS
        self._fd: int | None = None
        self._lock_fd: int | None = None

    def __enter__(self) -> ResultStore:
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            self._lock_fd = os.open(self.folder / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise InputError(f"{self.folder}: cannot write a sweep here "
                             f"({exc.strerror or exc})") from None
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            self._lock_fd = None
            raise InputError(f"{self.folder}: another sweep is writing to this folder") from None
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError as exc:
            self.__exit__()
            raise InputError(f"{self.path}: cannot be opened for appending "
                             f"({exc.strerror or exc})") from None
        self._cut_torn_tail()
        return self

    def _cut_torn_tail(self) -> None:
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            os.truncate(self.path, keep)
            os.fsync(self._fd)  # type: ignore[arg-type]

    def append(self, record: dict[str, Any]) -> None:
        """Write one record as one line, durably, before returning."""
        if self._fd is None:
            raise RuntimeError("ResultStore is not open")
        line = encode_record(record)
        written = os.write(self._fd, line)
        while written < len(line):  # not expected on a local file; finish the line if it happens
            written += os.write(self._fd, line[written:])
        os.fsync(self._fd)

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None
