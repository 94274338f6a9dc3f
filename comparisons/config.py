"""Run configuration: one TOML file (``--config``) plus command-line overrides.

    [params]            # any SlamParams field, for every estimator
    association = "likelihood"
    min_likelihood = 0.001
    particles = 25

    [sensor]            # override the log's sensor constants (RangeBearingSensor fields)
    sigma_range = 200.0

    [motion]            # override the log's motion-model constants
    motion_factor = 0.35

    [estimators.ekf]    # per-estimator SlamParams overrides, on top of [params]
    association = "mahalanobis"

    [perturb]           # applied to the log before any estimator sees it
    clutter_rate = 0.0
    detection_probability = 1.0
    noise_scale = 1.0

    [metrics]
    map_gate = 300.0    # in the log's length unit; default 1.5 range sigmas

Every key is checked: an unknown key or a value of the wrong type is a ConfigError naming it.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from estimators import SlamParams
from estimators.models import RangeBearingSensor

from .errors import ConfigError

PARAM_TYPES: dict[str, tuple[type, ...]] = {
    "association": (str,), "min_likelihood": (float, int), "gate_probability": (float, int),
    "existence_counters": (bool,), "particles": (int,), "resampling": (str,),
    "resample_threshold": (float, int), "robust_kernel": (float, int), "options": (dict,),
}
CHOICES = {"association": ("likelihood", "mahalanobis"),
           "resampling": ("systematic", "multinomial", "stratified", "residual")}
PERTURB_KEYS = {"clutter_rate": (float, int), "detection_probability": (float, int),
                "noise_scale": (float, int)}
SECTIONS = ("params", "sensor", "motion", "estimators", "perturb", "metrics")


@dataclass
class RunConfig:
    params: dict[str, Any] = field(default_factory=dict)
    sensor: dict[str, float] = field(default_factory=dict)
    motion: dict[str, float] = field(default_factory=dict)
    estimators: dict[str, dict[str, Any]] = field(default_factory=dict)
    perturb: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    source: str = "<command line>"

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "source"}


def _check_params(source: str, prefix: str, table: dict[str, Any]) -> dict[str, Any]:
    for key, value in table.items():
        if key not in PARAM_TYPES:
            raise ConfigError(source, f"{prefix}.{key}",
                              f"unknown parameter; known: {', '.join(PARAM_TYPES)}")
        types = PARAM_TYPES[key]
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            raise ConfigError(source, f"{prefix}.{key}",
                              f"expected {' or '.join(t.__name__ for t in types)}, got {value!r}")
        if key in CHOICES and value not in CHOICES[key]:
            raise ConfigError(source, f"{prefix}.{key}", f"must be one of {CHOICES[key]}")
        if key == "particles" and value < 1:
            raise ConfigError(source, f"{prefix}.{key}", "must be at least 1")
        if key == "min_likelihood" and value <= 0:
            raise ConfigError(source, f"{prefix}.{key}", "must be positive")
    return dict(table)


def _check_numbers(source: str, prefix: str, table: Any, allowed: dict[str, tuple[type, ...]]
                   ) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(source, prefix, "must be a table")
    for key, value in table.items():
        if key not in allowed:
            raise ConfigError(source, f"{prefix}.{key}", f"unknown key; known: {', '.join(allowed)}")
        if isinstance(value, bool) or not isinstance(value, allowed[key]):
            raise ConfigError(source, f"{prefix}.{key}", f"expected a number, got {value!r}")
    return dict(table)


def load_config(path: str | Path | None) -> RunConfig:
    """Read and check a run configuration file (None: the empty configuration)."""
    if path is None:
        return RunConfig()
    path = Path(path)
    source = str(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(source, "<file>", "no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "<syntax>", str(exc)) from None
    for key in data:
        if key not in SECTIONS:
            raise ConfigError(source, key, f"unknown section; known: {', '.join(SECTIONS)}")
    cfg = RunConfig(source=source)
    cfg.params = _check_params(source, "params", data.get("params", {}))
    sensor_fields = {f.name: (float, int) for f in dataclasses.fields(RangeBearingSensor)}
    cfg.sensor = _check_numbers(source, "sensor", data.get("sensor", {}), sensor_fields)
    motion = data.get("motion", {})
    cfg.motion = _check_numbers(source, "motion", motion,
                                {k: (float, int) for k in (motion if isinstance(motion, dict) else {})})
    cfg.perturb = _check_numbers(source, "perturb", data.get("perturb", {}), PERTURB_KEYS)
    cfg.metrics = _check_numbers(source, "metrics", data.get("metrics", {}),
                                 {"map_gate": (float, int)})
    estimators = data.get("estimators", {})
    if not isinstance(estimators, dict):
        raise ConfigError(source, "estimators", "must be a table of [estimators.<name>] tables")
    for name, table in estimators.items():
        if not isinstance(table, dict):
            raise ConfigError(source, f"estimators.{name}", "must be a table")
        cfg.estimators[name] = _check_params(source, f"estimators.{name}", table)
    return cfg


def build_params(log: Any, cfg: RunConfig, estimator: str, **cli: Any) -> SlamParams:
    """The effective SlamParams of one estimator: log constants, then [sensor] / [motion],
    then [params], then [estimators.<name>], then command-line overrides (``cli``)."""
    sensor = dataclasses.replace(log.sensor, **cfg.sensor) if cfg.sensor else log.sensor
    motion = log.motion
    if cfg.motion:
        try:
            motion = dataclasses.replace(log.motion, **cfg.motion)
        except TypeError:
            known = [f.name for f in dataclasses.fields(log.motion)]
            bad = sorted(set(cfg.motion) - set(known))
            raise ConfigError(cfg.source, f"motion.{bad[0]}",
                              f"not a constant of {log.motion.name}; known: {', '.join(known)}"
                              ) from None
    overrides = {**cfg.params, **cfg.estimators.get(estimator, {}),
                 **{k: v for k, v in cli.items() if v is not None}}
    if "robust_kernel" in overrides and overrides["robust_kernel"] is not None:
        overrides["robust_kernel"] = float(overrides["robust_kernel"])
    params = SlamParams.from_log(log).replace(sensor=sensor, motion=motion)
    if sensor != log.sensor:
        # A density threshold means a Mahalanobis radius only together with its noise: keep the
        # log's radius when the noise changes (the peak density scales with 1 / sqrt(det Q)).
        scale = (log.sensor.sigma_range * log.sensor.sigma_bearing
                 / (sensor.sigma_range * sensor.sigma_bearing))
        params = params.replace(min_likelihood=params.min_likelihood * scale)
    return params.replace(**overrides)
