"""The append-only result store ``DIR/results.jsonl``: one JSON line per finished trial.

Crash safety: each record is written as one whole line by a single ``os.write`` on a file
descriptor opened with O_APPEND, then fsync'ed, by the one process that drives the sweep (workers
only return records). A ``kill -9`` at any moment therefore leaves complete lines, plus at worst
one torn last line without its newline; :func:`read_results` ignores such a line and
:class:`ResultStore` cuts it off before appending, so the next record starts on a line of its own.
A second sweep on the same folder at the same time is refused (an flock on ``DIR/.lock``).
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any

from comparisons.errors import InputError

RESULTS = "results.jsonl"
LOCK = ".lock"


def is_sweep_folder(folder: str | Path) -> bool:
    """True if ``folder`` holds a sweep's results (``results.jsonl``)."""
    return (Path(folder) / RESULTS).is_file()


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """Every complete record of a results file (or of ``DIR/results.jsonl``), in file order.

    A last line without its newline (a write cut short) is ignored, and so is any line that is
    not a JSON object with a ``trial_id``; a trial that occurs twice keeps its first record."""
    path = Path(path)
    if path.is_dir():
        path = path / RESULTS
    if not path.exists():
        return []
    data = path.read_bytes()
    lines = data.split(b"\n")
    lines = lines[:-1]  # the part after the last newline: empty or a torn line
    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    for raw in lines:
        try:
            rec = json.loads(raw)
        except ValueError:
            continue
        if not isinstance(rec, dict) or not isinstance(rec.get("trial_id"), str):
            continue
        if rec["trial_id"] in seen:
            continue
        seen.add(rec["trial_id"])
        out.append(rec)
    return out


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
        self.folder.mkdir(parents=True, exist_ok=True)
        self._lock_fd = os.open(self.folder / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            self._lock_fd = None
            raise InputError(f"{self.folder}: another sweep is writing to this folder") from None
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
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
