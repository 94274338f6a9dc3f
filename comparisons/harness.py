"""The pipeline from inputs to traces and metrics: the one path every command takes.

    LogSpec --build_log--> Log --build_params (per estimator)--> run_estimator --> Trace
                                                                           --evaluate--> metrics

``slam-compare run``, every sweep trial, ``bench`` and ``validate-ekf`` build their logs with
:func:`build_log` and their estimators' parameters with :func:`comparisons.config.build_params`;
:func:`compare` runs the estimators of one comparison. Each estimator gets its own random
generator derived from (seed, estimator name), so adding an estimator never changes another's
numbers; the perturbation has its own stream (seed, "perturb").

Repeated runs: an estimator that draws random numbers (``estimators.is_stochastic``, a flag of
its registry entry) runs ``seeds`` times (default DEFAULT_SEEDS) on the same log, with the
estimator seeds seed, seed + 1, ..., seed + seeds - 1 (run r draws from the stream
(seed + r, name), so run 0 is the single run of that seed); a deterministic one runs once. Its
metrics are the means over the runs with 95 % t-intervals and the runs' own metrics
(``comparisons.metrics.aggregate.aggregate_runs``).

Uncalibrated twins: an estimator whose parameters estimate a calibration (a non-empty
``calibrate``, the common field of every parameter type) also runs without it, ``calibrate`` and
``calibration_sigmas`` emptied and everything else equal, with the same estimator seeds, so that
one comparison answers what the calibration changed. The twin's metrics, aggregated the same way,
are the estimator's ``metrics[name]["uncalibrated"]`` (``UNCALIBRATED``), its traces
``Comparison.uncalibrated[name]``. ``compare(..., uncalibrated=False)`` (``slam-compare run
--no-uncalibrated``) leaves them out. The rule reads ``calibrate`` only; the estimator types
that estimate no calibration (dead reckoning, FastSLAM) refuse a non-empty one.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimators import ESTIMATORS, EstimatorParams, is_stochastic, nis_includes_pose, params_class

from .config import RunConfig, build_params
from .errors import ConfigError
from .logs.log import Log
from .metrics.aggregate import PER_SEED, UNCALIBRATED, aggregate_runs
from .metrics.evaluate import evaluate
from .resources import check_memory
from .runner import run_estimator
from .simulator.scenario import DEFAULT_SCENARIO
from .trace import IN_THE_METRICS, Trace, failure_status

DEFAULT_ESTIMATORS = ("deadreckoning", "fastslam", "ekf", "gtsam")
# Runs of a stochastic estimator per comparison unless told otherwise.
DEFAULT_SEEDS = 5
# A sweep grid key that changes a field of the scenario: "scenario.<field>".
SCENARIO_PREFIX = "scenario."


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """A generator for one named stream of a seeded run, the same on every machine and worker."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(stream.encode())]))


def available_estimators(names: tuple[str, ...] = DEFAULT_ESTIMATORS) -> list[str]:
    return [n for n in names if n in ESTIMATORS]


def parse_estimators(text: str | None, option: str = "--estimators") -> list[str]:
    """Comma-separated registry names (``DEFAULT_ESTIMATORS`` for None), checked; a
    ConfigError names ``option``."""
    if text is None:
        return available_estimators()
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if n not in ESTIMATORS:
            raise ConfigError(option, n, f"unknown estimator; known: {', '.join(ESTIMATORS)}")
    if not names:
        raise ConfigError(option, "<empty>", "name at least one estimator")
    return names


@dataclass(frozen=True)
class LogSpec:
    """Where a comparison's log comes from: a log folder (``path``, with an optional ``format``
    and MRCLAM ``robot``) or a simulated scenario (``scenario``, a shipped name or a TOML file,
    simulated with ``scenario_seed``; ``scenario_changes`` are sweep-grid changes of its fields),
    then ``perturb`` (``comparisons.perturb.PerturbSettings`` fields)."""

    path: str | None = None
    format: str | None = None
    robot: int = 1
    scenario: str | None = None
    scenario_seed: int = 1
    scenario_changes: dict[str, Any] = field(default_factory=dict)
    perturb: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.path is not None and self.scenario is not None:
            raise ConfigError("<log>", "log", "give a log folder or a scenario, not both")


