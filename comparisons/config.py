"""Run configuration: one TOML file (``--config``) plus command-line overrides.

    [params]            # common estimator fields (estimators.params.EstimatorParams)
    association = "likelihood"
    min_likelihood = 0.001

    [sensor]            # override the log's sensor constants (RangeBearingSensor fields)
    sigma_range = 200.0

    [motion]            # override the log's motion-model constants
    motion_factor = 0.35

    [estimators.fastslam]   # one estimator's own fields, on top of [params]
    particles = 300         # (the registry's parameter type of that estimator is the schema)
    [estimators.fastslam.sensor]    # the sensor noise this estimator assumes, over [sensor]
    sigma_range = 0.3

    [perturb]           # applied to the log before any estimator sees it
    clutter_rate = 0.0
    detection_probability = 1.0
    noise_scale = 1.0

    [metrics]
    map_gate = 300.0    # in the log's length unit; default 1.5 range sigmas

The schema is the pydantic models below plus each estimator's parameter type: an unknown
section, key or estimator, or a value outside its allowed range, is a ConfigError naming the file
and the dotted key (``mrclam.toml: estimators.gtsam.robust_kernel: must be > 0, got -1``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field, ValidationError, model_validator

from estimators import ESTIMATORS, EstimatorParams, params_class
from estimators.fields import STRICT, Angle, NonNegative, Number, Positive, Sigma

from .errors import ConfigError
from .perturb import PerturbSettings
from .schema import as_config_error, check, read_toml, replaced


class SensorTable(BaseModel):
    """``[sensor]``: the log's sensor constants the estimators assume, overridden."""

    model_config = STRICT
    offset: Number | None = Field(default=None, description="sensor ahead of the centre")
    sigma_range: Sigma | None = Field(default=None, description="range sigma (length unit)")
    sigma_bearing: Sigma | None = Field(default=None, description="bearing sigma (rad)")
    fov_min: Angle | None = Field(default=None, description="field of view, lower bound (rad)")
    fov_max: Angle | None = Field(default=None, description="field of view, upper bound (rad)")
    max_range: Positive | None = Field(default=None, description="largest range reported")

    @model_validator(mode="after")
    def _field_of_view_in_order(self) -> SensorTable:
        if self.fov_min is not None and self.fov_max is not None and self.fov_min >= self.fov_max:
            raise ValueError(f"need fov_min < fov_max, got {self.fov_min}, {self.fov_max}")
        return self


class MetricsTable(BaseModel):
    """``[metrics]``: how the results are scored."""

    model_config = STRICT
    map_gate: Positive | None = Field(
        default=None, description="map matching gate (length unit); default 1.5 range sigmas")


