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
from typing import Any

import numpy as np

from comparisons.errors import ConfigError
from estimators.models import MotionModel, RangeBearingSensor, motion_model_from_dict
from estimators.models.motion import motion_spec_problem

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "data" / "scenarios"

# The schema: section -> key -> (kind, required). Kinds are checked by _Checker.value.
SCHEMA: dict[str, dict[str, tuple[str, bool]]] = {
    "": {"base": ("str", False), "name": ("str", True), "description": ("str", False),
         "length_unit": ("str", True), "steps": ("int", True), "dt": ("float", False),
         "min_likelihood": ("float", False)},
    "sensor": {"offset": ("float", True), "sigma_range": ("float", True),
               "sigma_bearing_deg": ("float", True), "fov_min_deg": ("float", False),
               "fov_max_deg": ("float", False), "min_range": ("float", False),
               "max_range": ("float", True), "detection_probability": ("float", True),
               "clutter_rate": ("float", True)},
    "robot": {"start": ("point", True), "start_heading_deg": ("float", True),
              "speed": ("float", True), "max_turn_deg": ("float", True),
              "turn_gain": ("float", False), "waypoint_radius": ("float", True)},
    "path": {"waypoints": ("points", True), "loop": ("bool", False)},
    "world": {"landmarks": ("points", False), "random": ("table", False)},
    "world.random": {"count": ("int", True), "bounds": ("bounds", True),
                     "min_spacing": ("float", True), "clearance": ("float", False)},
}
SECTIONS = ("motion", "sensor", "robot", "path", "world")
MAX_BASE_DEPTH = 8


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


class _Checker:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.source, key, message)

    def table(self, data: dict[str, Any], section: str) -> dict[str, Any]:
        """The keys of one section, checked against SCHEMA (unknown, missing, type)."""
        schema = SCHEMA[section]
        prefix = f"{section}." if section else ""
        for key in data:
            if key not in schema and not (section == "" and key in SECTIONS):
                known = list(schema) + (list(SECTIONS) if section == "" else [])
                raise self.fail(prefix + key, f"unknown key; known: {', '.join(known)}")
        out = {}
        for key, (kind, required) in schema.items():
            if key not in data:
                if required:
                    raise self.fail(prefix + key, "missing key")
                continue
            out[key] = self.value(prefix + key, data[key], kind)
        return out

    def value(self, key: str, value: Any, kind: str) -> Any:
        if kind == "str":
            if not isinstance(value, str) or not value:
                raise self.fail(key, f"must be a non-empty string, got {value!r}")
            return value
        if kind == "bool":
            if not isinstance(value, bool):
                raise self.fail(key, f"must be true or false, got {value!r}")
            return value
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.fail(key, f"must be an integer, got {value!r}")
            return value
        if kind == "float":
            if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
                raise self.fail(key, f"must be a number, got {value!r}")
            return float(value)
        if kind == "table":
            if not isinstance(value, dict):
                raise self.fail(key, f"must be a table, got {value!r}")
            return value
        if kind in ("point", "bounds"):
            n = 2 if kind == "point" else 4
            arr = self.numbers(key, value)
            if arr.shape != (n,):
                raise self.fail(key, f"must be a list of {n} numbers, got {value!r}")
            return arr
        if kind == "points":
            arr = self.numbers(key, value)
            if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) == 0:
                raise self.fail(key, "must be a non-empty list of [x, y] pairs")
            return arr
        raise AssertionError(kind)

    def numbers(self, key: str, value: Any) -> np.ndarray:
        def ok(v: Any) -> bool:
            if isinstance(v, list):
                return all(ok(x) for x in v)
            return isinstance(v, int | float) and not isinstance(v, bool)

        if not isinstance(value, list) or not ok(value):
            raise self.fail(key, f"must be a list of numbers, got {value!r}")
        try:
            arr = np.array(value, dtype=float)
        except ValueError:
            raise self.fail(key, "rows must all have the same length") from None
        if not np.all(np.isfinite(arr)):
            raise self.fail(key, "values must be finite")
        return arr

    def require(self, condition: bool, key: str, message: str) -> None:
        if not condition:
            raise self.fail(key, message)