@functools.lru_cache(maxsize=4)
def _read_cached(path: str, fmt: str | None, robot: int) -> Log:
    # Logs are frozen and never modified in place, so one read serves every trial of a worker.
    from .logs import read_log

    return read_log(path, format=fmt, robot=robot)


def _scenario_with(scenario: Any, changes: dict[str, Any]) -> Any:
    """The scenario with a sweep grid cell's scenario parameters applied: ``landmark_spacing``
    and ``landmark_count`` change the random layout, ``scenario.<field>`` any numeric field."""
    fields: dict[str, Any] = {}
    layout: dict[str, Any] = {}
    for key, value in changes.items():
        if key == "landmark_spacing":
            layout["min_spacing"] = float(value)
        elif key == "landmark_count":
            layout["count"] = int(value)
        elif key.startswith(SCENARIO_PREFIX):
            name = key[len(SCENARIO_PREFIX):]
            current = getattr(scenario, name)
            fields[name] = type(current)(value) if current is not None else value
    if layout:
        if scenario.layout is None:
            raise ValueError(f"scenario {scenario.name!r} has no random layout to change "
                             f"({', '.join(layout)})")
        fields["layout"] = dataclasses.replace(scenario.layout, **layout)
    return dataclasses.replace(scenario, **fields) if fields else scenario


def build_log(spec: LogSpec, seed: int) -> Log:
    """The log of a comparison: read (cached per worker) or simulated, then perturbed with the
    stream (seed, "perturb")."""
    if spec.path is not None:
        log = _read_cached(str(spec.path), spec.format, int(spec.robot))
    else:
        from .simulator import load_scenario, simulate_seeded

        scenario = _scenario_with(load_scenario(spec.scenario or DEFAULT_SCENARIO),
                                  spec.scenario_changes)
        log = simulate_seeded(scenario, spec.scenario_seed)
    if spec.perturb:
        from .perturb import perturb

        log = perturb(log, stream_rng(seed, "perturb"), **spec.perturb)
    return log


def estimator_seeds(name: str, seed: int, seeds: int | None = None) -> list[int]:
    """The estimator seeds of a comparison: seed, seed + 1, ..., seed + seeds - 1 for a
    stochastic estimator (``seeds`` default DEFAULT_SEEDS), [seed] for a deterministic one."""
    runs = DEFAULT_SEEDS if seeds is None else int(seeds)
    if runs < 1:
        raise ConfigError("--seeds", str(seeds), "must be at least 1")
    return [seed + r for r in range(runs)] if is_stochastic(name) else [seed]


@dataclass
class Comparison:
    """One comparison: the log, each estimator's parameters, trace and metrics (by name, in the
    order they ran).

    traces: the first run of each estimator (estimator seed ``seed``), the one the report draws.
    runs: every run's trace, in seed order (one for a deterministic estimator).
    metrics: per estimator the mean over its runs, ``<key>_ci95`` and ``per_seed``, and for an
        estimator that calibrates, ``uncalibrated``: its twin's metrics in the same form (module
        docstring).
    seeds: the estimator seeds of each estimator's runs (its twin's too).
    uncalibrated: the twin's traces, in seed order, of each estimator that calibrates.
    """

    log: Log
    params: dict[str, EstimatorParams]
    traces: dict[str, Trace]
    metrics: dict[str, dict[str, Any]]
    config: RunConfig = field(default_factory=RunConfig)
    seed: int = 0
    runs: dict[str, list[Trace]] = field(default_factory=dict)
    seeds: dict[str, list[int]] = field(default_factory=dict)
    uncalibrated: dict[str, list[Trace]] = field(default_factory=dict)

    @property
    def failures(self) -> dict[str, str]:
        """The estimators that failed, with their status line."""
        return _failed(self.metrics)

    @property
    def uncalibrated_failures(self) -> dict[str, str]:
        """The estimators whose uncalibrated twin failed, with the twin's status line."""
        return _failed({n: m[UNCALIBRATED] for n, m in self.metrics.items()
                        if UNCALIBRATED in m})

    def table(self) -> Any:
        """The metrics as a pandas DataFrame, one row per estimator (index: its name)."""
        import pandas as pd

        return pd.DataFrame.from_dict(self.metrics, orient="index")

    def write(self, out: str | Path, *, report: bool = True,
              validation: dict | None = None, command: list[str] | None = None) -> Path:
        """Write ``metrics.json``, ``config.json``, the TUM trajectories and (``report``) the
        figures and ``report.html`` into ``out``; returns the folder."""
        from .run_output import write_run

        return write_run(Path(out), self, report=report, validation=validation,
                         command=command or [])