class ConfigFile(BaseModel):
    """The sections of a run configuration file (``[estimators.*]`` is checked per estimator)."""

    model_config = STRICT
    params: dict[str, Any] = Field(default_factory=dict)
    sensor: SensorTable = Field(default_factory=SensorTable)
    motion: dict[str, NonNegative] = Field(default_factory=dict)
    estimators: dict[str, dict[str, Any]] = Field(default_factory=dict)
    perturb: PerturbSettings = Field(default_factory=PerturbSettings)
    metrics: MetricsTable = Field(default_factory=MetricsTable)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A checked run configuration: only the keys that were set, per section."""

    params: dict[str, Any] = dataclasses.field(default_factory=dict)
    sensor: dict[str, float] = dataclasses.field(default_factory=dict)
    motion: dict[str, float] = dataclasses.field(default_factory=dict)
    estimators: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    perturb: dict[str, float] = dataclasses.field(default_factory=dict)
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    source: str = "<command line>"

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "source"}


def _table(source: str, prefix: tuple[str, ...], model: type[EstimatorParams],
           table: dict[str, Any], own_sensor: bool = False,
           inherited: dict[str, Any] | None = None) -> dict[str, Any]:
    """A table's keys and values checked against ``model``, and with ``inherited`` (the checked
    ``[params]``) under it (:func:`_check_inherited`)."""
    table = dict(table)
    sensor = table.pop("sensor", None) if own_sensor else None
    for key in table:
        if key in model.LOG_FIELDS:
            raise ConfigError(source, ".".join((*prefix, key)),
                              "comes from the log; set [sensor] or [motion] instead")
        if key not in model.model_fields:
            raise ConfigError(source, ".".join((*prefix, key)),
                              f"unknown key; known: {', '.join(model.config_fields())}")
    _check_inherited(source, prefix, model, table, inherited or {})
    if sensor is not None:
        table["sensor"] = check(SensorTable, sensor, source, (*prefix, "sensor")
                                ).model_dump(exclude_unset=True)
    return table


def _check_inherited(source: str, prefix: tuple[str, ...], model: type[EstimatorParams],
                     table: dict[str, Any], inherited: dict[str, Any]) -> None:
    """The table on top of what it inherits: a rule across fields (a hypothesis that repeats the
    estimator's own association setting) depends on both. A problem of ``[params]`` alone for
    this estimator (``calibrate`` for FastSLAM) is left to :func:`build_params`, which says it
    when that estimator runs, whether or not it has a table; the table is then checked alone."""
    try:
        check(model, {**inherited, **table}, source, prefix)
    except ConfigError:
        try:
            check(model, inherited, source, prefix)
        except ConfigError:
            check(model, table, source, prefix)
            return
        raise


def parse_config(data: dict[str, Any], source: str = "<config>") -> RunConfig:
    """A run configuration from its plain (TOML or JSON) form."""
    raw = check(ConfigFile, data, source)
    params = _table(source, ("params",), EstimatorParams, raw.params)
    estimators: dict[str, dict[str, Any]] = {}
    for name, table in raw.estimators.items():
        if name not in ESTIMATORS:
            raise ConfigError(source, f"estimators.{name}",
                              f"unknown estimator; known: {', '.join(ESTIMATORS)}")
        # every parameter type extends EstimatorParams, so each has every [params] field
        estimators[name] = _table(source, ("estimators", name), params_class(name), table,
                                  own_sensor=True, inherited=params)
    return RunConfig(params=params,
                     sensor=raw.sensor.model_dump(exclude_unset=True),
                     motion=dict(raw.motion), estimators=estimators,
                     perturb=raw.perturb.model_dump(exclude_unset=True),
                     metrics=raw.metrics.model_dump(exclude_unset=True), source=source)


def load_config(path: str | Path | None) -> RunConfig:
    """Read and check a run configuration file (None: the empty configuration)."""
    if path is None:
        return RunConfig()
    return parse_config(read_toml(path), str(path))


def build_params(log: Any, cfg: RunConfig, estimator: str, **cli: Any) -> EstimatorParams:
    """The effective parameters of one estimator: log constants, then [sensor] / [motion],
    then [params], then [estimators.<name>], then command-line overrides (``cli``; a name the
    estimator's type does not have, such as ``particles`` for EKF-SLAM, does not apply to it)."""
    cls = params_class(estimator)
    own = dict(cfg.estimators.get(estimator, {}))
    # [estimators.<name>.sensor]: the noise this estimator assumes, over [sensor]
    sensor = replaced(log.sensor, {**cfg.sensor, **own.pop("sensor", {})}, cfg.source, ("sensor",))
    motion = replaced(log.motion, cfg.motion, cfg.source, ("motion",))
    params = cls.from_log(log).replace(sensor=sensor, motion=motion)
    if sensor != log.sensor:
        # A density threshold means a Mahalanobis radius only together with its noise: keep the
        # log's radius when the noise changes (the peak density scales with 1 / sqrt(det Q)).
        scale = (log.sensor.sigma_range * log.sensor.sigma_bearing
                 / (sensor.sigma_range * sensor.sigma_bearing))
        params = params.replace(min_likelihood=params.min_likelihood * scale)
    overrides = {**cfg.params, **own,
                 **{k: v for k, v in cli.items() if v is not None and k in cls.model_fields}}
    try:
        return params.replace(**overrides)
    except ValidationError as exc:
        raise as_config_error(exc, cfg.source, ("estimators", estimator)) from None
