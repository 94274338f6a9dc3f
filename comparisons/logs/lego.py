"""Reader for the IKG Lego robot log folder (robot4_*.txt), as described in shared/data/README.md.

Step k is record k of the motor, scan and reference files. Its control is the wheel travel since
record k - 1 (zero for the first step), its observations the cylinders detected in scan k, its
ground truth the reference position P_k, which is the scanner's position (30 mm ahead of the
robot centre). Length unit mm.

Bounds (each value outside is a LogFormatError naming the file and line; data/README.md lists
them per field). They reject values no Lego robot in the arena can produce, so that a corrupted
record fails at reading instead of overflowing an estimator:

Wheel ticks (motor fields 3 and 7)
    The NXT's tacho counter is a signed 32-bit integer: ``|ticks| <= 2**31 - 1``. One tick is
    0.349 mm of travel, i.e. one degree of a 40 mm wheel (circumference 125.7 mm / 360), and an
    NXT motor turns at most about 1000 degrees (ticks) per second without load. The records come
    every 0.2-0.3 s (longest interval in robot4: 320 ms; largest step 180 ticks), so a step of
    MAX_TICKS_PER_RECORD = 2000 ticks between consecutive records (700 mm; two seconds at the
    motor's top speed, more than six times the longest interval) is a generous bound.
Timestamps (motor, scan, reference ts)
    The NXT's millisecond clock: ``0 <= ts <= 2**32 - 1``.
Scan ranges
    ``0 <= d <= MAX_SCAN_RANGE`` = 5600 mm, the documented maximum of the scanner whose geometry
    the log has (Hokuyo URG-04LX: 1024 steps per turn, 240 degrees); values below 20 mm are
    its error codes (invalid rays), kept as they are. Robot4's largest range is 2483 mm.
Positions (reference P x y, landmark L C x y)
    ``|x|, |y| <= ARENA_BOUND`` = 10 000 mm: five times the arena's side of about 2 m (robot4's
    reference positions and landmarks lie in [156, 1994] mm).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from comparisons.errors import LogFormatError
from estimators.models import DifferentialDrive, RangeBearingSensor

from .cylinders import RAYS, CylinderDetector, beam_angle
from .log import Log
from .textio import check_bounds, check_file, parse_floats, read_lines, read_table

MOTORS = "robot4_motors.txt"
SCAN = "robot4_scan.txt"
REFERENCE = "robot4_reference.txt"
LANDMARKS = "robot_arena_landmarks.txt"
FILES = (MOTORS, SCAN, REFERENCE, LANDMARKS)

TICKS_TO_MM = 0.349
WHEEL_GAUGE = 155.0
SCANNER_OFFSET = 30.0
# The lecture's start pose is the scanner's (shared/data/README.md); the robot centre, whose pose
# the estimators carry, starts SCANNER_OFFSET behind it along the heading (START_POSE).
START_SCANNER_POSE = (1850.0, 1897.0, math.radians(213.0))
START_POSE = (START_SCANNER_POSE[0] - SCANNER_OFFSET * math.cos(START_SCANNER_POSE[2]),
              START_SCANNER_POSE[1] - SCANNER_OFFSET * math.sin(START_SCANNER_POSE[2]),
              START_SCANNER_POSE[2])
SIGMA_RANGE = 200.0
SIGMA_BEARING = math.radians(15.0)
MIN_LIKELIHOOD = 0.001

MAX_TICKS = 2**31 - 1
MAX_TICKS_PER_RECORD = 2000.0
MAX_TIMESTAMP_MS = 2**32 - 1
MAX_SCAN_RANGE = 5600.0
ARENA_BOUND = 10_000.0


def is_lego_folder(folder: Path) -> bool:
    # lexists: a folder or a broken link where a file should be is still this format, so that
    # the reader reports what is wrong with it
    return os.path.lexists(folder / MOTORS) or os.path.lexists(folder / SCAN)


def _check_timestamps(path: Path, ts: np.ndarray, lines: list[int]) -> None:
    check_bounds(path, ts, lines, "ts [ms]", 0.0, MAX_TIMESTAMP_MS, "the NXT's 32-bit ms clock")


def _check_positions(path: Path, xy: np.ndarray, lines: list[int], what: str) -> None:
    for j, axis in enumerate("xy"):
        check_bounds(path, xy[:, j], lines, f"{what} {axis} [mm]", -ARENA_BOUND, ARENA_BOUND,
                     "five times the arena's size")


def read_motors(path: Path) -> np.ndarray:
    """Motor records (K, 13) (fields after ``M``), timestamps and wheel ticks bounded."""
    motors, lines = read_table(path, 13, tag="M")
    _check_timestamps(path, motors[:, 0], lines)
    for col, wheel in ((1, "left"), (5, "right")):
        ticks = motors[:, col]
        check_bounds(path, ticks, lines, f"{wheel} wheel ticks", -MAX_TICKS, MAX_TICKS,
                     "the NXT's 32-bit tick counter")
        check_bounds(path, np.diff(ticks), lines[1:],
                     f"{wheel} wheel step since the previous record [ticks]",
                     -MAX_TICKS_PER_RECORD, MAX_TICKS_PER_RECORD,
                     "more than the wheel turns in two seconds at full speed")
    return motors


def read_scans(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps in ms (K,), ranges (K, 660))."""
    rows, lines = read_table(path, tag="S", min_fields=2)
    ts, scans = [], []
    for row, line_no in zip(rows, lines, strict=True):
        count = int(row[1])
        if count != RAYS or len(row) != 2 + count:
            raise LogFormatError(
                path, f"expected {RAYS} ranges, header says {count}, got {len(row) - 2}", line_no)
        ts.append(row[0])
        scans.append(row[2:])
    _check_timestamps(path, np.array(ts), lines)
    for row, line_no in zip(scans, lines, strict=True):
        check_bounds(path, np.array(row), [line_no] * len(row), "range [mm]", 0.0,
                     MAX_SCAN_RANGE, "the scanner's documented maximum")
    return np.array(ts), np.array(scans)