def _failed(metrics: dict[str, dict[str, Any]]) -> dict[str, str]:
    """The status lines of the metrics blocks whose run failed."""
    return {n: m["status"] for n, m in metrics.items()
            if str(m.get("status", "")).startswith("failed")}


def compare(log: Log | str | Path | LogSpec, estimators: list[str] | None = None,
            config: RunConfig | str | Path | dict | None = None, seed: int = 0, *,
            oracle: bool = False, record_maps: bool = False, progress: bool | None = None,
            seeds: int | None = None, uncalibrated: bool = True, **params: Any) -> Comparison:
    """Run each estimator on one log and evaluate it: the public entry point.

    log: a :class:`Log`, a log folder, a shipped scenario's name, or a :class:`LogSpec`.
    estimators: registry names (default: all). config: a :class:`RunConfig`, a TOML file, or its
    plain dict form. seeds: runs of each stochastic estimator (default DEFAULT_SEEDS; the
    module docstring). params: command-line style overrides of estimator fields (for example
    ``particles=100``; a field applies to the estimators whose parameter type has it).
    record_maps: keep the maps and particles of each estimator's first run (for the report).
    uncalibrated: also run each estimator that calibrates without its calibration (the module
    docstring, "Uncalibrated twins"); nothing changes for one that calibrates nothing.
    progress: on stderr, a bar per run (True), nothing (False), or a bar on a terminal and
    plain lines for a run longer than 10 s elsewhere (None; :mod:`comparisons.progress`).
    """
    cfg = _as_config(config)
    # A field no estimator has is a typo, not a setting for another estimator: refused (before
    # any work), where build_params would pass it over for every one.
    fields = {f for n in ESTIMATORS for f in params_class(n).model_fields}
    for key in params:
        if key not in fields:
            raise ConfigError("<parameters>", key, "no estimator has this parameter")
    if not isinstance(log, Log):
        log = build_log(_as_spec(log, cfg), seed)
    names = list(estimators) if estimators is not None else available_estimators()
    for n in names:
        if n not in ESTIMATORS:
            raise ConfigError("estimators", n, f"unknown estimator; known: {', '.join(ESTIMATORS)}")
    if oracle and log.truth_ids is None:
        raise ConfigError("--oracle", "oracle", f"log {log.name!r} has no ground-truth associations")
    built = {name: build_params(log, cfg, name, **params) for name in names}
    check_memory(log, built)
    plan = {name: estimator_seeds(name, seed, seeds) for name in names}
    gate = cfg.metrics.get("map_gate")
    traces: dict[str, Trace] = {}
    runs: dict[str, list[Trace]] = {}
    metrics: dict[str, dict[str, Any]] = {}
    twins: dict[str, list[Trace]] = {}
    for name in names:
        runs[name], metrics[name] = _repeated_runs(
            log, name, built[name], plan[name], name, oracle=oracle, record_maps=record_maps,
            progress=progress, gate=gate)
        traces[name] = runs[name][0]
        twin = uncalibrated_params(built[name]) if uncalibrated else None
        if twin is not None:
            # The same estimator seeds, hence the same random streams: the twin differs from
            # its estimator in the calibration alone.
            twins[name], metrics[name][UNCALIBRATED] = _repeated_runs(
                log, name, twin, plan[name], f"{name} uncal.", oracle=oracle,
                record_maps=False, progress=progress, gate=gate)
    return Comparison(log, built, traces, metrics, cfg, seed, runs, plan, twins)


