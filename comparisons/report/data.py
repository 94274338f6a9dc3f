"""What a report is built from (:class:`ReportContext`), and saving / loading it beside the results
so that ``slam-compare report DIR`` rebuilds the report without running any estimator.

Saved files in the results folder:

* ``report_data.npz`` (compressed, no pickles): the log's arrays (``log/<field>``) and, per
  estimator i, the trace's arrays (``est<i>/<field>``, ``est<i>/extras/<key>``,
  ``est<i>/final/<field>``). Per-step maps and particle samples are not stored as such: the report
  needs them only for the step-through view, which is stored already reduced (see below).
* ``report_data.json``: everything else -- the log's constants and models, the estimator names and
  scalar results, the metrics, the effective configuration, the filterpy validation summary, the
  software versions of the run, and the step-through view's data (:mod:`.stepview`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import zipfile
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from estimators import FinalEstimate
from estimators.models import RangeBearingSensor, motion_model_from_dict

from ..errors import InputError
from ..logs.log import Log
from ..results import atomic_write_text, to_jsonable
from ..trace import Trace
from .stepview import step_view_data

DATA_JSON = "report_data.json"
DATA_NPZ = "report_data.npz"
FORMAT = "slam-compare-report-data"
FORMAT_VERSION = 1
VERSION_PACKAGES = ("numpy", "scipy", "matplotlib", "filterpy", "gtsam", "slam-compare")

_LOG_ARRAYS = ("timestamps", "controls", "obs_start", "obs_z")
_LOG_OPTIONAL = ("start_pose", "start_cov", "truth_xy", "truth_heading", "landmarks",
                 "landmark_ids", "truth_ids")
_TRACE_ARRAYS = ("poses", "pose_covs", "associations", "is_new", "nis", "step_seconds")
_FINAL_ARRAYS = ("trajectory", "landmark_ids", "landmarks", "landmark_covs", "associations")


@dataclasses.dataclass
class ReportContext:
    """Everything :func:`build_report` draws and writes.

    log: the log that was run; traces: name -> Trace, in the order to show them.
    metrics: the content of metrics.json (per estimator under "estimators"; a plain
        name -> metrics dict is accepted too).
    config: the effective configuration of the run (shown verbatim; the keys "scenario", "seed"
        and "estimators" are shown in the summary when present).
    validation: the landmark-EKF validation summary against filterpy (None: not run).
    versions: software versions of the run (None: the ones installed now).
    step_view: the step-through view's data (None: computed from the traces).
    """

    log: Log
    traces: dict[str, Trace]
    metrics: dict[str, Any]
    config: dict[str, Any]
    validation: dict[str, Any] | None = None
    versions: dict[str, str] | None = None
    step_view: dict[str, Any] | None = None


def software_versions() -> dict[str, str]:
    """Versions of python and of the packages the results depend on ("not installed" if absent)."""
    out = {"python": platform.python_version()}
    for pkg in VERSION_PACKAGES:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def save_run_data(out_dir: str | Path, log: Log, traces: Mapping[str, Trace],
                  metrics: Mapping[str, Any], config: Mapping[str, Any], *,
                  validation: Mapping[str, Any] | None = None) -> ReportContext:
    """Save what the report needs into ``out_dir`` (report_data.npz + report_data.json) and return
    the :class:`ReportContext` as saved (pass it to :func:`build_report`).

    Record the traces with ``record_maps=True`` for the step-through view to show maps and
    particles; without, it shows the poses only.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    traces = dict(traces)
    context = ReportContext(
        log=log, traces=traces, metrics=to_jsonable(dict(metrics)),
        config=to_jsonable(dict(config)),
        validation=None if validation is None else to_jsonable(dict(validation)),
        versions=software_versions(), step_view=step_view_data(log, traces))

    arrays: dict[str, np.ndarray] = {}
    for f in _LOG_ARRAYS + _LOG_OPTIONAL:
        v = getattr(log, f)
        if v is not None:
            arrays[f"log/{f}"] = np.asarray(v)
    estimators = []
    for i, (name, trace) in enumerate(traces.items()):
        p = f"est{i}"
        for f in _TRACE_ARRAYS:
            arrays[f"{p}/{f}"] = np.asarray(getattr(trace, f))
        for key, v in trace.extras.items():
            arrays[f"{p}/extras/{key}"] = np.asarray(v)
        for f in _FINAL_ARRAYS:
            arrays[f"{p}/final/{f}"] = np.asarray(getattr(trace.final, f))
        if trace.final.trajectory_cov is not None:
            arrays[f"{p}/final/trajectory_cov"] = np.asarray(trace.final.trajectory_cov)
        estimators.append({
            "name": name, "estimator": trace.estimator, "oracle": bool(trace.oracle),
            "finish_seconds": float(trace.finish_seconds), "extras": list(trace.extras),
            "steps_timed": trace.steps_timed,
            "status": trace.final.status, "final_info": to_jsonable(trace.final.info),
            "info": to_jsonable(trace.info),
            "has_trajectory_cov": trace.final.trajectory_cov is not None,
        })
    doc = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "log": {
            "name": log.name, "length_unit": log.length_unit, "truth_point": log.truth_point,
            "min_likelihood": log.min_likelihood, "motion": log.motion.to_dict(),
            "sensor": log.sensor.to_dict(), "info": to_jsonable(log.info),
        },
        "estimators": estimators,
        "metrics": context.metrics,
        "config": context.config,
        "validation": context.validation,
        "versions": context.versions,
        "step_view": context.step_view,
    }
    np.savez_compressed(out / DATA_NPZ, **arrays)
    # Written last: its presence means the pair is complete.
    atomic_write_text(out / DATA_JSON, json.dumps(doc, separators=(",", ":")))
    return context


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def load_run_data(out_dir: str | Path) -> ReportContext:
    """The :class:`ReportContext` saved by :func:`save_run_data` in ``out_dir``.

    Raises InputError (one line) when the folder, or its saved data, is missing or corrupt.
    """
    out = Path(out_dir)
    if not out.exists():
        raise InputError(f"{out}: no such results folder")
    if not out.is_dir():
        raise InputError(f"{out}: not a results folder (not a directory)")
    json_path, npz_path = out / DATA_JSON, out / DATA_NPZ
    for p in (json_path, npz_path):
        if not p.is_file():
            raise InputError(f"{out}: no saved report data ({p.name} missing); a run saves "
                             f"it unless told --no-report: `slam-compare run --out {out}`")
    try:
        doc = json.loads(json_path.read_text(encoding="utf-8"))
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ValueError("not slam-compare report data")
        if doc.get("version") != FORMAT_VERSION:
            raise ValueError(f"unsupported report data version {doc.get('version')!r}")
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"{json_path}: corrupt report data: {_first_line(exc)}") from exc
    try:
        with np.load(npz_path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        log = _log_from(doc["log"], arrays)
        traces = {e["name"]: _trace_from(i, e, arrays) for i, e in enumerate(doc["estimators"])}
    except (OSError, ValueError, KeyError, TypeError, IndexError, zipfile.BadZipFile) as exc:
        raise InputError(f"{out}: corrupt report data: {_first_line(exc)}") from exc
    return ReportContext(log=log, traces=traces, metrics=doc.get("metrics") or {},
                         config=doc.get("config") or {}, validation=doc.get("validation"),
                         versions=doc.get("versions"), step_view=doc.get("step_view"))


def _log_from(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> Log:
    opt = {f: arrays.get(f"log/{f}") for f in _LOG_OPTIONAL}
    min_lik = meta.get("min_likelihood")
    return Log(
        name=meta["name"], length_unit=meta["length_unit"],
        **{f: arrays[f"log/{f}"] for f in _LOG_ARRAYS},
        motion=motion_model_from_dict(meta["motion"]),
        sensor=RangeBearingSensor(**meta["sensor"]),
        truth_point=meta["truth_point"],
        min_likelihood=None if min_lik is None or not math.isfinite(min_lik) else min_lik,
        info=meta.get("info") or {}, **opt)


def _trace_from(i: int, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> Trace:
    p = f"est{i}"
    final = FinalEstimate(
        **{f: arrays[f"{p}/final/{f}"] for f in _FINAL_ARRAYS},
        trajectory_cov=arrays[f"{p}/final/trajectory_cov"] if meta["has_trajectory_cov"] else None,
        status=meta["status"], info=meta.get("final_info") or {})
    return Trace(
        estimator=meta["estimator"], oracle=bool(meta["oracle"]),
        **{f: arrays[f"{p}/{f}"] for f in _TRACE_ARRAYS},
        extras={k: arrays[f"{p}/extras/{k}"] for k in meta["extras"]},
        final=final, finish_seconds=float(meta["finish_seconds"]),
        maps=None, samples=None, info=meta.get("info") or {},
        steps_timed=meta.get("steps_timed"))
