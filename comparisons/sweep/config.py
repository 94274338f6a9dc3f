"""Sweep configuration: one TOML file, checked key by key, expanded into trials.

Schema (every key is checked; an unknown key or a bad value is a ConfigError naming it)::

    [sweep]
    name = "association_robustness"   # required; a results folder holds one sweep name
    seeds = 3                         # n (seeds 0 .. n-1) or an explicit list of ints
    estimators = ["deadreckoning", "fastslam", "ekf", "gtsam"]
    particles = [10, 25, 100]         # particle counts, each its own line (default: the count
                                      # each particle estimator's run configuration gives it)
    config = "run.toml"               # optional run configuration (comparisons/config.py),
                                      # relative to this file: noise constants, association...
    oracle = false                    # true: every estimator gets the true associations
    diverged_ate = 400.0              # a run with ATE above this (log unit) counts as diverged

    [sweep.grid]                      # the default grid of every log: lists of values
    clutter_rate = [0, 1, 2]

    [[sweep.logs]]                    # one table per log; at least one
    scenario = "arena"                # a shipped scenario name or a scenario .toml file ...
    # path = "../shared/data/lego_robot"   # ... or a log folder (relative to the cwd)
    # format = "lego"                 # path only: force the log format
    # robot = 1                       # path only: MRCLAM robot number
    label = "arena"                   # name in plots and tables (default: scenario / folder)
    config = "run.toml"               # this log's own run configuration (instead of the sweep's)
    diverged_ate = 400.0              # overrides [sweep] diverged_ate for this log
    estimators = ["ekf"]              # overrides [sweep] estimators for this log
    seeds = 5                         # overrides [sweep] seeds for this log
    [sweep.logs.grid]                 # replaces [sweep.grid] for this log
    landmark_spacing = [400, 300, 200]
    # or several grids, whose cells are united (one axis at a time, sharing one baseline):
    # grid = [{clutter_rate = [0, 1, 2]}, {noise_scale = [1, 2, 3]}]
    # a key missing from one of them takes its neutral value there (no clutter, detection
    # probability 1, noise scale 1; the scenario's own value of a scenario parameter)

Grid keys:
    clutter_rate, detection_probability, noise_scale
        perturbations (``comparisons.perturb.perturb``) applied to any log, simulated or real,
        after it is loaded: injected clutter per step, the chance each detection is kept, the
        factor on the measurement noise.
    landmark_spacing, landmark_count
        scenario logs only: the random layout's ``min_spacing`` and ``count`` (the scenario
        must have a ``[world.random]`` layout).
    "scenario.<field>"
        scenario logs only: any numeric field of ``comparisons.simulator.Scenario`` (for example
        ``"scenario.clutter_rate"`` for the simulator's own clutter instead of injected clutter).

A trial is one estimator (with one particle count, for FastSLAM) on one log in one grid cell
(of the full product of that log's grid lists, or of the union of those of its grids) with one
seed. Its ``trial_id`` is a hash of the
canonical JSON of exactly what determines its result (:func:`trial_params`), so it is stable
across runs, machines and edits that do not change the trial; a scenario log is simulated with
``scenario_seed`` = the trial seed, then perturbed with ``stream_rng(seed, "perturb")`` and run
with ``stream_rng(seed, estimator)`` (as ``slam-compare run --scenario S --scenario-seed s
--seed s`` does), so all estimators of one cell and seed see the very same log.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import numbers
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from comparisons.config import PERTURB_KEYS, RunConfig, load_config
from comparisons.errors import ConfigError
from comparisons.harness import DEFAULT_ESTIMATORS, SCENARIO_PREFIX
from estimators import params_class, uses_particles

SWEEP_KEYS = ("name", "seeds", "estimators", "particles", "config", "oracle", "diverged_ate",
              "grid", "logs")
LOG_KEYS = ("scenario", "path", "format", "robot", "label", "diverged_ate", "estimators", "seeds",
            "grid", "config")
SCENARIO_GRID_KEYS = ("landmark_spacing", "landmark_count")
DEFAULT_DIVERGED_ATE = None  # no threshold: the report then shows no divergence share


@dataclass(frozen=True)
class LogSpec:
    """One ``[[sweep.logs]]`` entry. Exactly one of ``scenario`` / ``path`` is set."""

    label: str
    scenario: str | None = None
    path: str | None = None
    scenario_file: str | None = None  # the scenario as loaded (a name or a resolved file)
    format: str | None = None
    robot: int = 1
    diverged_ate: float | None = None
    estimators: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0,)
    cells: tuple[dict[str, Any], ...] = ({},)
    grid: Any = field(default_factory=dict)  # as written (a table or a list of tables)
    run_config: RunConfig | None = None  # this log's own run configuration, else the sweep's

    def identity(self) -> dict[str, Any]:
        """What of the log determines a trial's result (labels and thresholds do not)."""
        if self.scenario is not None:
            return {"scenario": self.scenario}
        out: dict[str, Any] = {"path": self.path}
        if self.format is not None:
            out["format"] = self.format
        if self.robot != 1:
            out["robot"] = self.robot
        return out


