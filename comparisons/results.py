"""Result files of a run: metrics.json, config.json and TUM trajectories.

metrics.json  {"length_unit": ..., "log": {...}, "estimators": {"<name>": {<metrics>}}}
              (metric keys and formulas: comparisons/metrics/evaluate.py)
config.json   the effective configuration: command line, config file, each estimator's typed parameters
trajectories/<name>.tum, <name>_online.tum, groundtruth.tum
              TUM format, one line per step: ``t x y z qx qy qz qw`` with z = 0 and the heading
              as a rotation about z. Positions are of the point the ground truth measures (the
              scanner for the Lego log), so evo compares like with like. The Lego ground truth
              has no heading: its rows carry the identity rotation.

Files are written to a temporary name and renamed, so a run that fails leaves earlier files whole
(and no temporary file). A whole run folder is replaced only when complete by
:func:`comparisons.output.output_folder`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .logs.log import Log


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename: readers see the old
    file or the new one, never part of one; a failed write removes the temporary file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def to_jsonable(value: Any) -> Any:
    """``value`` as plain JSON types: numpy arrays and scalars, dataclasses, paths, model objects
    (``to_dict``) converted; anything else unknown becomes its ``str``. NaN stays a float."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set):
        return [to_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "to_dict"):
        return to_jsonable(value.to_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    return str(value)



def _finite_or_null(value: Any) -> Any:
    """NaN and infinities as null (metrics.json is strict JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_null(v) for v in value]
    return value


def json_text(data: Any, **kwargs: Any) -> str:
    """``data`` as strict JSON text, as the result files have it: NaN and infinities as null
    (the report shows configurations in the same form as config.json)."""
    return json.dumps(_finite_or_null(to_jsonable(data)), allow_nan=False, **kwargs)


def write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json_text(data, indent=2) + "\n")


def tum_lines(timestamps: np.ndarray, xy: np.ndarray, heading: np.ndarray | None) -> str:
    """TUM rows for planar poses; rows with a non-finite position are left out, a non-finite
    heading is written as the identity rotation."""
    if heading is None:
        yaw = np.zeros(len(xy))
    else:
        heading = np.asarray(heading, dtype=float)
        yaw = np.where(np.isfinite(heading), heading, 0.0)
    rows = []
    for t, (x, y), th in zip(timestamps, xy, yaw, strict=True):
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        rows.append(f"{t:.6f} {x:.9g} {y:.9g} 0 0 0 {math.sin(th / 2):.9g} {math.cos(th / 2):.9g}")
    return "\n".join(rows) + "\n"


def write_trajectories(out: Path, log: Log, name: str, final: np.ndarray, online: np.ndarray
                       ) -> None:
    """Write <name>.tum (final trajectory) and <name>_online.tum (online estimates)."""
    folder = out / "trajectories"
    for stem, poses in ((name, final), (f"{name}_online", online)):
        atomic_write_text(folder / f"{stem}.tum",
                          tum_lines(log.timestamps, log.truth_point_of(poses), poses[:, 2]))


def write_ground_truth(out: Path, log: Log) -> None:
    if log.truth_xy is None:
        return
    atomic_write_text(out / "trajectories" / "groundtruth.tum",
                      tum_lines(log.timestamps, log.truth_xy, log.truth_heading))