def uncalibrated_params(params: EstimatorParams) -> EstimatorParams | None:
    """The parameters of an estimator's uncalibrated twin: ``params`` with ``calibrate`` and
    ``calibration_sigmas`` empty and every other field as it is; None when ``params``
    calibrates nothing (the module docstring, "Uncalibrated twins")."""
    if not params.calibrate:
        return None
    return params.replace(calibrate=[], calibration_sigmas={})


def _repeated_runs(log: Log, name: str, params: EstimatorParams, seeds: list[int], label: str, *,
                   oracle: bool, record_maps: bool, progress: bool | None, gate: float | None
                   ) -> tuple[list[Trace], dict[str, Any]]:
    """Estimator ``name`` with ``params`` once per estimator seed (the stream (seed, name)):
    the traces in seed order and the metrics aggregated over them with ``per_seed``.
    record_maps applies to the first run; label names the runs' progress. progress: a bar per
    run (True), none (False), or a bar on a terminal and plain lines for a long run elsewhere
    (None; :mod:`comparisons.progress`)."""
    from .progress import RunProgress

    traces: list[Trace] = []
    per_seed = []
    for r, s in enumerate(seeds):
        bar = None
        if progress is not False:
            text = label if len(seeds) == 1 else f"{label} {r + 1}/{len(seeds)}"
            bar = RunProgress(text, log.num_steps, tty=progress)
        trace: Trace | None = None
        try:
            trace = run_estimator(log, name, params, stream_rng(s, name), oracle=oracle,
                                  record_maps=record_maps and r == 0,
                                  on_step=(lambda _k, b=bar: b.step()) if bar else None,
                                  on_finish=bar.finishing if bar else None)
        finally:
            if bar is not None:
                bar.close("interrupted" if trace is None else trace.final.status)
        traces.append(trace)
        per_seed.append(score(log, trace, gate, nis_includes_pose=nis_includes_pose(name)))
    metrics = aggregate_runs(per_seed)
    metrics[PER_SEED] = [{"seed": s, **m} for s, m in zip(seeds, per_seed, strict=True)]
    return traces, metrics


def score(log: Log, trace: Trace, gate: float | None = None, *,
          nis_includes_pose: bool = True) -> dict[str, Any]:
    """The metrics of one trace; a failed estimator gets its status and its timings only
    (:attr:`Trace.timings`: its cost per step, no run or finish time), and a metric that cannot
    be computed marks the run failed instead of ending the comparison.
    nis_includes_pose: see :func:`comparisons.metrics.evaluate.evaluate`."""
    timings = trace.timings
    if trace.failed:
        return {"status": trace.final.status, **timings}
    try:
        return evaluate(log, trace, gate=gate, nis_includes_pose=nis_includes_pose)
    except Exception as exc:  # a metric's bug must not cost the other estimators' results
        return {"status": failure_status(IN_THE_METRICS, exc), **timings}


def _as_config(config: RunConfig | str | Path | dict | None) -> RunConfig:
    from .config import load_config, parse_config

    if config is None or isinstance(config, RunConfig):
        return config or RunConfig()
    if isinstance(config, dict):
        return parse_config(config, "<config>")
    return load_config(config)


def _as_spec(source: str | Path | LogSpec, cfg: RunConfig) -> LogSpec:
    if isinstance(source, LogSpec):
        return source
    path = Path(source)
    if os.path.lexists(path):  # a dangling link too: read_log reports it as such
        return LogSpec(path=str(path), perturb=dict(cfg.perturb))
    return LogSpec(scenario=str(source), perturb=dict(cfg.perturb))


def validate_landmark_ekf(log: Log, particles: int = 25, seed: int = 1) -> Any:
    """FastSLAM over ``log`` with every landmark EKF update recorded, each replayed through
    filterpy (``fastslam.validate``): the validation ``validate-ekf`` and the report show."""
    from fastslam.validate import compare_updates

    params = build_params(log, RunConfig(), "fastslam", particles=particles, record_updates=True)
    trace = run_estimator(log, "fastslam", params, np.random.default_rng(seed))
    return compare_updates(trace.final.info["updates"], params.sensor.Q, params.sensor.offset)
