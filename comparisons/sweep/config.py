"""Sweep configuration: one TOML file, checked against a schema, expanded into trials.

Schema (the pydantic models :class:`SweepFile`, :class:`SweepTable`, :class:`LogEntry`; an unknown
key or a bad value is a ConfigError naming it)::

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
    compare = [["ekf-jcbb", "ekf"]]   # pairs [line, baseline] the report compares seed by
                                      # seed in every cell (lines as the report names them:
                                      # "fastslam-25" for a particle count); each pair must
                                      # meet in at least one log

    [sweep.grid]                      # the default grid of every log: lists of values
    clutter_rate = [0, 1, 2]

    [sweep.variants]                  # named settings of an estimator, each its own line:
    ekf-jcbb = { estimator = "ekf", association = "jcbb" }   # name them in `estimators`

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
        factor on the measurement noise; their values are those ``PerturbSettings`` allows.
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    Field,
    PlainValidator,
    TypeAdapter,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

from comparisons.config import RunConfig, load_config
from comparisons.errors import ConfigError
from comparisons.harness import DEFAULT_ESTIMATORS, SCENARIO_PREFIX
from comparisons.perturb import PERTURB_KEYS, PerturbSettings
from comparisons.schema import check, read_toml
from estimators import params_class, uses_particles
from estimators.fields import (
    STRICT,
    Count,
    Flag,
    Name,
    NonNegative,
    Number,
    Positive,
    Seed,
    describe,
    error_at,
)

SCENARIO_GRID_KEYS = ("landmark_spacing", "landmark_count")
DEFAULT_DIVERGED_ATE = None  # no threshold: the report then shows no divergence share
DEFAULT_SEEDS = 3


def _distinct(kind: Any, what: str, scalar: bool = False) -> Callable[[Any], tuple[Any, ...]]:
    """The check of a non-empty list of distinct values of ``kind`` (a single value too, when
    ``scalar``), giving a tuple."""
    adapter = TypeAdapter(list[kind])

    def validate(value: Any) -> tuple[Any, ...]:
        if scalar and not isinstance(value, list):
            value = [value]
        if not isinstance(value, list | tuple) or not value:
            raise ValueError(f"must be a non-empty list of {what}, got {value!r}")
        try:
            items = adapter.validate_python(list(value))
        except ValidationError as exc:
            error = exc.errors()[0]
            raise ValueError(f"{describe(error)} (item {error['loc'][0] + 1})") from None
        if len(set(items)) != len(items):
            raise ValueError(f"values must be distinct, got {value!r}")
        return tuple(items)

    return validate


def _seeds(value: Any) -> tuple[int, ...]:
    """n (seeds 0 .. n-1) or an explicit list of distinct seeds."""
    if isinstance(value, int) and not isinstance(value, bool):
        return tuple(range(TypeAdapter(Count).validate_python(value)))
    return _SEED_LIST(value)


_SEED_LIST = _distinct(Seed, "seeds")
Seeds = Annotated[tuple[int, ...], PlainValidator(_seeds)]
Particles = Annotated[tuple[int, ...], PlainValidator(_distinct(Count, "particle counts", scalar=True))]


# Estimator names or variant names ([sweep.variants]); checked against both by SweepTable.
Estimators = Annotated[tuple[str, ...], PlainValidator(_distinct(Name, "estimator names"))]


def _unknown_line(names: tuple[str, ...], variants: dict[str, Any]) -> str | None:
    from estimators import ESTIMATORS

    for name in names:
        if name not in ESTIMATORS and name not in variants:
            return (f"unknown estimator {name!r}; known: {', '.join(ESTIMATORS)}"
                    + (f" and the variants {', '.join(variants)}" if variants else ""))
    return None


def _label(text: str) -> str:
    if not text.strip() or "/" in text:
        raise ValueError(f"must be a non-empty name without '/', got {text!r}")
    return text


Label = Annotated[str, AfterValidator(_label)]


def _scenario_fields() -> dict[str, Any]:
    from comparisons.simulator.scenario import Scenario

    return {f.name: f for f in dataclasses.fields(Scenario)}


def _numeric_scenario_fields() -> list[str]:
    return [n for n, f in _scenario_fields().items() if f.type in ("int", "float")]


# The values a grid key takes: perturbations those of PerturbSettings' fields (so that a sweep
# accepts exactly what a run configuration does), scenario parameters their own.
_PERTURB_VALUES = {k: _distinct(Annotated[f.annotation, *f.metadata], "numbers", scalar=True)
                   for k, f in PerturbSettings.model_fields.items()}
_SCENARIO_VALUES = {"landmark_spacing": _distinct(NonNegative, "numbers", scalar=True),
                    "landmark_count": _distinct(Count, "integers", scalar=True)}
_ANY_NUMBERS = _distinct(Number, "numbers", scalar=True)


def _grid_table(table: Any) -> dict[str, tuple[Any, ...]]:
    """One grid: key -> its distinct values. Perturbation values become floats; scenario values
    keep their kind (400 stays an integer), as trial ids hash them."""
    if not isinstance(table, dict):
        raise ValueError(f"must be a table of lists, got {table!r}")
    out: dict[str, tuple[Any, ...]] = {}
    for key, values in table.items():
        if key in _PERTURB_VALUES:
            rule = _PERTURB_VALUES[key]
        elif key in _SCENARIO_VALUES:
            rule = _SCENARIO_VALUES[key]
        elif key.startswith(SCENARIO_PREFIX):
            numeric = _numeric_scenario_fields()
            if key[len(SCENARIO_PREFIX):] not in numeric:
                raise error_at(key, f"not a numeric Scenario field; known: "
                               f"{', '.join(SCENARIO_PREFIX + n for n in numeric)}")
            rule = _ANY_NUMBERS
        else:
            known = [*PERTURB_KEYS, *SCENARIO_GRID_KEYS, SCENARIO_PREFIX + "<field>"]
            raise error_at(key, f"unknown grid key; known: {', '.join(known)}")
        try:
            checked = rule(values)
        except ValueError as exc:
            raise error_at(key, str(exc)) from None
        out[key] = checked if key in _PERTURB_VALUES else tuple(
            values if isinstance(values, list) else [values])
    return out


def _grids(value: Any) -> tuple[dict[str, tuple[Any, ...]], ...]:
    """A grid table, or a list of them whose cells are united."""
    if not isinstance(value, list):
        return (_grid_table(value),)
    if not value:
        raise ValueError("an empty list of grids")
    out = []
    for j, table in enumerate(value):
        try:
            out.append(_grid_table(table))
        except PydanticCustomError as exc:  # the key within grid j
            raise error_at((j, *exc.context["at"]), exc.context["reason"]) from None
        except ValueError as exc:
            raise error_at((j,), str(exc)) from None
    return tuple(out)


Grids = Annotated[tuple[dict[str, tuple[Any, ...]], ...], PlainValidator(_grids)]


class LogEntry(BaseModel):
    """One ``[[sweep.logs]]`` table (module docstring)."""

    model_config = STRICT
    scenario: Name | None = None
    path: Name | None = None
    format: Name | None = None
    robot: Count = 1
    label: Label | None = None
    diverged_ate: Positive | None = None
    estimators: Estimators | None = None
    seeds: Seeds | None = None
    grid: Grids | None = None
    config: Name | None = None

    @model_validator(mode="after")
    def _one_source(self) -> LogEntry:
        if (self.scenario is None) == (self.path is None):
            raise ValueError("give exactly one of 'scenario' or 'path'")
        if self.scenario is not None:
            for key in ("format", "robot"):
                if key in self.model_fields_set:
                    raise error_at(key, "only for logs given by 'path'")
        if self.format is not None:
            from comparisons.logs import FORMATS

            if self.format not in FORMATS:
                raise error_at("format", f"must be one of {', '.join(FORMATS)}, "
                               f"got {self.format!r}")
        return self

    @property
    def source(self) -> str:
        return self.scenario if self.scenario is not None else self.path  # type: ignore[return-value]


class SweepTable(BaseModel):
    """The ``[sweep]`` table (module docstring)."""

    model_config = STRICT
    name: Label
    seeds: Seeds = DEFAULT_SEEDS  # type: ignore[assignment]
    estimators: Estimators = DEFAULT_ESTIMATORS
    particles: Particles | None = None
    config: Name | None = None
    oracle: Flag = False
    diverged_ate: Positive | None = DEFAULT_DIVERGED_ATE
    grid: Grids = {}  # type: ignore[assignment]
    variants: dict[Label, dict[str, Any]] = {}
    compare: list[tuple[Label, Label]] = []
    logs: Annotated[list[LogEntry], Field(min_length=1)]

    @model_validator(mode="after")
    def _known_lines(self) -> SweepTable:
        from estimators import ESTIMATORS

        for name, table in self.variants.items():
            if name in ESTIMATORS:
                raise error_at(("variants", name), "a variant needs a name of its own, not an "
                               "estimator's")
            if table.get("estimator") not in ESTIMATORS:
                raise error_at(("variants", name, "estimator"), "name the estimator it varies; "
                               f"known: {', '.join(ESTIMATORS)}")
        problem = _unknown_line(self.estimators, self.variants)
        if problem:
            raise error_at("estimators", problem)
        for i, entry in enumerate(self.logs):
            problem = _unknown_line(entry.estimators or (), self.variants)
            if problem:
                raise error_at(("logs", i, "estimators"), problem)
        return self

    @model_validator(mode="after")
    def _distinct_labels(self) -> SweepTable:
        labels: set[str] = set()
        for i, entry in enumerate(self.logs):
            label = entry.label if entry.label is not None else Path(entry.source).stem
            if label in labels:
                raise error_at(("logs", i, "label"), f"label {label!r} used twice; give each "
                               "log its own label")
            labels.add(label)
        return self


class SweepFile(BaseModel):
    """A sweep file: one ``[sweep]`` table."""

    model_config = STRICT
    sweep: SweepTable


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
    # variant name -> (estimator, its parameter overrides), checked by the estimator's type
    variants: dict[str, tuple[str, dict[str, Any]]] = field(default_factory=dict)
    # (line, baseline) pairs the report compares seed by seed (``analysis.paired``)
    compare: tuple[tuple[str, str], ...] = ()

    def trials(self) -> list[Trial]:
        return expand_trials(self)


def _run_config(path: str | None, base_dir: Path | None) -> RunConfig | None:
    """The run configuration at ``path`` (relative to the sweep file)."""
    if path is None:
        return None
    file = Path(path)
    if not file.is_absolute() and base_dir is not None:
        file = base_dir / file
    return load_config(file)


# Where a grid does not name a perturbation: none (PerturbSettings' defaults).
NEUTRAL = {k: f.default for k, f in PerturbSettings.model_fields.items()}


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
    sw = check(SweepFile, data, source).sweep
    raw = data["sweep"]
    run_config = _run_config(sw.config, base_dir) or RunConfig()
    # Without a list, each particle estimator runs at the count its run configuration gives it.
    particles = sw.particles or ()
    logs: list[LogSpec] = []
    for i, entry in enumerate(sw.logs):
        where = f"sweep.logs[{i}]"
        value = entry.source
        is_scenario = entry.scenario is not None
        scenario: Any = None
        scen_path = None
        if is_scenario:
            from comparisons.simulator.scenario import load_scenario

            # a scenario file is read relative to the sweep file; its id keeps the text as given
            scen_path = value
            if (value.endswith(".toml") or "/" in value) and not Path(value).is_absolute():
                scen_path = str(((base_dir or Path()) / value).resolve())
            try:
                scenario = load_scenario(scen_path)
            except ConfigError as exc:
                raise ConfigError(source, f"{where}.scenario", str(exc)) from None
        own_grid = entry.grid is not None
        grid_where = f"{where}.grid" if own_grid else "sweep.grid"
        grids = entry.grid if own_grid else sw.grid
        keys = list(dict.fromkeys(k for g in grids for k in g))
        if not is_scenario:
            for j, g in enumerate(grids):
                for key in g:
                    if key in SCENARIO_GRID_KEYS or key.startswith(SCENARIO_PREFIX):
                        at = grid_where if len(grids) == 1 else f"{grid_where}[{j}]"
                        raise ConfigError(source, f"{at}.{key}", "a scenario parameter: only "
                                          "for logs given by 'scenario', not by 'path'")
        elif ("landmark_spacing" in keys or "landmark_count" in keys) and scenario.layout is None:
            raise ConfigError(source, grid_where, f"landmark_spacing / landmark_count need a "
                              f"scenario with a [world.random] layout; {value!r} has none")
        neutral = {k: _neutral(k, scenario) for k in keys}
        cells = _cells([{k: list(v) for k, v in g.items()} for g in grids], keys, neutral)
        logs.append(LogSpec(
            label=entry.label if entry.label is not None else Path(value).stem,
            scenario=value if is_scenario else None, scenario_file=scen_path,
            path=None if is_scenario else value, format=entry.format, robot=entry.robot,
            diverged_ate=entry.diverged_ate if entry.diverged_ate is not None else sw.diverged_ate,
            estimators=entry.estimators if entry.estimators is not None else sw.estimators,
            seeds=entry.seeds if entry.seeds is not None else sw.seeds,
            cells=tuple(cells), grid=raw["logs"][i].get("grid", raw.get("grid", {})),
            run_config=_run_config(entry.config, base_dir)))
    variants = {}
    # each log runs with its own configuration, else the sweep's
    run_configs = list({id(c): c for c in [lg.run_config or run_config for lg in logs]
                        or [run_config]}.values())
    for name, table in sw.variants.items():
        fields = {k: v for k, v in table.items() if k != "estimator"}
        est = table["estimator"]
        variants[name] = (est, _variant_table(source, name, est, fields, run_configs))
    config = SweepConfig(name=sw.name.strip(), source=source, seeds=sw.seeds,
                         estimators=sw.estimators, particles=tuple(particles),
                         oracle=sw.oracle, diverged_ate=sw.diverged_ate, run_config=run_config,
                         logs=tuple(logs), variants=variants,
                         compare=tuple((a, b) for a, b in sw.compare))
    if config.compare:
        _check_compare(config, source)
    return config


def _check_compare(config: SweepConfig, source: str) -> None:
    """Every pair of ``compare`` names two lines of the sweep that run in one log at least,
    once."""
    lines: dict[str, set[str]] = {}  # line -> the labels of the logs it runs in
    for t in config.trials():
        lines.setdefault(t.line, set()).add(t.label)
    for i, pair in enumerate(config.compare):
        where = f"sweep.compare[{i}]"
        unknown = [name for name in pair if name not in lines]
        if unknown:
            raise ConfigError(source, where, f"{unknown[0]!r} is not a line of this sweep; its "
                              f"lines: {', '.join(lines)}")
        if pair[0] == pair[1]:
            raise ConfigError(source, where, "compares a line with itself")
        if pair in config.compare[:i]:
            raise ConfigError(source, where, f"the pair {list(pair)} is listed twice")
        if not lines[pair[0]] & lines[pair[1]]:
            raise ConfigError(source, where, f"{pair[0]!r} and {pair[1]!r} never run in the "
                              "same log")


def _variant_table(source: str, name: str, estimator: str, fields: dict[str, Any],
                   run_configs: list[RunConfig]) -> dict[str, Any]:
    """A variant's fields, checked by its estimator's parameter type in every run configuration
    it goes into (the sweep's and each log's own), as :func:`trial_params` merges them: over the
    configuration's ``[estimators.<estimator>]`` table and under its ``[params]``."""
    from comparisons.config import parse_config

    prefix = f"sweep.variants.{name}."
    for run in run_configs:
        data = run.to_dict()
        data["estimators"] = {**data["estimators"],
                              estimator: {**data["estimators"].get(estimator, {}), **fields}}
        try:
            parse_config(data, source)
        except ConfigError as exc:
            key = exc.key.removeprefix(f"estimators.{estimator}.")
            raise ConfigError(source, prefix + key, exc.message) from None
    return dict(fields)


