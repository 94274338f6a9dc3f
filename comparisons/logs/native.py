"""The project's own log format: a folder with ``manifest.toml`` and plain-text tables.

The format is documented exactly in ``data/README.md``. In short::

    manifest.toml      format, version, name, length unit, motion model, sensor, start, counts, files
    steps.txt          step t u_1 ... u_k            (one row per step, steps 0..T-1 in order)
    observations.txt   step range bearing [truth_id] (grouped by step, steps non-decreasing)
    truth.txt          step x y theta                (optional; one row per step, nan = unknown)
    landmarks.txt      id x y                        (optional; true landmarks)

Floats are written with ``repr(float)`` (the shortest text that reads back as the same double), so
:func:`write_native` followed by :func:`read_native` reproduces every array bit for bit. Every
problem in a table is a :class:`LogFormatError` naming the file and line; a bad manifest value is a
:class:`ConfigError` naming the key (a TOML syntax error is a LogFormatError with its line).
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tomli_w
from pydantic import AfterValidator, BaseModel, field_validator, model_validator

from comparisons.errors import ConfigError, LogFormatError
from comparisons.schema import check
from estimators.fields import (
    MAGNITUDE_MAX,
    STRICT,
    Count,
    Flag,
    FloatArray,
    Integer,
    Name,
    NonNegativeInt,
    Positive,
    error_at,
)
from estimators.models import RangeBearingSensor
from estimators.models.motion import MotionSpec

from .log import CLUTTER, UNKNOWN, Log
from .textio import field_count_error, read_lines, read_text

FORMAT_NAME = "slam-compare-log"
FORMAT_VERSION = 1
MANIFEST = "manifest.toml"
MANIFEST_HEADER = "# slam-compare log manifest (format described in data/README.md)\n"
DEFAULT_FILES = {"steps": "steps.txt", "observations": "observations.txt",
                 "truth": "truth.txt", "landmarks": "landmarks.txt"}
CONTROL_NAMES = {"differential_drive": ("l", "r"), "odometry_increment": ("dx", "dy", "dtheta")}
# Keys of ``info`` that describe where a log was read from; the reader sets them itself.
READER_INFO_KEYS = ("format", "path")


def is_native_folder(folder: Path) -> bool:
    return (Path(folder) / MANIFEST).is_file()


# --------------------------------------------------------------------------------------- writing

def _f(value: float) -> str:
    """repr of a double: shortest text that parses back to the same bits ('nan', 'inf' too)."""
    return repr(float(value))


def _toml_plain(value: Any) -> Any:
    """``value`` as the plain types tomli-w writes: None (TOML has no null) dropped, numpy
    scalars and arrays as Python numbers and lists, paths and other objects as text."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value)  # tomli-w writes str(float): the shortest exact text, nan, inf
    if isinstance(value, str):
        return value
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, list | tuple):
        return [_toml_plain(v) for v in value if v is not None]
    if isinstance(value, dict):
        return {str(k): _toml_plain(v) for k, v in value.items() if v is not None}
    return str(value)


def _write_table(path: Path, header: str, columns: list[list[str]]) -> None:
    rows = [" ".join(cells) for cells in zip(*columns, strict=True)] if columns else []
    path.write_text("\n".join([f"# {header}", *rows]) + "\n", encoding="utf-8")


def _floats(values: np.ndarray) -> list[str]:
    return [repr(v) for v in np.asarray(values, dtype=float).tolist()]


def _ints(values: np.ndarray) -> list[str]:
    return [str(v) for v in np.asarray(values).astype(np.int64).tolist()]