@dataclass(frozen=True)
class Trial:
    """One trial: ``params`` (what determines the result) plus how to present it."""

    trial_id: str
    params: dict[str, Any]
    label: str
    line: str
    diverged_ate: float | None
    scenario_file: str | None = None


@dataclass(frozen=True)
class SweepConfig:
    name: str
    source: str
    seeds: tuple[int, ...]
    estimators: tuple[str, ...]
    particles: tuple[int, ...]
    oracle: bool
    diverged_ate: float | None
    run_config: RunConfig
    logs: tuple[LogSpec, ...]

    def trials(self) -> list[Trial]:
        return expand_trials(self)


def _fail(source: str, key: str, message: str) -> ConfigError:
    return ConfigError(source, key, message)


def _run_config(source: str, where: str, table: dict[str, Any], base_dir: Path | None
                ) -> RunConfig | None:
    """The run configuration named by ``table["config"]`` (relative to the sweep file)."""
    if "config" not in table:
        return None
    if not isinstance(table["config"], str):
        raise _fail(source, where, "must be the path of a run configuration file")
    path = Path(table["config"])
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    return load_config(path)


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _int_list(source: str, key: str, value: Any, minimum: int) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if (not isinstance(value, list) or not value
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise _fail(source, key, f"must be an integer or a non-empty list of integers, got {value!r}")
    if any(v < minimum for v in value):
        raise _fail(source, key, f"values must be >= {minimum}, got {value!r}")
    if len(set(value)) != len(value):
        raise _fail(source, key, f"values must be distinct, got {value!r}")
    return tuple(value)


def _seeds(source: str, key: str, value: Any) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise _fail(source, key, f"must be >= 1, got {value}")
        return tuple(range(value))
    return _int_list(source, key, value, 0)


def _estimators(source: str, key: str, value: Any) -> tuple[str, ...]:
    from estimators import ESTIMATORS

    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise _fail(source, key, f"must be a non-empty list of estimator names, got {value!r}")
    for name in value:
        if name not in ESTIMATORS:
            raise _fail(source, key, f"unknown estimator {name!r}; known: {', '.join(ESTIMATORS)}")
    if len(set(value)) != len(value):
        raise _fail(source, key, "names must be distinct")
    return tuple(value)


def _threshold(source: str, key: str, value: Any) -> float:
    if not _is_number(value) or not value > 0:
        raise _fail(source, key, f"must be a positive number, got {value!r}")
    return float(value)


def _scenario_fields() -> dict[str, Any]:
    from comparisons.simulator.scenario import Scenario

    return {f.name: f for f in dataclasses.fields(Scenario)}


def _grid(source: str, prefix: str, table: Any, scenario: bool) -> dict[str, list[Any]]:
    if not isinstance(table, dict):
        raise _fail(source, prefix, "must be a table of lists")
    out: dict[str, list[Any]] = {}
    for key, values in table.items():
        where = f"{prefix}.{key}"
        if key in PERTURB_KEYS:
            kind = "perturb"
        elif key in SCENARIO_GRID_KEYS or key.startswith(SCENARIO_PREFIX):
            if not scenario:
                raise _fail(source, where, "a scenario parameter: only for logs given by "
                            "'scenario', not by 'path'")
            kind = "scenario"
            if key.startswith(SCENARIO_PREFIX):
                name = key[len(SCENARIO_PREFIX):]
                numeric = [n for n, f in _scenario_fields().items() if f.type in ("int", "float")]
                if name not in numeric:
                    raise _fail(source, where, f"not a numeric Scenario field; known: "
                                f"{', '.join(SCENARIO_PREFIX + n for n in numeric)}")
        else:
            known = [*PERTURB_KEYS, *SCENARIO_GRID_KEYS, SCENARIO_PREFIX + "<field>"]
            raise _fail(source, where, f"unknown grid key; known: {', '.join(known)}")
        if not isinstance(values, list):
            values = [values]
        if not values or not all(_is_number(v) for v in values):
            raise _fail(source, where, f"must be a non-empty list of numbers, got {values!r}")
        if len(set(values)) != len(values):
            raise _fail(source, where, f"values must be distinct, got {values!r}")
        if kind == "perturb":
            values = [float(v) for v in values]
            if key == "clutter_rate" and min(values) < 0:
                raise _fail(source, where, "must be >= 0")
            if key == "detection_probability" and not all(0 < v <= 1 for v in values):
                raise _fail(source, where, "must be in (0, 1]")
            if key == "noise_scale" and min(values) < 1:
                raise _fail(source, where, "must be >= 1 (noise can only be added)")
        elif key == "landmark_count":
            if not all(isinstance(v, int) and v >= 1 for v in values):
                raise _fail(source, where, "must be integers >= 1")
        elif key == "landmark_spacing" and min(values) < 0:
            raise _fail(source, where, "must be >= 0")
        out[key] = list(values)
    return out


NEUTRAL = {"clutter_rate": 0.0, "detection_probability": 1.0, "noise_scale": 1.0}


def _neutral(key: str, scenario: Any) -> Any:
    """The value of a grid key where a grid does not name it: no perturbation / the scenario's."""
    if key in NEUTRAL:
        return NEUTRAL[key]
    if key == "landmark_spacing":
        return scenario.layout.min_spacing
    if key == "landmark_count":
        return scenario.layout.count
    return getattr(scenario, key[len(SCENARIO_PREFIX):])


def _cells(grids: list[dict[str, list[Any]]], keys: list[str], neutral: dict[str, Any]
           ) -> list[dict[str, Any]]:
    """The union of the grids' products, in order, without repeats; every cell has every key."""
    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    for g in grids:
        names = list(g)
        for values in itertools.product(*(g[k] for k in names)):
            cell = {k: neutral[k] for k in keys} if len(grids) > 1 else {}
            cell.update(zip(names, values, strict=True))
            text = canonical_json(cell)
            if text not in seen:
                seen.add(text)
                out.append(cell)
    return out


def parse_sweep(data: dict[str, Any], source: str = "<sweep>",
                base_dir: Path | None = None) -> SweepConfig:
    """Check a sweep's TOML data (see the module docstring) into a :class:`SweepConfig`."""
    for key in data:
        if key != "sweep":
            raise _fail(source, key, "unknown section; a sweep file has one [sweep] table")
    sw = data.get("sweep")
    if not isinstance(sw, dict):
        raise _fail(source, "sweep", "missing [sweep] table")
    for key in sw:
        if key not in SWEEP_KEYS:
            raise _fail(source, f"sweep.{key}", f"unknown key; known: {', '.join(SWEEP_KEYS)}")
    name = sw.get("name")
    if not isinstance(name, str) or not name.strip() or "/" in name:
        raise _fail(source, "sweep.name", f"must be a non-empty name without '/', got {name!r}")
    seeds = _seeds(source, "sweep.seeds", sw.get("seeds", 3))
    estimators = _estimators(source, "sweep.estimators",
                             sw.get("estimators", list(DEFAULT_ESTIMATORS)))

    run_config = _run_config(source, "sweep.config", sw, base_dir) or RunConfig()
    # Without a list, each particle estimator runs at the count its run configuration gives it.
    particles = (_int_list(source, "sweep.particles", sw["particles"], 1)
                 if "particles" in sw else ())

    oracle = sw.get("oracle", False)
    if not isinstance(oracle, bool):
        raise _fail(source, "sweep.oracle", f"must be true or false, got {oracle!r}")
    diverged = sw.get("diverged_ate", DEFAULT_DIVERGED_ATE)
    if diverged is not None:
        diverged = _threshold(source, "sweep.diverged_ate", diverged)

    default_grid_raw = sw.get("grid", {})
    logs_raw = sw.get("logs")
    if not isinstance(logs_raw, list) or not logs_raw or not all(isinstance(x, dict)
                                                                 for x in logs_raw):
        raise _fail(source, "sweep.logs", "give at least one [[sweep.logs]] table")
    logs: list[LogSpec] = []
    labels: set[str] = set()
    for i, entry in enumerate(logs_raw):
        where = f"sweep.logs[{i}]"
        for key in entry:
            if key not in LOG_KEYS:
                raise _fail(source, f"{where}.{key}", f"unknown key; known: {', '.join(LOG_KEYS)}")
        if ("scenario" in entry) == ("path" in entry):
            raise _fail(source, where, "give exactly one of 'scenario' or 'path'")
        is_scenario = "scenario" in entry
        scenario: Any = None
        src_key = "scenario" if is_scenario else "path"
        value = entry[src_key]
        if not isinstance(value, str) or not value:
            raise _fail(source, f"{where}.{src_key}", f"must be a non-empty string, got {value!r}")
        if is_scenario:
            for key in ("format", "robot"):
                if key in entry:
                    raise _fail(source, f"{where}.{key}", "only for logs given by 'path'")
            from comparisons.simulator.scenario import load_scenario

            # a scenario file is read relative to the sweep file; its id keeps the text as given
            scen_path = value
            if (value.endswith(".toml") or "/" in value) and not Path(value).is_absolute():
                scen_path = str(((base_dir or Path()) / value).resolve())
            try:
                scenario = load_scenario(scen_path)
            except ConfigError as exc:
                raise _fail(source, f"{where}.scenario", str(exc)) from None
        fmt = entry.get("format")
        if fmt is not None:
            from comparisons.logs import FORMATS

            if fmt not in FORMATS:
                raise _fail(source, f"{where}.format", f"must be one of {', '.join(FORMATS)}")
        robot = entry.get("robot", 1)
        if isinstance(robot, bool) or not isinstance(robot, int) or robot < 1:
            raise _fail(source, f"{where}.robot", f"must be an integer >= 1, got {robot!r}")
        label = entry.get("label", Path(value).stem)
        if not isinstance(label, str) or not label or "/" in label:
            raise _fail(source, f"{where}.label", f"must be a non-empty name without '/', "
                        f"got {label!r}")
        if label in labels:
            raise _fail(source, f"{where}.label", f"label {label!r} used twice; give each log "
                        "its own label")
        labels.add(label)
        grid_where = f"{where}.grid" if "grid" in entry else "sweep.grid"
        grid_raw = entry.get("grid", default_grid_raw)
        tables = grid_raw if isinstance(grid_raw, list) else [grid_raw]
        if not tables:
            raise _fail(source, grid_where, "an empty list of grids")
        grids = [_grid(source, grid_where if len(tables) == 1 else f"{grid_where}[{j}]", t,
                       is_scenario) for j, t in enumerate(tables)]
        keys = list(dict.fromkeys(k for g in grids for k in g))
        if is_scenario and ("landmark_spacing" in keys or "landmark_count" in keys) \
                and scenario.layout is None:
            raise _fail(source, grid_where, f"landmark_spacing / landmark_count need a "
                        f"scenario with a [world.random] layout; {value!r} has none")
        neutral = {k: _neutral(k, scenario if is_scenario else None) for k in keys}
        cells = _cells(grids, keys, neutral)
        log_diverged = entry.get("diverged_ate", diverged)
        if log_diverged is not None:
            log_diverged = _threshold(source, f"{where}.diverged_ate", log_diverged)
        log_estimators = (_estimators(source, f"{where}.estimators", entry["estimators"])
                          if "estimators" in entry else estimators)
        logs.append(LogSpec(label=label, scenario=value if is_scenario else None,
                            scenario_file=scen_path if is_scenario else None,
                            path=None if is_scenario else value, format=fmt, robot=robot,
                            diverged_ate=log_diverged, estimators=log_estimators,
                            seeds=_seeds(source, f"{where}.seeds", entry["seeds"])
                            if "seeds" in entry else seeds,
                            cells=tuple(cells), grid=grid_raw,
                            run_config=_run_config(source, f"{where}.config", entry, base_dir)))
    return SweepConfig(name=name.strip(), source=source, seeds=seeds, estimators=estimators,
                       particles=particles, oracle=oracle, diverged_ate=diverged,
                       run_config=run_config, logs=tuple(logs))


def load_sweep(path: str | Path) -> SweepConfig:
    """Read and check a sweep configuration file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(path, "<file>", "is a folder, not a sweep file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<syntax>", str(exc)) from None
    return parse_sweep(data, source=str(path), base_dir=path.parent)


def canonical_json(data: Any) -> str:
    """The one text of ``data`` that its hash is taken of: sorted keys, no spaces."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def trial_id(params: dict[str, Any]) -> str:
    return hashlib.sha256(canonical_json(params).encode()).hexdigest()[:16]


def line_name(estimator: str, particles: int | None) -> str:
    """The curve a trial belongs to: the estimator, FastSLAM per particle count."""
    return estimator if particles is None else f"{estimator}-{particles}"


def trial_params(sweep: SweepConfig, log: LogSpec, estimator: str, particles: int | None,
                 cell: dict[str, Any], seed: int) -> dict[str, Any]:
    """Exactly what determines a trial's result (and so its id)."""
    params: dict[str, Any] = {"estimator": estimator, "log": log.identity(), "grid": cell,
                              "seed": seed}
    if particles is not None:
        params["particles"] = particles
    if sweep.oracle:
        params["oracle"] = True
    run = (log.run_config or sweep.run_config).to_dict()
    if any(run.values()):
        params["config"] = run
    return params


def effective_particles(run_config: RunConfig, estimator: str) -> int:
    """The particle count a run configuration gives a particle estimator."""
    own = run_config.estimators.get(estimator, {})
    return int(own.get("particles", params_class(estimator).model_fields["particles"].default))


def expand_trials(sweep: SweepConfig) -> list[Trial]:
    """Every trial of the sweep, in a fixed order (log, grid cell, seed, estimator line)."""
    trials: list[Trial] = []
    seen: set[str] = set()
    for log in sweep.logs:
        for cell in log.cells:
            for seed in log.seeds:
                for estimator in log.estimators:
                    counts: tuple[int | None, ...] = (None,)
                    if uses_particles(estimator):
                        counts = sweep.particles or (effective_particles(
                            log.run_config or sweep.run_config, estimator),)
                    for p in counts:
                        params = trial_params(sweep, log, estimator, p, cell, seed)
                        tid = trial_id(params)
                        if tid in seen:  # two log entries naming the same log and cell
                            continue
                        seen.add(tid)
                        trials.append(Trial(tid, params, log.label, line_name(estimator, p),
                                            log.diverged_ate, log.scenario_file))
    return trials
