"""Every input file's schema: the same rule gives the same one-line error wherever a value comes
from (scenario, native manifest, sensor built in code, run-config override, sweep, perturbation)."""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from pydantic import ValidationError

from comparisons.errors import ConfigError
from comparisons.logs.native import read_native, write_native
from comparisons.perturb import PerturbSettings, perturb
from comparisons.schema import check, replaced
from comparisons.simulator import simulate
from comparisons.simulator.scenario import SCENARIO_DIR, parse_scenario
from comparisons.sweep.config import parse_sweep
from estimators.models import RangeBearingSensor

ARENA = tomllib.loads((SCENARIO_DIR / "arena.toml").read_text())
SENSOR = {"offset": 30.0, "sigma_range": 200.0, "sigma_bearing": 0.26}


def scenario_with(section: str, **values: Any) -> dict[str, Any]:
    data = copy.deepcopy(ARENA)
    (data if section == "top" else data[section]).update(values)
    return data


@pytest.fixture(scope="module")
def small_log():
    data = scenario_with("top", steps=30)
    return simulate(parse_scenario(data, "small"), np.random.default_rng(3))


@pytest.fixture
def manifest(tmp_path: Path, small_log) -> tuple[Path, dict[str, Any]]:
    folder = write_native(small_log, tmp_path / "log")
    return folder, tomllib.loads((folder / "manifest.toml").read_text())


def read_edited(folder: Path, data: dict[str, Any]) -> None:
    (folder / "manifest.toml").write_text(tomli_w.dumps(data))
    read_native(folder)


def sweep(**sweep: Any) -> dict[str, Any]:
    base = {"name": "t", "seeds": 1, "estimators": ["deadreckoning"],
            "logs": [{"scenario": "arena"}]}
    base.update(sweep)
    return {"sweep": base}


# ----------------------------------------------------------------- field of view


@pytest.mark.parametrize(("low", "high"), [(1.0, -1.0), (0.5, 0.5), (-4.0, 1.0)])
@pytest.mark.parametrize("where", ["scenario", "manifest", "sensor", "run config"])
def test_bad_field_of_view_is_rejected_everywhere(where, low, high, manifest):
    if where == "sensor":
        with pytest.raises(ValidationError):
            RangeBearingSensor(**SENSOR, fov_min=low, fov_max=high)
        return
    with pytest.raises(ConfigError) as info:
        if where == "scenario":
            parse_scenario(scenario_with("sensor", fov_min_deg=math.degrees(low),
                                         fov_max_deg=math.degrees(high)), "s.toml")
        elif where == "manifest":
            folder, data = manifest
            data["sensor"].update(fov_min=low, fov_max=high)
            read_edited(folder, data)
        else:
            replaced(RangeBearingSensor(**SENSOR), {"fov_min": low, "fov_max": high}, "run.toml",
                     ["sensor"])
    expected = "sensor.fov_min_deg" if where == "scenario" else "sensor.fov_min"
    assert info.value.key == expected
    assert f": {expected}: " in str(info.value)


# ----------------------------------------------------------------- noise sigmas


@pytest.mark.parametrize("sigma", [math.nan, 0.0, 1e-300, 1e300, -200.0, math.inf])
@pytest.mark.parametrize("where", ["scenario", "manifest", "sensor", "run config"])
def test_bad_sigma_range_is_rejected_everywhere(where, sigma, manifest):
    if where == "sensor":
        with pytest.raises(ValidationError) as err:
            RangeBearingSensor(**{**SENSOR, "sigma_range": sigma})
        assert err.value.errors()[0]["loc"] == ("sigma_range",)
        return
    with pytest.raises(ConfigError) as info:
        if where == "scenario":
            parse_scenario(scenario_with("sensor", sigma_range=sigma), "s.toml")
        elif where == "manifest":
            folder, data = manifest
            data["sensor"]["sigma_range"] = sigma
            read_edited(folder, data)
        else:
            replaced(RangeBearingSensor(**SENSOR), {"sigma_range": sigma}, "run.toml",
                     ["sensor"])
    assert info.value.key == "sensor.sigma_range"


def test_sigma_range_inside_the_bounds_is_accepted(manifest):
    for sigma in (1e-9, 1e-3, 1e9):
        assert RangeBearingSensor(**{**SENSOR, "sigma_range": sigma}).sigma_range == sigma
    folder, data = manifest
    data["sensor"]["sigma_range"] = 1e-3
    read_edited(folder, data)


# ----------------------------------------------------------------- detection probability


