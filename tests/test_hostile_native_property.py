"""Property: a native log with hostile numbers is refused with one line, or every estimator
finishes with finite (or null) metrics.

Hypothesis writes small native logs (format in ``data/README.md``; 1 to 4 steps) whose values
are ordinary, then replaces a few of them, anywhere in the manifest or the tables, by extremes
(1e308, -1e300, 1e-300, 0, the format's bounds 1e9 and 1e-9 and just beyond them) or by any
finite double. ``read_native`` then either raises a LogFormatError naming the table and line
or a ConfigError naming the manifest key, in one line, or returns a log on which each estimator
(``comparisons.harness.compare``) ends "ok" or "failed: ..." and every metric is finite or null.
"""

from __future__ import annotations

import math
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from comparisons.errors import ConfigError, LogFormatError
from comparisons.harness import compare
from comparisons.logs.native import read_native
from estimators import ESTIMATORS

ALL_ESTIMATORS = ["deadreckoning", "fastslam", "fastslam2", "ekf", "gtsam"]
EXTREMES = (1e308, -1e308, 1e300, -1e300, 1e200, -1e200, 1e-300, -1e-300, 5e-324, 0.0, -0.0,
            1e9, -1e9, 999_999_999.5, 1.000000001e9, 1e-9, 0.99e-9, 1e5, -1e5)
# The GTSAM smoother's statuses of a kept but degraded estimate (estimators/gtsam_smoother.py).
GTSAM_DEGRADED = ("batch solve failed, iSAM2 estimate kept: ", "final marginals failed: ")
# One example: at most this long (a hang is a finding, not a slow test).
EXAMPLE_SECONDS = 20


def hostile() -> st.SearchStrategy[float]:
    return st.one_of(st.sampled_from(EXTREMES), st.floats(allow_nan=False, allow_infinity=False))


def fl(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def native_log(draw: st.DrawFn) -> tuple[dict[str, Any], dict[str, list[list[Any]]]]:
    """An ordinary native log: (manifest dict, table name -> rows)."""
    T = draw(st.integers(1, 4))
    L = draw(st.integers(0, 3))
    assoc = draw(st.booleans())
    truth_position, truth_heading = draw(st.booleans()), draw(st.booleans())
    if draw(st.booleans()):
        motion = {"model": "differential_drive", "wheel_gauge": draw(fl(1.0, 1e3)),
                  "motion_factor": draw(fl(0.0, 1.0)), "turn_factor": draw(fl(0.0, 1.0))}
        k = 2
    else:
        motion = {"model": "odometry_increment",
                  **{key: draw(fl(0.0, 0.5)) for key in ("k_along", "k_across", "k_turn",
                                                        "k_yaw_per_travel")},
                  "s_xy": draw(fl(0.0, 0.1)), "s_theta": draw(fl(0.0, 0.1))}
        k = 3
    sensor = {"offset": draw(fl(-1.0, 1.0)), "sigma_range": draw(fl(0.01, 10.0)),
              "sigma_bearing": draw(fl(0.01, 1.0))}
    if draw(st.booleans()):
        sensor["max_range"] = draw(fl(1.0, 100.0))
    steps = [[i, 0.1 * i, *[draw(fl(-10.0, 10.0)) for _ in range(k)]] for i in range(T)]
    observations = []
    for i in range(T):
        for _ in range(draw(st.integers(0, 3))):
            row = [i, draw(fl(0.0, 50.0)), draw(fl(-math.pi, math.pi))]
            if assoc:
                row.append(draw(st.sampled_from([-2, -1, *range(L)])))
            observations.append(row)
    truth = [[i, draw(fl(-100.0, 100.0)) if truth_position else math.nan,
              draw(fl(-100.0, 100.0)) if truth_position else math.nan,
              draw(fl(-math.pi, math.pi)) if truth_heading else math.nan] for i in range(T)]
    landmarks = [[i, draw(fl(-100.0, 100.0)), draw(fl(-100.0, 100.0))] for i in range(L)]
    files = {"steps": "steps.txt", "observations": "observations.txt", "truth": "truth.txt"}
    counts = {"steps": T, "observations": len(observations)}
    if L:
        files["landmarks"] = "landmarks.txt"
        counts["landmarks"] = L
    manifest: dict[str, Any] = {
        "format": "slam-compare-log", "version": 1, "name": "hostile", "length_unit": "m",
        "truth_point": draw(st.sampled_from(["centre", "sensor"])),
        "counts": counts, "files": files,
        "truth": {"position": truth_position, "heading": truth_heading, "associations": assoc},
        "motion": motion, "sensor": sensor,
    }
    if draw(st.booleans()):
        manifest["min_likelihood"] = draw(fl(1e-6, 1.0))
    if draw(st.booleans()):
        manifest["start"] = {"pose": [draw(fl(-10.0, 10.0)), draw(fl(-10.0, 10.0)),
                                      draw(fl(-math.pi, math.pi))]}
        if draw(st.booleans()):
            diag = [draw(fl(1e-6, 1.0)) for _ in range(3)]
            manifest["start"]["cov"] = [[diag[r] if r == c else 0.0 for c in range(3)]
                                        for r in range(3)]
    tables = {"steps": steps, "observations": observations, "truth": truth}
    if L:
        tables["landmarks"] = landmarks
    return manifest, tables


def numeric_slots(manifest: dict[str, Any], tables: dict[str, list[list[Any]]]) -> list[tuple]:
    """Every float value of the log: ("manifest", key path) or (table, row, column)."""
    slots: list[tuple] = []

    def walk(node: Any, path: tuple) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, (*path, key))
        elif isinstance(node, list):
            for i, value in enumerate(node):
                walk(value, (*path, i))
        elif isinstance(node, float):
            slots.append(("manifest", path))

    walk(manifest, ())
    for name, rows in tables.items():
        for r, row in enumerate(rows):
            for c, value in enumerate(row):
                if isinstance(value, float) and not math.isnan(value):
                    slots.append((name, r, c))
    return slots


