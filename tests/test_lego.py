"""The Lego reader, cylinder detection and dead reckoning on the real log; corrupted logs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from comparisons.errors import LogFormatError
from comparisons.logs import read_log
from comparisons.logs.cylinders import CylinderDetector, beam_angle
from comparisons.logs.lego import read_lego
from comparisons.metrics import ate
from comparisons.runner import run_estimator
from estimators import DeadReckoningParams
from estimators.models import inverse_measurement


def test_lego_log_reads_278_steps(lego_log):
    assert lego_log.num_steps == 278
    assert lego_log.length_unit == "mm"
    assert lego_log.truth_point == "sensor"
    assert lego_log.controls.shape == (278, 2)
    assert np.all(lego_log.controls[0] == 0)
    assert len(lego_log.landmarks) == 6
    # 76 steps without wheel motion, as the issue states for this log
    assert int(np.sum(np.all(lego_log.controls == 0, axis=1))) == 76
    # the lecture's start pose (1850, 1897, 213 deg) is the scanner's: the robot centre starts
    # 30 mm behind it, and its scanner point is the reference's first position
    x, y, heading = lego_log.start_pose
    assert heading == pytest.approx(np.radians(213.0))
    assert np.allclose([x + 30.0 * np.cos(heading), y + 30.0 * np.sin(heading)], [1850.0, 1897.0])
    assert np.allclose(lego_log.truth_xy[0], [1850.0, 1897.0])


def test_dead_reckoning_ate_matches_lecture(lego_log):
    trace = run_estimator(lego_log, "deadreckoning", DeadReckoningParams.from_log(lego_log),
                          np.random.default_rng(0))
    err = ate(lego_log.truth_point_of(trace.final.trajectory), lego_log.truth_xy)
    assert err == pytest.approx(428.0, abs=10.0)


def test_detections_land_near_true_cylinders(lego_log):
    """Project every detection from the reference scanner positions, with the heading taken from
    the direction of travel of the reference (steps where the robot moves): most detections land
    within 150 mm of a true cylinder."""
    xy = lego_log.truth_xy
    k = np.arange(lego_log.num_steps)
    travel = xy[np.minimum(k + 2, k[-1])] - xy[np.maximum(k - 2, 0)]
    moving = np.linalg.norm(travel, axis=1) > 30.0
    heading = np.arctan2(travel[:, 1], travel[:, 0])
    step = lego_log.obs_step[moving[lego_log.obs_step]]
    z = lego_log.obs_z[moving[lego_log.obs_step]]
    world = inverse_measurement(np.column_stack([xy[step], heading[step]]), z, 0.0)
    dist = np.linalg.norm(world[:, None] - lego_log.landmarks[None], axis=-1).min(axis=1)
    assert len(z) > 600
    assert np.median(dist) < 100.0
    assert np.mean(dist < 150.0) > 0.75


def test_cylinder_detector_on_a_synthetic_scan():
    scan = np.full(660, 1500.0)
    scan[300:311] = 800.0      # one cylinder, rays 300..310
    scan[500:506] = 10.0       # invalid rays: no edge from them
    found = CylinderDetector().detect(scan)
    assert found.shape == (1, 2)
    assert found[0, 0] == pytest.approx(800.0 + 90.0)
    assert found[0, 1] == pytest.approx(float(beam_angle(305.0)))


# --- corrupted logs -------------------------------------------------------------------------

def write_lego(folder: Path, steps: int = 4) -> Path:
    """A tiny valid Lego folder: a robot driving straight past one cylinder."""
    folder.mkdir(parents=True, exist_ok=True)
    motors = [f"M {100 * k} {1000 + 50 * k} 0 0 0 {2000 + 50 * k} 0 0 0 0 0 0 0" for k in range(steps)]
    scan = np.full(660, 1500)
    scan[300:311] = 800
    scans = [f"S {100 * k + 5} 660 " + " ".join(map(str, scan)) for k in range(steps)]
    refs = [f"P {100 * k + 7} {1850 + 17 * k} 1897" for k in range(steps)]
    (folder / "robot4_motors.txt").write_text("\n".join(motors) + "\n")
    (folder / "robot4_scan.txt").write_text("\n".join(scans) + "\n")
    (folder / "robot4_reference.txt").write_text("\n".join(refs) + "\n")
    (folder / "robot_arena_landmarks.txt").write_text("L C 1291.0\t1881.0\t55.0\nL C 482.0\t682.0\t55.0")
    return folder


def edit_line(path: Path, line: int, fn) -> None:
    lines = path.read_text().splitlines()
    lines[line - 1] = fn(lines[line - 1])
    path.write_text("\n".join(lines) + "\n")


def test_tiny_lego_folder_reads(tmp_path):
    log = read_log(write_lego(tmp_path / "lego"))
    assert log.num_steps == 4 and log.num_observations == 4
    assert np.allclose(log.controls[1], [50 * 0.349, 50 * 0.349])


def test_crlf_and_missing_final_newline(tmp_path):
    folder = write_lego(tmp_path / "lego")
    for name in ("robot4_motors.txt", "robot4_scan.txt", "robot4_reference.txt"):
        p = folder / name
        p.write_bytes(p.read_text().rstrip("\n").replace("\n", "\r\n").encode())
    log = read_log(folder)
    assert log.num_steps == 4


CORRUPTIONS = {
    "missing file": ("robot4_reference.txt", None, "file not found"),
    "truncated line": ("robot4_motors.txt", 3, "expected 13 fields"),
    "wrong field count": ("robot4_reference.txt", 2, "expected 3 fields"),
    "non-numeric": ("robot4_motors.txt", 2, "not a number"),
    "nan": ("robot4_reference.txt", 3, "finite"),
    "infinite": ("robot4_scan.txt", 2, "finite"),
    "short scan": ("robot4_scan.txt", 4, "expected 660 ranges"),
    "count mismatch": ("robot4_reference.txt", None, "records, but robot4_motors.txt has"),
    "empty": ("robot4_motors.txt", None, "empty"),
    "bad landmark": ("robot_arena_landmarks.txt", 2, "expected 'L C x y radius'"),
}


def corrupt(folder: Path, case: str) -> tuple[Path, int | None]:
    name, line, _ = CORRUPTIONS[case]
    path = folder / name
    if case == "missing file":
        path.unlink()
    elif case == "truncated line":
        edit_line(path, line, lambda s: s[: len(s) // 2].rsplit(" ", 1)[0])
    elif case == "wrong field count":
        edit_line(path, line, lambda s: s + " 12")
    elif case == "non-numeric":
        edit_line(path, line, lambda s: s.replace(" 0 ", " zero ", 1))
    elif case == "nan":
        edit_line(path, line, lambda s: s.rsplit(" ", 1)[0] + " nan")
    elif case == "infinite":
        edit_line(path, line, lambda s: s.replace(" 1500 ", " inf ", 1))
    elif case == "short scan":
        edit_line(path, line, lambda s: s.rsplit(" ", 3)[0])
    elif case == "count mismatch":
        path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n")
    elif case == "empty":
        path.write_text("")
    elif case == "bad landmark":
        edit_line(path, line, lambda s: "L X 1 2 3")
    return path, line


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_corrupted_lego_log_names_file_and_line(tmp_path, case):
    folder = write_lego(tmp_path / "lego")
    path, line = corrupt(folder, case)
    with pytest.raises(LogFormatError) as info:
        read_lego(folder)
    err = info.value
    assert err.path.name == path.name
    assert err.line == line
    assert CORRUPTIONS[case][2] in str(err)


@pytest.mark.parametrize("case", ["truncated line", "nan", "count mismatch", "missing file"])
def test_cli_prints_one_line_and_exits_2(tmp_path, case):
    folder = write_lego(tmp_path / "lego")
    path, line = corrupt(folder, case)
    out = tmp_path / "out"
    out.mkdir()
    # an earlier run's folder
    (out / ".slam-compare-run").write_text('{"tool": "slam-compare", "command": "run"}\n')
    (out / "metrics.json").write_text("{\"earlier\": true}\n")
    proc = subprocess.run([sys.executable, "-m", "comparisons.cli", "run", "--log", str(folder),
                           "--format", "lego", "--estimators", "deadreckoning", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    where = f"{path.name}:{line}" if line is not None else path.name
    assert where in lines[0]
    # nothing already written is lost
    assert (out / "metrics.json").read_text() == "{\"earlier\": true}\n"
