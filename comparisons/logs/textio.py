"""Line-oriented reading of whitespace-separated numeric tables, with errors that name the line.

Every reader goes through :func:`read_table`, so every format gets the same checks: the file
exists, CRLF and a missing final newline are accepted, and a wrong field count, a non-numeric,
NaN or infinite value is a :class:`LogFormatError` naming the file and line.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from comparisons.errors import LogFormatError


def read_text(path: Path) -> str:
    """The whole file as text. Raises LogFormatError if it is missing or not UTF-8 text."""
    if not path.is_file():
        raise LogFormatError(path, "file not found")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise LogFormatError(path, f"not a text file ({exc.reason})") from None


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
            raise LogFormatError(
                path, f"expected {num_fields} fields, got {len(tokens)} (truncated line?)", line_no)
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