def set_slot(manifest: dict[str, Any], tables: dict[str, list[list[Any]]], slot: tuple,
             value: float) -> None:
    if slot[0] == "manifest":
        node = manifest
        for key in slot[1][:-1]:
            node = node[key]
        node[slot[1][-1]] = value
    else:
        tables[slot[0]][slot[1]][slot[2]] = value


def write_log(folder: Path, manifest: dict[str, Any], tables: dict[str, list[list[Any]]]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "manifest.toml").write_text(tomli_w.dumps(manifest), encoding="utf-8")
    for name, rows in tables.items():
        lines = [" ".join(repr(v) for v in row) for row in rows]
        (folder / f"{name}.txt").write_text("\n".join(["# header", *lines]) + "\n",
                                            encoding="utf-8")


def numbers(node: Any, path: str = "") -> list[tuple[str, float]]:
    """Every float in a metrics entry (nested dicts and lists), with where it is."""
    if isinstance(node, dict):
        return [x for key, value in node.items() for x in numbers(value, f"{path}.{key}")]
    if isinstance(node, list | tuple):
        return [x for i, value in enumerate(node) for x in numbers(value, f"{path}[{i}]")]
    if isinstance(node, float | np.floating):
        return [(path, float(node))]
    return []


class Hang(BaseException):
    """Not an Exception: the runner records an estimator's exceptions as failures, a hang must
    end the test."""


def _alarm(signum: int, frame: Any) -> None:
    raise Hang(f"an example took longer than {EXAMPLE_SECONDS} s")


@pytest.mark.slow
@settings(max_examples=400, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(base=native_log(), data=st.data())
def test_hostile_native_log_is_refused_in_one_line_or_every_estimator_finishes(
        tmp_path_factory, base, data):
    manifest, tables = base
    slots = numeric_slots(manifest, tables)
    for slot in data.draw(st.lists(st.sampled_from(slots), max_size=3), label="slots"):
        set_slot(manifest, tables, slot, data.draw(hostile(), label=str(slot)))
    folder = tmp_path_factory.mktemp("log")
    write_log(folder, manifest, tables)

    try:
        log = read_native(folder)
    except LogFormatError as exc:
        text = str(exc)
        assert "\n" not in text and "np." not in text, text
        assert exc.path.parent == folder and exc.line is not None, text  # names table and line
        assert text.startswith(f"{exc.path}:{exc.line}: ")
        event(f"refused: {exc.path.name}")
        return
    except ConfigError as exc:
        text = str(exc)
        assert "\n" not in text and "np." not in text, text
        assert exc.source == str(folder / "manifest.toml") and exc.key, text
        assert text.startswith(f"{exc.source}: {exc.key}: ")
        event(f"refused: {exc.key}")
        return

    names = [n for n in ALL_ESTIMATORS if n in ESTIMATORS]
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(EXAMPLE_SECONDS)
    try:
        result = compare(log, estimators=names, seed=0, seeds=1, progress=False)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert list(result.metrics) == names
    for name, m in result.metrics.items():
        status = m["status"]
        assert "\n" not in status
        if name == "gtsam" and status.startswith(GTSAM_DEGRADED):
            event(f"{name}: degraded")  # its estimate is kept and scored
        else:
            # "failed: <where>: ..." from the runner; the GTSAM smoother words its own
            # failures "failed at step k: ..."
            assert status == "ok" or status.startswith("failed"), (name, status)
            event(f"{name}: {'ok' if status == 'ok' else 'failed'}")
        bad = [(where, v) for where, v in numbers(m) if not math.isfinite(v)]
        assert not bad, (name, status, bad)