def write_native(log: Log, folder: str | Path) -> Path:
    """Write ``log`` as a native log folder (created if needed; our files are overwritten).

    Arrays are written with repr-exact floats, so ``read_native`` gives back identical arrays.
    ``info`` goes to the manifest's ``[info]`` table (TOML has no null: None values are left out).
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise LogFormatError(folder, "exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    T = log.num_steps
    steps = np.arange(T)
    has_xy = log.truth_xy is not None
    has_heading = log.truth_heading is not None
    files = {"steps": DEFAULT_FILES["steps"], "observations": DEFAULT_FILES["observations"]}
    if has_xy or has_heading:
        files["truth"] = DEFAULT_FILES["truth"]
    if log.landmarks is not None:
        files["landmarks"] = DEFAULT_FILES["landmarks"]

    names = CONTROL_NAMES.get(log.motion.name,
                              tuple(f"u{i}" for i in range(log.motion.control_dim)))
    _write_table(folder / files["steps"], "step t " + " ".join(names),
                 [_ints(steps), _floats(log.timestamps)]
                 + [_floats(log.controls[:, j]) for j in range(log.motion.control_dim)])

    obs_cols = [_ints(log.obs_step), _floats(log.obs_z[:, 0]), _floats(log.obs_z[:, 1])]
    header = "step range bearing"
    if log.truth_ids is not None:
        obs_cols.append(_ints(log.truth_ids))
        header += f" truth_id  (truth_id {CLUTTER} = clutter, {UNKNOWN} = unknown)"
    _write_table(folder / files["observations"], header, obs_cols)

    if "truth" in files:
        xy = log.truth_xy if has_xy else np.full((T, 2), np.nan)
        th = log.truth_heading if has_heading else np.full(T, np.nan)
        _write_table(folder / files["truth"], f"step x y theta  (truth point: {log.truth_point})",
                     [_ints(steps), _floats(xy[:, 0]), _floats(xy[:, 1]), _floats(th)])
    num_landmarks = 0
    if log.landmarks is not None:
        num_landmarks = len(log.landmarks)
        ids = log.landmark_ids if log.landmark_ids is not None else np.arange(num_landmarks)
        _write_table(folder / files["landmarks"], "id x y",
                     [_ints(ids), _floats(log.landmarks[:, 0]), _floats(log.landmarks[:, 1])])

    top: dict[str, Any] = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "name": log.name,
                           "length_unit": log.length_unit, "truth_point": log.truth_point}
    if log.min_likelihood is not None:
        top["min_likelihood"] = float(log.min_likelihood)
    start: dict[str, Any] = {}
    if log.start_pose is not None:
        start["pose"] = np.asarray(log.start_pose, dtype=float).tolist()
    if log.start_cov is not None:
        start["cov"] = np.asarray(log.start_cov, dtype=float).tolist()
    manifest: dict[str, Any] = {
        **top,
        "counts": {"steps": T, "observations": log.num_observations,
                   **({"landmarks": num_landmarks} if "landmarks" in files else {})},
        "files": files,
        "truth": {"position": has_xy, "heading": has_heading,
                  "associations": log.truth_ids is not None},
        "motion": log.motion.to_dict(),
        "sensor": log.sensor.to_dict(),
    }
    if start:
        manifest["start"] = start
    info = {k: v for k, v in log.info.items() if k not in READER_INFO_KEYS}
    if info:
        manifest["info"] = info
    text = tomli_w.dumps(_toml_plain(manifest))
    (folder / MANIFEST).write_text(MANIFEST_HEADER + text, encoding="utf-8")
    return folder


# --------------------------------------------------------------------------------------- reading

class Counts(BaseModel):
    """``[counts]``: the number of rows of each table, checked against the tables."""

    model_config = STRICT
    steps: Count
    observations: NonNegativeInt
    landmarks: NonNegativeInt | None = None


def _inside_folder(name: str) -> str:
    if Path(name).is_absolute() or ".." in Path(name).parts:
        raise ValueError(f"must be a file name inside the log folder, got {name!r}")
    return name


FileName = Annotated[Name, AfterValidator(_inside_folder)]


class Files(BaseModel):
    """``[files]``: the tables' file names, inside the log folder."""

    model_config = STRICT
    steps: FileName
    observations: FileName
    truth: FileName | None = None
    landmarks: FileName | None = None


class Truth(BaseModel):
    """``[truth]``: which ground truth the tables hold."""

    model_config = STRICT
    position: Flag = False
    heading: Flag = False
    associations: Flag = False


def _spd(cov: np.ndarray) -> np.ndarray:
    if not np.allclose(cov, cov.T) or np.any(np.linalg.eigvalsh(cov) <= 0):
        raise ValueError("must be symmetric positive definite")
    return cov


class Start(BaseModel):
    """``[start]``: the prior on the first pose (robot centre)."""

    model_config = STRICT
    pose: FloatArray(3) | None = None
    cov: Annotated[FloatArray(3, 3), AfterValidator(_spd)] | None = None


class Manifest(BaseModel):
    """``manifest.toml`` (the schema in ``data/README.md``)."""

    model_config = STRICT
    format: Literal["slam-compare-log"]
    version: Integer
    name: Name
    length_unit: Name
    truth_point: Literal["centre", "sensor"] = "centre"
    min_likelihood: Positive | None = None
    counts: Counts
    files: Files
    truth: Truth = Truth()
    motion: MotionSpec
    sensor: RangeBearingSensor
    start: Start = Start()
    info: dict[str, Any] = {}

    @field_validator("version")
    @classmethod
    def _version(cls, version: int) -> int:
        if version != FORMAT_VERSION:
            raise ValueError(f"unsupported version {version}; this reader reads version "
                             f"{FORMAT_VERSION}")
        return version

    @model_validator(mode="after")
    def _motion_noise(self) -> Manifest:
        # A noise factor beyond 1e9 (of its unit) makes the control covariance overflow.
        for key, value in self.motion.to_dict().items():
            if isinstance(value, float) and abs(value) > MAGNITUDE_MAX:
                raise error_at(("motion", key), f"must be <= {MAGNITUDE_MAX:g}, got {value!r}")
        return self

    @model_validator(mode="after")
    def _landmark_count(self) -> Manifest:
        if self.counts.landmarks is not None and self.files.landmarks is None:
            raise error_at(("counts", "landmarks"), "given, but files.landmarks names no file")
        if self.files.landmarks is not None and self.counts.landmarks is None:
            raise error_at(("counts", "landmarks"), "required key is missing (files.landmarks "
                           "names a file)")
        return self