def load_sweep(path: str | Path) -> SweepConfig:
    """Read and check a sweep configuration file."""
    path = Path(path)
    return parse_sweep(read_toml(path), source=str(path), base_dir=path.parent)


def canonical_json(data: Any) -> str:
    """The one text of ``data`` that its hash is taken of: sorted keys, no spaces."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def trial_id(params: dict[str, Any]) -> str:
    return hashlib.sha256(canonical_json(params).encode()).hexdigest()[:16]


def line_name(estimator: str, particles: int | None) -> str:
    """The curve a trial belongs to: the estimator, FastSLAM per particle count."""
    return estimator if particles is None else f"{estimator}-{particles}"


def trial_params(sweep: SweepConfig, log: LogSpec, estimator: str, particles: int | None,
                 cell: dict[str, Any], seed: int, variant: str | None = None) -> dict[str, Any]:
    """Exactly what determines a trial's result (and so its id). A variant's fields go into
    the trial's run configuration, as ``[estimators.<estimator>]`` of a run would have them."""
    params: dict[str, Any] = {"estimator": estimator, "log": log.identity(), "grid": cell,
                              "seed": seed}
    if particles is not None:
        params["particles"] = particles
    if sweep.oracle:
        params["oracle"] = True
    run = (log.run_config or sweep.run_config).to_dict()
    if variant is not None:
        params["variant"] = variant
        own = {**run["estimators"].get(estimator, {}), **sweep.variants[variant][1]}
        run["estimators"] = {**run["estimators"], estimator: own}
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
                for line in log.estimators:
                    variant = line if line in sweep.variants else None
                    estimator = sweep.variants[line][0] if variant else line
                    counts: tuple[int | None, ...] = (None,)
                    if uses_particles(estimator):
                        counts = sweep.particles or (effective_particles(
                            log.run_config or sweep.run_config, estimator),)
                    for p in counts:
                        params = trial_params(sweep, log, estimator, p, cell, seed, variant)
                        tid = trial_id(params)
                        if tid in seen:  # two log entries naming the same log and cell
                            continue
                        seen.add(tid)
                        trials.append(Trial(tid, params, log.label, line_name(line, p),
                                            log.diverged_ate, log.scenario_file))
    return trials
