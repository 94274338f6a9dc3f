"""Scenarios: TOML files that describe a simulated world, a path, a robot and a sensor.

The shipped scenarios live in ``data/scenarios/<name>.toml``; a user copies one and edits it. The
schema is documented in ``data/README.md`` and in the shipped files' comments. Lengths are in the
scenario's ``length_unit``; angles in the file are in degrees (keys ending in ``_deg``) and are
converted to radians here. Every problem is a :class:`ConfigError` naming the file and the key.

A scenario may name another one as ``base`` (a shipped name or a path relative to the file):
its tables are merged key by key under the file's own values, so ``clutter.toml`` is the arena
with a higher clutter rate.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, Field, model_validator
from pydantic_core import PydanticCustomError

from comparisons.errors import ConfigError
from comparisons.schema import check
from estimators.calibration import MOTION_PARAMETERS, SENSOR_PARAMETERS
from estimators.fields import (
    STRICT,
    Count,
    Flag,
    FloatArray,
    Length,
    Magnitude,
    Name,
    NonNegative,
    Number,
    Positive,
    Sigma,
    error_at,
    ordered,
)
from estimators.models import MotionModel, RangeBearingSensor
from estimators.models.motion import MotionSpec

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "data" / "scenarios"
# The simulated log of `slam-compare run`, `validate-ekf` and `simulate` when none is named.
DEFAULT_SCENARIO = "arena"
MAX_BASE_DEPTH = 8
# Bounds of the simulator's own clutter: beyond 1e4 false detections per step a run is a
# benchmark of the association, not a scenario.
CLUTTER_RATE_MAX = 1e4


# Angles in the file are in degrees.
Degrees = Annotated[Number, Field(ge=-180.0, le=180.0)]
# An injected calibration error: a scale factor within a factor of 2 of nominal, a bearing offset
# within 45 deg (beyond that the sensor is mounted differently, not miscalibrated).
CalibrationScale = Annotated[Number, Field(gt=0.5, lt=2.0)]
DetectionProbability = Annotated[Number, Field(gt=0.0, le=1.0)]
ClutterRate = Annotated[NonNegative, Field(le=CLUTTER_RATE_MAX)]


class SensorTable(BaseModel):
    """``[sensor]``: the sensor's constants (angles in degrees) and the simulator's detection
    model."""

    model_config = STRICT
    offset: Magnitude
    sigma_range: Sigma
    sigma_bearing_deg: Annotated[Sigma, Field(le=180.0)]
    fov_min_deg: Degrees = -180.0
    fov_max_deg: Degrees = 180.0
    min_range: NonNegative = 0.0
    max_range: Length
    detection_probability: DetectionProbability
    clutter_rate: ClutterRate

    @model_validator(mode="after")
    def _limits(self) -> SensorTable:
        ordered("fov_min_deg", self.fov_min_deg, "fov_max_deg", self.fov_max_deg)
        if not self.max_range > self.min_range:
            raise error_at("max_range", f"must be > min_range ({self.min_range!r}), "
                           f"got {self.max_range!r}")
        return self

    def sensor(self) -> RangeBearingSensor:
        return RangeBearingSensor(offset=self.offset, sigma_range=self.sigma_range,
                                  sigma_bearing=math.radians(self.sigma_bearing_deg),
                                  fov_min=math.radians(self.fov_min_deg),
                                  fov_max=math.radians(self.fov_max_deg),
                                  max_range=self.max_range)


class RobotTable(BaseModel):
    """``[robot]``: start and the path controller's settings."""

    model_config = STRICT
    start: FloatArray(2)
    start_heading_deg: Number
    speed: Length
    max_turn_deg: Annotated[Number, Field(gt=0.0, le=180.0)]
    turn_gain: Positive = 1.0
    waypoint_radius: Length


class PathTable(BaseModel):
    """``[path]``: the waypoints, driven in order."""

    model_config = STRICT
    waypoints: FloatArray(None, 2, min_rows=1)
    loop: Flag = True


