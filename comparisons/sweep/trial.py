"""Running one trial: build its log from its parameters and seed, run one estimator, score it.

:func:`run_trial` is what every worker executes (a local process or a Dask worker). It depends
only on the trial's parameters (and the files they name), never on global state, and it never
raises: an exception becomes a record with status "failed" and the error message.
"""

from __future__ import annotations

import math
import os
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from comparisons.config import RunConfig, parse_config
from comparisons.harness import LogSpec, build_log, compare
from comparisons.perturb import PERTURB_KEYS, changes_the_log

# Metrics that measure the machine, not the estimate: they differ between runs of one trial.
TIMING_KEYS = ("runtime_s", "ms_per_step", "finish_s")


def job_of(trial: Any, cwd: str | Path | None = None) -> dict[str, Any]:
    """What a worker needs to run ``trial`` (a :class:`Trial`): plain data, picklable.

    ``cwd`` is the folder relative log paths are read from (the sweep's working directory, so
    that a Dask worker started elsewhere reads the same files)."""
    return {"trial_id": trial.trial_id, "params": trial.params, "label": trial.label,
            "line": trial.line, "diverged_ate": trial.diverged_ate,
            "scenario_file": trial.scenario_file,
            "cwd": str(Path(cwd or os.getcwd()).resolve())}


def _resolve(path: str, cwd: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() else Path(cwd) / p


def log_spec(params: dict[str, Any], cwd: str, run_config: RunConfig,
             scenario_file: str | None = None) -> LogSpec:
    """The trial's log source: its log table, grid cell and seed (a scenario log is simulated
    with scenario_seed = seed), and the perturbation of the run config and the cell.
    ``scenario_file``: where the scenario was found when the sweep was loaded."""
    spec, cell, seed = params["log"], params["grid"], int(params["seed"])
    perturb = {**run_config.perturb, **{k: cell[k] for k in PERTURB_KEYS if k in cell}}
    if "scenario" in spec:
        name = scenario_file or spec["scenario"]
        if name.endswith(".toml") or "/" in name:
            name = str(_resolve(name, cwd))
        changes = {k: v for k, v in cell.items() if k not in PERTURB_KEYS}
        return LogSpec(scenario=name, scenario_seed=seed, scenario_changes=changes,
                       perturb=perturb)
    return LogSpec(path=str(_resolve(spec["path"], cwd)), format=spec.get("format"),
                   robot=int(spec.get("robot", 1)), perturb=perturb)


def varies_with_seed(spec: LogSpec) -> bool:
    """Whether the trial's log changes with its seed: a simulated log (scenario_seed = seed)
    or injected noise, missed detections or clutter (drawn from the seed's stream)."""
    return spec.scenario is not None or changes_the_log(spec.perturb or {})


def _finite(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    if isinstance(v, np.ndarray):
        return _finite(v.tolist())
    if isinstance(v, np.bool_ | bool):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    return v


def extras_summary(extras: dict[str, np.ndarray]) -> dict[str, float | None]:
    """Mean over the observations of every per-observation extra (e.g. FastSLAM's ``choices``,
    the number of distinct associations among the particles): ``<name>_mean``."""
    out: dict[str, float | None] = {}
    for key, values in sorted(extras.items()):
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        out[f"{key}_mean"] = float(v.mean()) if len(v) else None
    return out


def consistency_series(log: Any, trace: Any) -> dict[str, Any] | None:
    """The trial's per-step pose NEES (null where the covariance is not positive definite) and
    which steps have a true pose, for the sweep's Monte Carlo NEES test over its seeds; None
    for a log without true poses."""
    from comparisons.metrics.evaluate import has_true_poses, nees_series

    if not has_true_poses(log):
        return None
    nees, scored = nees_series(log, trace.poses, trace.pose_covs)
    return {"nees": [float(v) if math.isfinite(v) else None for v in nees],
            "nees_scored": [bool(b) for b in scored]}


def run_trial(job: dict[str, Any]) -> dict[str, Any]:
    """Run one trial (a :func:`job_of` dict); the results.jsonl record. Never raises."""
    t0 = time.perf_counter()
    params = job["params"]
    record: dict[str, Any] = {
        "trial_id": job["trial_id"], "status": "ok", "error": None, "label": job["label"],
        "line": job["line"], "estimator": params["estimator"], "particles": params.get("particles"),
        "seed": params["seed"], "grid": params["grid"], "diverged_ate": job["diverged_ate"],
        "params": params, "log": None, "metrics": None, "extras": None, "series": None,
    }
    try:
        cfg = parse_config(params.get("config", {}), "<sweep>")
        spec = log_spec(params, job["cwd"], cfg, job.get("scenario_file"))
        log = build_log(spec, int(params["seed"]))
        info = {} if spec.scenario is None else {"scenario_seed": spec.scenario_seed}
        record["log"] = {"name": log.name, "steps": log.num_steps,
                         "observations": log.num_observations, "length_unit": log.length_unit,
                         "varies_with_seed": varies_with_seed(spec),
                         "has_truth_associations": log.truth_ids is not None,
                         "has_truth_positions": log.truth_xy is not None, **info}
        name = params["estimator"]
        # One run per trial: the sweep's seeds are its repetitions (scenario and estimator seed),
        # and a sweep compares a calibration by a line of its own ([sweep.variants]), not by
        # an uncalibrated twin run inside each trial.
        result = compare(log, [name], cfg, int(params["seed"]), oracle=bool(params.get("oracle")),
                         progress=False, seeds=1, uncalibrated=False,
                         particles=params.get("particles"))
        record["metrics"] = _finite(result.metrics[name])
        if name in result.failures:
            record["status"] = "failed"
            record["error"] = result.failures[name]
        record["extras"] = extras_summary(result.traces[name].extras)
        record["series"] = consistency_series(log, result.traces[name])
    except Exception as exc:  # a failing trial is a result, not the end of the sweep
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
    record["wall_s"] = time.perf_counter() - t0
    record["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return _finite(record)


def _untimed(metrics: dict[str, Any]) -> dict[str, Any]:
    """A metrics dict without the timing keys (and their intervals), also in its per-seed runs."""
    out = {k: v for k, v in metrics.items()
           if k not in TIMING_KEYS and k.removesuffix("_ci95") not in TIMING_KEYS}
    if isinstance(out.get("per_seed"), list):
        out["per_seed"] = [_untimed(r) for r in out["per_seed"]]
    return out


def comparable(record: dict[str, Any]) -> dict[str, Any]:
    """The part of a record that must not depend on where or how fast the trial ran."""
    metrics = record.get("metrics")
    if metrics is not None:
        metrics = _untimed(metrics)
    return {"trial_id": record["trial_id"], "status": record["status"],
            "error": record.get("error"), "metrics": metrics, "extras": record.get("extras"),
            "log": record.get("log")}