def read_landmarks(path: Path) -> np.ndarray:
    """True cylinder centres (L, 2) from `L C x y radius` records."""
    out = []
    numbers = []
    for line_no, line in read_lines(path):
        tokens = line.split()
        if tokens[:2] != ["L", "C"] or len(tokens) != 5:
            raise LogFormatError(path, "expected 'L C x y radius'", line_no)
        out.append(parse_floats(path, line_no, tokens[2:4]))
        numbers.append(line_no)
    if not out:
        raise LogFormatError(path, "no records (empty file)")
    landmarks = np.array(out)
    _check_positions(path, landmarks, numbers, "landmark")
    return landmarks


def read_reference(path: Path) -> np.ndarray:
    """Reference records (K, 3) of ts, x, y, bounded."""
    reference, lines = read_table(path, 3, tag="P")
    _check_timestamps(path, reference[:, 0], lines)
    _check_positions(path, reference[:, 1:3], lines, "reference")
    return reference


def read_lego(folder: str | Path, detector: CylinderDetector | None = None) -> Log:
    folder = Path(folder)
    detector = detector or CylinderDetector()
    for name in FILES:
        check_file(folder / name)
    motors = read_motors(folder / MOTORS)
    scan_ts, scans = read_scans(folder / SCAN)
    reference = read_reference(folder / REFERENCE)
    landmarks = read_landmarks(folder / LANDMARKS)

    T = len(motors)
    for name, n in ((SCAN, len(scans)), (REFERENCE, len(reference))):
        if n != T:
            raise LogFormatError(folder / name, f"{n} records, but {MOTORS} has {T}: "
                                 "the files must have one record per step")

    ticks = motors[:, [1, 5]]
    controls = np.vstack([np.zeros((1, 2)), np.diff(ticks, axis=0)]) * TICKS_TO_MM
    detections = [detector.detect(s) for s in scans]
    counts = np.array([len(d) for d in detections])
    obs_start = np.concatenate([[0], np.cumsum(counts)])
    obs_z = np.concatenate(detections) if counts.sum() else np.zeros((0, 2))

    sensor = RangeBearingSensor(offset=SCANNER_OFFSET, sigma_range=SIGMA_RANGE,
                                sigma_bearing=SIGMA_BEARING,
                                fov_min=float(beam_angle(0)), fov_max=float(beam_angle(RAYS - 1)))
    return Log(
        name=folder.name or "lego_robot",
        length_unit="mm",
        timestamps=scan_ts / 1000.0,
        controls=controls,
        obs_start=obs_start,
        obs_z=obs_z,
        motion=DifferentialDrive(WHEEL_GAUGE, 0.35, 0.6),
        sensor=sensor,
        start_pose=np.array(START_POSE),
        start_cov=np.diag([1e-6, 1e-6, 1e-10]),
        truth_xy=reference[:, 1:3],
        truth_heading=None,
        truth_point="sensor",
        landmarks=landmarks,
        landmark_ids=np.arange(len(landmarks)),
        truth_ids=None,
        min_likelihood=MIN_LIKELIHOOD,
        info={"format": "lego", "path": str(folder), "detections": int(counts.sum()),
              "cylinder_detector": {"depth_jump": detector.depth_jump,
                                    "min_valid": detector.min_valid,
                                    "cylinder_offset": detector.cylinder_offset}},
    )