def test_detection_probability_zero_is_accepted_by_perturb_and_sweep(small_log):
    assert small_log.num_observations > 0
    out = perturb(small_log, np.random.default_rng(0), detection_probability=0.0)
    assert out.num_observations == 0
    cells = parse_sweep(sweep(grid={"detection_probability": [0, 0.5, 1]}), "s.toml").logs[0].cells
    assert [c["detection_probability"] for c in cells] == [0.0, 0.5, 1.0]
    assert check(PerturbSettings, {"detection_probability": 0}, "run.toml").detection_probability == 0


@pytest.mark.parametrize("where", ["perturb", "sweep", "run config"])
@pytest.mark.parametrize("value", [1.5, -0.1, math.nan])
def test_detection_probability_outside_zero_one_is_rejected(where, value, small_log):
    with pytest.raises(ConfigError) as info:
        if where == "perturb":
            perturb(small_log, np.random.default_rng(0), detection_probability=value)
        elif where == "sweep":
            parse_sweep(sweep(grid={"detection_probability": [1.0, value]}), "s.toml")
        else:
            check(PerturbSettings, {"detection_probability": value}, "run.toml", ["perturb"])
    assert info.value.key == {"perturb": "detection_probability",
                              "sweep": "sweep.grid.detection_probability",
                              "run config": "perturb.detection_probability"}[where]


@pytest.mark.parametrize(("key", "value"), [("clutter_rate", 2e4), ("clutter_rate", -1.0),
                                            ("noise_scale", 2e6), ("noise_scale", 0.5)])
def test_perturbation_bounds_are_one_rule(key, value, small_log):
    with pytest.raises(ConfigError) as a:
        perturb(small_log, np.random.default_rng(0), **{key: value})
    with pytest.raises(ConfigError) as b:
        parse_sweep(sweep(grid={key: [value]}), "s.toml")
    assert a.value.key == key and b.value.key == f"sweep.grid.{key}"
    assert str(a.value).split(": ", 2)[2] == str(b.value).split(": ", 2)[2].removesuffix(
        " (item 1)")


# ----------------------------------------------------------------- unknown keys


@pytest.mark.parametrize(("section", "key"), [("top", "colour"), ("sensor", "sigma_rnage"),
                                              ("robot", "wheels"), ("path", "loops"),
                                              ("world", "trees"), ("motion", "wheel_gage")])
def test_unknown_scenario_key(section, key):
    with pytest.raises(ConfigError) as info:
        parse_scenario(scenario_with(section, **{key: 1.0}), "s.toml")
    dotted = key if section == "top" else f"{section}.{key}"
    assert info.value.key == dotted
    assert "unknown" in str(info.value)


@pytest.mark.parametrize("table", [None, "counts", "files", "truth", "motion", "sensor", "start"])
def test_unknown_manifest_key(table, manifest):
    folder, data = manifest
    (data if table is None else data[table])["colour"] = 1
    with pytest.raises(ConfigError) as info:
        read_edited(folder, data)
    assert info.value.key == ("colour" if table is None else f"{table}.colour")
    assert "unknown" in str(info.value)


@pytest.mark.parametrize(("data", "key"), [
    ({"sweep": {"name": "t", "logs": [{"scenario": "arena"}]}, "colour": 1}, "colour"),
    (sweep(colour=1), "sweep.colour"),
    (sweep(logs=[{"scenario": "arena", "colour": 1}]), "sweep.logs[0].colour"),
    (sweep(grid={"colour": [1]}), "sweep.grid.colour"),
    (sweep(grid=[{"clutter_rate": [1]}, {"colour": [1]}]), "sweep.grid[1].colour"),
])
def test_unknown_sweep_key(data, key):
    with pytest.raises(ConfigError) as info:
        parse_sweep(data, "s.toml")
    assert info.value.key == key
    assert str(info.value).startswith(f"s.toml: {key}: unknown")


def test_unknown_perturbation_and_sensor_keys():
    with pytest.raises(ConfigError) as info:
        check(PerturbSettings, {"clutter": 1.0}, "run.toml", ["perturb"])
    assert info.value.key == "perturb.clutter"
    assert "known: clutter_rate, detection_probability, noise_scale" in str(info.value)
    with pytest.raises(ConfigError) as info:
        replaced(RangeBearingSensor(**SENSOR), {"sigma": 1.0}, "run.toml", ["sensor"])
    assert info.value.key == "sensor.sigma"
    with pytest.raises(TypeError):  # the standard dataclass contract for a wrong name
        dataclasses.replace(RangeBearingSensor(**SENSOR), sigma=1.0)