def _load_manifest(path: Path) -> Manifest:
    text = read_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column \d+\)", msg)
        line = int(m.group(1)) if m else None
        raise LogFormatError(path, f"invalid TOML: {msg}", line) from None
    return check(Manifest, data, path)


# The largest magnitude of a table value (range, coordinate, control, bearing before wrapping)
# in the log's unit: beyond it a value is a unit mix-up or garbage, not a measurement.
VALUE_MAX = MAGNITUDE_MAX


def _parse_table(path: Path, kinds: str) -> tuple[list[np.ndarray], list[int]]:
    """Rows of a table whose columns have the kinds in ``kinds``: 'i' integer, 't' finite float
    (a timestamp), 'f' finite float with |v| <= VALUE_MAX, 'n' the same or nan, 'r' a range in
    [0, VALUE_MAX]. Returns one array per column and the line numbers."""
    columns: list[list[Any]] = [[] for _ in kinds]
    numbers: list[int] = []
    n = len(kinds)
    for line_no, line in read_lines(path):
        if line.startswith("#"):
            continue
        tokens = line.split()
        if len(tokens) != n:
            raise field_count_error(path, n, len(tokens), line_no)
        for col, kind, tok in zip(columns, kinds, tokens, strict=True):
            if kind == "i":
                try:
                    col.append(int(tok))
                except ValueError:
                    raise LogFormatError(path, f"not an integer: {tok!r}", line_no) from None
                continue
            try:
                v = float(tok)
            except ValueError:
                raise LogFormatError(path, f"not a number: {tok!r}", line_no) from None
            if math.isinf(v) or (math.isnan(v) and kind != "n"):
                allowed = "finite or nan" if kind == "n" else "finite"
                raise LogFormatError(path, f"value must be {allowed}, got {tok!r}", line_no)
            if kind == "r" and not 0 <= v <= VALUE_MAX:
                raise LogFormatError(path, f"range must be in [0, {VALUE_MAX:g}], got {tok!r}",
                                     line_no)
            if kind in "fn" and abs(v) > VALUE_MAX:
                raise LogFormatError(path, f"|value| must be <= {VALUE_MAX:g}, got {tok!r}",
                                     line_no)
            col.append(v)
        numbers.append(line_no)
    arrays = [np.array(c, dtype=np.int64 if k == "i" else float) for c, k in zip(columns, kinds,
                                                                               strict=True)]
    return arrays, numbers


def _check_step_rows(path: Path, steps: np.ndarray, lines: list[int], T: int) -> None:
    """A per-step table: exactly steps 0..T-1, in order."""
    for i, (s, line_no) in enumerate(zip(steps.tolist(), lines, strict=True)):
        if not 0 <= s < T:
            raise LogFormatError(path, f"unknown step index {s}: the log has steps 0..{T - 1}",
                                 line_no)
        if s != i:
            raise LogFormatError(path, f"expected step {i} (one row per step, in order), "
                                 f"got {s}", line_no)
    if len(steps) != T:
        raise LogFormatError(path, f"{len(steps)} rows, but the manifest's counts.steps is {T}")


def _wrap_outside(angles: np.ndarray) -> np.ndarray:
    """Wrap only angles outside [-pi, pi): wrapped values stay bit-identical."""
    out = angles.copy()
    bad = ~((out >= -math.pi) & (out < math.pi)) & np.isfinite(out)
    out[bad] = (out[bad] + math.pi) % (2.0 * math.pi) - math.pi
    return out


def _file(folder: Path, name: str | None) -> Path | None:
    return None if name is None else folder / name


