"""Line-oriented reading of whitespace-separated numeric tables, with errors that name the line.

Every reader goes through :func:`read_table`, so every format gets the same checks: the file
exists and is a readable regular file (a folder, a symbolic link loop, a dangling link or an
unreadable file where the file should be is reported as such), CRLF and a missing final newline
are accepted, a UTF-8 byte-order mark is reported as one, and a wrong field count, a
non-numeric, NaN or infinite value is a :class:`LogFormatError` naming the file and line.
:func:`check_bounds` adds a format's physical range of a column. Numbers in the messages are
plain Python numbers (:func:`plain`), never numpy reprs.
"""

from __future__ import annotations

import errno
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from comparisons.errors import LogFormatError

BOM = "\ufeff"


def plain(value: float | int | np.generic) -> str:
    """A number as the user wrote it: ``1248444170.0``, ``1e+308``, ``7`` (not ``np.float64(...)``)."""
    if isinstance(value, int | np.integer):
        return str(int(value))
    return repr(float(value))


def stat_problem(path: Path, what: str = "a file", missing: str = "file not found") -> str | None:
    """Why ``path`` cannot be reached (a symbolic link loop, a dangling link, nothing there,
    no permission), or None if it can. what: what it should be, for the message ("a file");
    missing: the message when nothing is there."""
    try:
        os.stat(path)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return f"is a symbolic link loop, not {what}"
        if exc.errno == errno.ENOENT:
            if os.path.islink(path):
                return f"is a dangling symbolic link (to {os.readlink(path)}), not {what}"
            return missing
        return f"cannot be read ({exc.strerror or exc})"
    return None


def file_problem(path: Path) -> str | None:
    """Why ``path`` is not a readable regular file, or None if it is one."""
    problem = stat_problem(path)
    if problem is not None:
        return problem
    if path.is_dir():
        return "is a folder, not a file"
    if not path.is_file():
        return "is not a regular file"
    return None


def check_file(path: Path, context: str = "") -> None:
    """Raise a LogFormatError naming ``path`` unless it is a readable regular file.

    context: appended to the message, e.g. ``" (MRCLAM robot 1)"``."""
    problem = file_problem(path)
    if problem is not None:
        raise LogFormatError(path, problem + context)


def read_text(path: Path) -> str:
    """The whole file as text. Raises LogFormatError if it is not a readable UTF-8 text file or
    starts with a UTF-8 byte-order mark (which would otherwise glue itself to the first token)."""
    check_file(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise LogFormatError(path, f"not a text file ({exc.reason})") from None
    except OSError as exc:
        raise LogFormatError(path, f"cannot be read ({exc.strerror or exc})") from None
    if text.startswith(BOM):
        raise LogFormatError(path, "starts with a UTF-8 byte-order mark (BOM); save it as "
                             "UTF-8 without one", 1)
    return text


def read_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) for every non-empty line. Raises LogFormatError if missing."""
    text = read_text(path)
    return [(i, line.strip()) for i, line in enumerate(text.splitlines(), start=1) if line.strip()]


def parse_floats(path: Path, line_no: int, tokens: list[str]) -> list[float]:
    values = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise LogFormatError(path, f"not a number: {tok!r}", line_no) from None
        if not math.isfinite(v):
            raise LogFormatError(path, f"value must be finite, got {tok!r}", line_no)
        values.append(v)
    return values


def check_bounds(path: Path, values: np.ndarray, lines: Sequence[int], what: str,
                 low: float, high: float, why: str = "") -> None:
    """Every value (n,) of a column must lie in [low, high]; else a LogFormatError naming the
    line of the first one outside, e.g. ``v = 1e+308 m/s is outside [-10.0, 10.0] (...)``.

    what: the field and its unit slot, e.g. ``"v [m/s]"``; why: the bound's reason, shown in
    parentheses."""
    values = np.asarray(values, dtype=float)
    bad = np.flatnonzero((values < low) | (values > high))
    if len(bad):
        i = int(bad[0])
        reason = f" ({why})" if why else ""
        raise LogFormatError(path, f"{what} = {plain(values[i])} is outside "
                             f"[{plain(low)}, {plain(high)}]{reason}", lines[i])


def field_count_error(path: Path, expected: int, got: int, line_no: int) -> LogFormatError:
    """A line with the wrong number of fields; too few suggest a line cut short."""
    hint = " (truncated line?)" if got < expected else ""
    return LogFormatError(path, f"expected {expected} fields, got {got}{hint}", line_no)


def read_table(path: Path, num_fields: int | None = None, *, tag: str | None = None,
               min_fields: int | None = None, comment: str = "#") -> tuple[np.ndarray, list[int]]:
    """Read a numeric table. Returns (rows as a list of float lists or a 2-D array, line numbers).

    tag: the first token every record must carry (e.g. "M" for the Lego motor file); it is dropped.
    num_fields: the exact number of numeric fields per record (after the tag), or None.
    min_fields: a lower bound instead (records of varying length, returned as a list).
    """
    rows: list[list[float]] = []
    numbers: list[int] = []
    for line_no, line in read_lines(path):
        if comment and line.startswith(comment):
            continue
        tokens = line.split()
        if tag is not None:
            if tokens[0] != tag:
                raise LogFormatError(path, f"expected a {tag!r} record, got {tokens[0]!r}", line_no)
            tokens = tokens[1:]
        if num_fields is not None and len(tokens) != num_fields:
            raise field_count_error(path, num_fields, len(tokens), line_no)
        if min_fields is not None and len(tokens) < min_fields:
            raise LogFormatError(
                path, f"expected at least {min_fields} fields, got {len(tokens)}", line_no)
        rows.append(parse_floats(path, line_no, tokens))
        numbers.append(line_no)
    if not rows:
        raise LogFormatError(path, "no records (empty file)")
    if num_fields is not None:
        return np.array(rows, dtype=float).reshape(len(rows), num_fields), numbers
    return rows, numbers  # type: ignore[return-value]
