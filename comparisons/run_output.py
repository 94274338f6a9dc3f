"""The files of one comparison: ``metrics.json``, ``config.json``, TUM trajectories, the report.

The top of the pipeline: it reads a finished :class:`comparisons.harness.Comparison` and writes
it with the result writers (``comparisons/results.py``) and the report
(``comparisons/report/``). ``slam-compare run`` and ``Comparison.write`` both come here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .logs.log import Log
from .results import write_ground_truth, write_json, write_trajectories


def log_section(log: Log) -> dict[str, Any]:
    """The ``log`` section of metrics.json: the log's summary and its association ceiling."""
    from .metrics.difficulty import ceiling_summary

    return {**log.summary(), "association_ceiling": ceiling_summary(log)}


def run_config(result: Any, command: list[str], **source: Any) -> dict[str, Any]:
    """The effective configuration written as ``config.json``. ``uncalibrated``: the estimators
    that also ran without their calibration (``comparisons/harness.py``, "Uncalibrated twins")."""
    return {"command": command, "seed": result.seed,
            "estimator_seeds": dict(getattr(result, "seeds", {}) or {}),
            "uncalibrated": list(getattr(result, "uncalibrated", {}) or {}), **source,
            "config_file": None if result.config.source.startswith("<") else result.config.source,
            "config": result.config.to_dict(),
            "params": {n: p.to_dict() for n, p in result.params.items()}}


def write_run(out: Path, result: Any, *, report: bool = True, validation: dict | None = None,
              command: list[str] | None = None, **source: Any) -> Path:
    """Write ``result`` (a Comparison) into ``out``; ``source`` (log, scenario, scenario_seed,
    oracle) goes into ``config.json``. Returns ``out``."""
    log = result.log
    # A failed estimator is in metrics.json with its status; it has no trajectory to plot.
    traces = {n: t for n, t in result.traces.items() if n not in result.failures}
    for name, trace in traces.items():
        write_trajectories(out, log, name, trace.final.trajectory, trace.poses)
    write_ground_truth(out, log)
    config = run_config(result, command or [], **source)
    write_json(out / "config.json", config)
    metrics = {"length_unit": log.length_unit, "log": log_section(log),
               "estimators": result.metrics}
    write_json(out / "metrics.json", metrics)
    if report:
        from .report import write_report

        write_report(out, log, traces, metrics, config, validation=validation)
    return out