def read_native(folder: str | Path) -> Log:
    """Read a native log folder (see ``data/README.md``)."""
    folder = Path(folder)
    m = _load_manifest(folder / MANIFEST)
    T, N = m.counts.steps, m.counts.observations
    has_xy, has_heading = m.truth.position, m.truth.heading
    has_assoc = m.truth.associations
    motion, sensor = m.motion, m.sensor
    start_pose, start_cov = m.start.pose, m.start.cov

    # steps
    steps_path = folder / m.files.steps
    k = motion.control_dim
    cols, lines = _parse_table(steps_path, "it" + "f" * k)
    if not lines:
        raise LogFormatError(steps_path, "an empty log: no steps")
    _check_step_rows(steps_path, cols[0], lines, T)
    timestamps = cols[1]
    controls = np.stack(cols[2:], axis=1) if k else np.zeros((T, 0))

    # landmarks (before observations: truth ids are checked against them)
    landmarks = landmark_ids = None
    lm_path = _file(folder, m.files.landmarks)
    if lm_path is not None:
        L = m.counts.landmarks
        (ids, lx, ly), lm_lines = _parse_table(lm_path, "iff")
        if len(ids) != L:
            raise LogFormatError(lm_path, f"{len(ids)} landmarks, but the manifest's "
                                 f"counts.landmarks is {L}")
        seen: set[int] = set()
        for i, line_no in zip(ids.tolist(), lm_lines, strict=True):
            if i < 0:
                raise LogFormatError(lm_path, f"landmark id must be >= 0, got {i}", line_no)
            if i in seen:
                raise LogFormatError(lm_path, f"duplicate landmark id {i}", line_no)
            seen.add(i)
        landmarks, landmark_ids = np.stack([lx, ly], axis=1).reshape(-1, 2), ids

    # observations
    obs_path = folder / m.files.observations
    cols, obs_lines = _parse_table(obs_path, "irf" + ("i" if has_assoc else ""))
    obs_step = cols[0]
    for i in range(len(obs_step)):
        s = int(obs_step[i])
        if not 0 <= s < T:
            raise LogFormatError(obs_path, f"unknown step index {s}: the log has steps "
                                 f"0..{T - 1}", obs_lines[i])
        if i and s < obs_step[i - 1]:
            raise LogFormatError(obs_path, f"step {s} after step {obs_step[i - 1]}: rows must be "
                                 "grouped by step in order", obs_lines[i])
    if len(obs_step) != N:
        raise LogFormatError(obs_path, f"{len(obs_step)} observations, but the manifest's "
                             f"counts.observations is {N}")
    obs_z = np.stack([cols[1], _wrap_outside(cols[2])], axis=1).reshape(-1, 2)
    obs_start = np.concatenate([[0], np.cumsum(np.bincount(obs_step, minlength=T))]).astype(
        np.int64)
    truth_ids = None
    if has_assoc:
        truth_ids = cols[3]
        known = None if landmark_ids is None else set(landmark_ids.tolist())
        for t, line_no in zip(truth_ids.tolist(), obs_lines, strict=True):
            if t < UNKNOWN or (t >= 0 and known is not None and t not in known):
                raise LogFormatError(obs_path, f"truth id {t} is no landmark id, {CLUTTER} "
                                     f"(clutter) or {UNKNOWN} (unknown)", line_no)

    # ground truth
    truth_xy = truth_heading = None
    truth_path = _file(folder, m.files.truth)
    if truth_path is None and (has_xy or has_heading):
        raise ConfigError(folder / MANIFEST, "files.truth", "required key is missing (truth."
                          f"{'position' if has_xy else 'heading'} is true)")
    if truth_path is not None:
        (ts, tx, ty, tth), t_lines = _parse_table(truth_path, "innn")
        _check_step_rows(truth_path, ts, t_lines, T)
        for flag, key, arrays in ((has_xy, "position", (tx, ty)), (has_heading, "heading", (tth,))):
            if not flag and any(np.any(np.isfinite(a)) for a in arrays):
                bad = int(np.flatnonzero(np.any([np.isfinite(a) for a in arrays], axis=0))[0])
                raise LogFormatError(truth_path, f"truth.{key} is false in the manifest, so "
                                     "this column must be nan", t_lines[bad])
        if has_xy:
            truth_xy = np.stack([tx, ty], axis=1)
        if has_heading:
            truth_heading = _wrap_outside(tth)

    info = {**m.info, "format": "native", "path": str(folder)}
    try:
        return Log(name=m.name, length_unit=m.length_unit, timestamps=timestamps, controls=controls,
                   obs_start=obs_start, obs_z=obs_z, motion=motion, sensor=sensor,
                   start_pose=start_pose, start_cov=start_cov, truth_xy=truth_xy,
                   truth_heading=truth_heading, truth_point=m.truth_point, landmarks=landmarks,
                   landmark_ids=landmark_ids, truth_ids=truth_ids, min_likelihood=m.min_likelihood,
                   info=info)
    except ValueError as exc:  # the tables passed their own checks, so this is a bug or a gap
        raise LogFormatError(folder, str(exc)) from None