def _motion(c: _Checker, spec: Any) -> MotionModel:
    if not isinstance(spec, dict):
        raise c.fail("motion", "must be a table")
    values = dict(spec)
    for key, value in spec.items():
        if key != "model":
            values[key] = c.value(f"motion.{key}", value, "float")  # a type error names the key
    problem = motion_spec_problem(values)
    if problem is not None:
        raise c.fail(*problem)
    return motion_model_from_dict(values)


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a scenario's TOML data (after ``base`` merging) into a :class:`Scenario`."""
    c = _Checker(source)
    top = c.table(data, "")
    for section in SECTIONS:
        if section not in data:
            raise c.fail(section, "missing table")
        if not isinstance(data[section], dict):
            raise c.fail(section, "must be a table")
    sen = c.table(data["sensor"], "sensor")
    rob = c.table(data["robot"], "robot")
    path = c.table(data["path"], "path")
    world = c.table(data["world"], "world")
    motion = _motion(c, data["motion"])

    c.require(top["steps"] >= 1, "steps", f"must be >= 1, got {top['steps']}")
    dt = top.get("dt", 1.0)
    c.require(math.isfinite(dt) and dt > 0, "dt", f"must be > 0, got {dt}")
    min_lik = top.get("min_likelihood")
    if min_lik is not None:
        c.require(math.isfinite(min_lik) and min_lik > 0, "min_likelihood", "must be > 0")

    for key in ("sigma_range", "sigma_bearing_deg"):
        c.require(math.isfinite(sen[key]) and sen[key] > 0, f"sensor.{key}",
                  f"must be > 0, got {sen[key]}")
    c.require(math.isfinite(sen["offset"]), "sensor.offset", "must be finite")
    fov_min = sen.get("fov_min_deg", -180.0)
    fov_max = sen.get("fov_max_deg", 180.0)
    c.require(-180.0 <= fov_min < fov_max <= 180.0, "sensor.fov_min_deg",
              f"need -180 <= fov_min_deg < fov_max_deg <= 180, got {fov_min}, {fov_max}")
    min_range = sen.get("min_range", 0.0)
    c.require(math.isfinite(min_range) and min_range >= 0, "sensor.min_range", "must be >= 0")
    c.require(math.isfinite(sen["max_range"]) and sen["max_range"] > min_range,
              "sensor.max_range", f"must be finite and > min_range, got {sen['max_range']}")
    p_d = sen["detection_probability"]
    c.require(0.0 < p_d <= 1.0, "sensor.detection_probability", f"must be in (0, 1], got {p_d}")
    rate = sen["clutter_rate"]
    c.require(math.isfinite(rate) and rate >= 0, "sensor.clutter_rate", f"must be >= 0, got {rate}")

    c.require(rob["speed"] > 0 and math.isfinite(rob["speed"]), "robot.speed", "must be > 0")
    c.require(0 < rob["max_turn_deg"] <= 180, "robot.max_turn_deg", "must be in (0, 180]")
    gain = rob.get("turn_gain", 1.0)
    c.require(math.isfinite(gain) and gain > 0, "robot.turn_gain", "must be > 0")
    c.require(math.isfinite(rob["waypoint_radius"]) and rob["waypoint_radius"] > 0,
              "robot.waypoint_radius", "must be > 0")
    c.require(math.isfinite(rob["start_heading_deg"]), "robot.start_heading_deg",
              "must be finite")

    layout = None
    if "random" in world:
        r = c.table(world["random"], "world.random")
        bounds = r["bounds"]
        c.require(bounds[0] < bounds[2] and bounds[1] < bounds[3], "world.random.bounds",
                  "must be [xmin, ymin, xmax, ymax] with xmin < xmax and ymin < ymax")
        c.require(r["count"] >= 1, "world.random.count", "must be >= 1")
        c.require(r["min_spacing"] >= 0, "world.random.min_spacing", "must be >= 0")
        clearance = r.get("clearance", 0.0)
        c.require(clearance >= 0, "world.random.clearance", "must be >= 0")
        layout = RandomLayout(r["count"], tuple(float(b) for b in bounds),  # type: ignore[arg-type]
                              r["min_spacing"], clearance)
    landmarks = world.get("landmarks", np.zeros((0, 2)))
    c.require(len(landmarks) > 0 or layout is not None, "world.landmarks",
              "missing key: give landmarks = [[x, y], ...] or a [world.random] table")

    sensor = RangeBearingSensor(offset=sen["offset"], sigma_range=sen["sigma_range"],
                                sigma_bearing=math.radians(sen["sigma_bearing_deg"]),
                                fov_min=math.radians(fov_min), fov_max=math.radians(fov_max),
                                max_range=sen["max_range"])
    start = np.array([*rob["start"], math.radians(rob["start_heading_deg"])])
    start[2] = (start[2] + math.pi) % (2 * math.pi) - math.pi
    return Scenario(
        name=top["name"], description=top.get("description", ""),
        length_unit=top["length_unit"], steps=top["steps"], dt=dt, min_likelihood=min_lik,
        motion=motion, sensor=sensor, min_range=min_range, detection_probability=p_d,
        clutter_rate=rate, start=start, speed=rob["speed"],
        max_turn=math.radians(rob["max_turn_deg"]), turn_gain=gain,
        waypoint_radius=rob["waypoint_radius"], waypoints=path["waypoints"],
        loop=path.get("loop", True), landmarks=landmarks, layout=layout, source=source)