class RandomTable(BaseModel):
    """``[world.random]``: a random landmark layout."""

    model_config = STRICT
    count: Count
    bounds: FloatArray(4)
    min_spacing: NonNegative
    clearance: NonNegative = 0.0

    @model_validator(mode="after")
    def _bounds(self) -> RandomTable:
        b = self.bounds
        if not (b[0] < b[2] and b[1] < b[3]):
            raise error_at("bounds", "must be [xmin, ymin, xmax, ymax] with xmin < xmax and "
                           "ymin < ymax")
        return self


class WorldTable(BaseModel):
    """``[world]``: listed landmarks, a random layout, or both."""

    model_config = STRICT
    landmarks: FloatArray(None, 2, min_rows=1) | None = None
    random: RandomTable | None = None

    @model_validator(mode="after")
    def _some_landmarks(self) -> WorldTable:
        if self.landmarks is None and self.random is None:
            raise error_at("landmarks", "missing key: give landmarks = [[x, y], ...] or a "
                           "[world.random] table")
        return self


class CalibrationTable(BaseModel):
    """``[calibration]``: calibration errors of the simulated robot (``estimators/calibration.py``
    defines each parameter). The log's written constants stay nominal; the true motion is the
    motion model applied to the calibrated control, the observations are the calibrated
    measurement model's. Only the motion model's own parameters may be set."""

    model_config = STRICT
    travel_scale: CalibrationScale = 1.0
    left_scale: CalibrationScale = 1.0
    right_scale: CalibrationScale = 1.0
    wheel_gauge: CalibrationScale = 1.0
    translation_scale: CalibrationScale = 1.0
    yaw_rate_scale: CalibrationScale = 1.0
    range_scale: CalibrationScale = 1.0
    range_offset: Magnitude = 0.0
    bearing_offset_deg: Annotated[Number, Field(ge=-45.0, le=45.0)] = 0.0

    def values(self, motion: MotionModel) -> dict[str, float]:
        """{parameter: true value} (radians for the bearing offset) of the motion model's and
        the sensor's parameters; an error at the key of another model's parameter that is set."""
        own = (*MOTION_PARAMETERS.get(motion.name, ()), *SENSOR_PARAMETERS)
        out: dict[str, float] = {}
        for key in self.model_fields_set:
            name = "bearing_offset" if key == "bearing_offset_deg" else key
            if name not in own:
                raise error_at(key, f"not a parameter of the {motion.name} motion model")
        for name in own:
            if name == "bearing_offset":
                out[name] = math.radians(self.bearing_offset_deg)
            else:
                out[name] = float(getattr(self, name))
        return out


class ScenarioFile(BaseModel):
    """A scenario file after ``base`` merging (the schema in ``data/README.md``)."""

    model_config = STRICT
    base: Name | None = None
    name: Name
    description: str = ""
    length_unit: Name
    steps: Count
    dt: Positive = 1.0
    min_likelihood: Positive | None = None
    motion: MotionSpec
    sensor: SensorTable
    robot: RobotTable
    path: PathTable
    world: WorldTable
    calibration: CalibrationTable | None = None

    @model_validator(mode="after")
    def _calibration_of_the_model(self) -> ScenarioFile:
        if self.calibration is not None:
            try:
                self.calibration.values(self.motion)
            except PydanticCustomError as exc:
                at = (exc.context or {}).get("at", ())
                raise error_at(["calibration", *at], exc.message()) from None
        return self


