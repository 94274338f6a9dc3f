"""Logs: the one log type and its readers (format detected from the folder or file).

A named dataset (``isam.DATASETS``, e.g. ``"victoria-park"``) is read from GTSAM's example data
when no file or folder of that name exists."""

from __future__ import annotations

import os
from pathlib import Path

from comparisons.errors import LogFormatError

from .log import CLUTTER, UNKNOWN, Log

FORMATS = ("isam", "lego", "mrclam", "native")


def detect_format(path: Path) -> str:
    from . import isam, lego, mrclam, native

    if isam.is_isam_file(path):
        return "isam"
    if native.is_native_folder(path):
        return "native"
    if lego.is_lego_folder(path):
        return "lego"
    if mrclam.is_mrclam_folder(path):
        return "mrclam"
    raise LogFormatError(path, "not a log: found no Lego (robot4_*.txt), MRCLAM (Robot<N>_*.dat) "
                         "or slam-compare (manifest.toml) files, nor an iSAM file")


def read_log(path: str | Path, format: str | None = None, robot: int = 1) -> Log:
    """Read a log folder or iSAM file, or a named dataset; ``format`` forces one of FORMATS
    instead of detecting it."""
    from . import isam
    from .textio import stat_problem

    path = Path(path)
    if not os.path.lexists(path) and str(path) in isam.DATASETS:
        return isam.read_isam(isam.dataset_path(str(path)), name=str(path))
    problem = stat_problem(path, what="a log folder or file", missing="no such file or folder")
    if problem is not None:
        raise LogFormatError(path, problem)
    fmt = format or detect_format(path)
    if fmt == "isam":
        return isam.read_isam(path)
    if not path.is_dir():
        raise LogFormatError(path, "a log is a folder, not a file (only an iSAM log is a file)")
    if fmt == "lego":
        from .lego import read_lego

        return read_lego(path)
    if fmt == "mrclam":
        from .mrclam import read_mrclam

        return read_mrclam(path, robot=robot)
    if fmt == "native":
        from .native import read_native

        return read_native(path)
    raise LogFormatError(path, f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")


__all__ = ["CLUTTER", "FORMATS", "UNKNOWN", "Log", "detect_format", "read_log"]