@dataclass(frozen=True)
class RandomLayout:
    """Landmarks drawn uniformly in ``bounds`` (xmin, ymin, xmax, ymax), at least ``min_spacing``
    apart and at least ``clearance`` away from the waypoint path."""

    count: int
    bounds: tuple[float, float, float, float]
    min_spacing: float
    clearance: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Angles in radians.

    motion, sensor: the models the log is generated with (and that it declares to estimators).
    min_range: landmarks nearer than this are not seen; clutter is drawn in [min_range, max_range].
    detection_probability: chance that a landmark in range and field of view is detected.
    clutter_rate: mean number of false detections per step (Poisson).
    start (3,): the true (and declared) start pose of the robot centre.
    speed: commanded travel per step; max_turn: largest commanded turn per step (rad);
    turn_gain: commanded turn = clip(turn_gain * heading error, +-max_turn);
    waypoint_radius: a waypoint counts as reached within this distance.
    waypoints (W, 2), loop: the path (loop: after the last waypoint, go back to the first).
    landmarks (L0, 2): listed landmarks; layout: an optional random layout added after them.
    calibration: the true calibration {parameter: value} (``[calibration]``); None: nominal.
    """

    name: str
    description: str
    length_unit: str
    steps: int
    dt: float
    min_likelihood: float | None
    motion: MotionModel
    sensor: RangeBearingSensor
    min_range: float
    detection_probability: float
    clutter_rate: float
    start: np.ndarray
    speed: float
    max_turn: float
    turn_gain: float
    waypoint_radius: float
    waypoints: np.ndarray
    loop: bool
    landmarks: np.ndarray
    layout: RandomLayout | None
    source: str = "<scenario>"
    calibration: dict[str, float] | None = None


def scenario_names() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _resolve(name_or_path: str | Path, relative_to: Path | None = None) -> Path:
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or "\\" in text:
        path = Path(text)
        if not path.is_absolute() and relative_to is not None:
            path = relative_to / path
        return path
    path = SCENARIO_DIR / f"{text}.toml"
    if not path.is_file():
        raise ConfigError(text, "scenario", f"no shipped scenario of that name; known: "
                          f"{', '.join(scenario_names())} (or give a .toml file)")
    return path


def _read_toml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(path, "scenario", "file not found")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "toml", f"invalid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "toml", f"not a text file ({exc.reason})") from None


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _load_raw(path: Path, depth: int = 0) -> dict[str, Any]:
    data = _read_toml(path)
    base = data.get("base")
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(path, "base", f"must be a scenario name or file, got {base!r}")
    if depth >= MAX_BASE_DEPTH:
        raise ConfigError(path, "base", "too many nested bases (a cycle?)")
    parent = _load_raw(_resolve(base, path.parent), depth + 1)
    parent.pop("base", None)
    return _merge(parent, data)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (``arena``, ``dense``, ``clutter``, ``large``) or a TOML file."""
    path = _resolve(name_or_path)
    return parse_scenario(_load_raw(path), source=str(path))


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a scenario's TOML data (after ``base`` merging) into a :class:`Scenario`."""
    f = check(ScenarioFile, data, source)
    sen, rob, world = f.sensor, f.robot, f.world
    layout = None
    if world.random is not None:
        r = world.random
        layout = RandomLayout(r.count, tuple(float(b) for b in r.bounds),  # type: ignore[arg-type]
                              r.min_spacing, r.clearance)
    landmarks = world.landmarks if world.landmarks is not None else np.zeros((0, 2))
    start = np.array([*rob.start, math.radians(rob.start_heading_deg)])
    start[2] = (start[2] + math.pi) % (2 * math.pi) - math.pi
    return Scenario(
        name=f.name, description=f.description, length_unit=f.length_unit, steps=f.steps,
        dt=f.dt, min_likelihood=f.min_likelihood, motion=f.motion, sensor=sen.sensor(),
        min_range=sen.min_range, detection_probability=sen.detection_probability,
        clutter_rate=sen.clutter_rate, start=start, speed=rob.speed,
        max_turn=math.radians(rob.max_turn_deg), turn_gain=rob.turn_gain,
        waypoint_radius=rob.waypoint_radius, waypoints=f.path.waypoints, loop=f.path.loop,
        landmarks=landmarks, layout=layout, source=source,
        calibration=None if f.calibration is None else f.calibration.values(f.motion))
