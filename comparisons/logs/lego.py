"""Reader for the IKG Lego robot log folder (robot4_*.txt), as described in shared/data/README.md.

Step k is record k of the motor, scan and reference files. Its control is the wheel travel since
record k - 1 (zero for the first step), its observations the cylinders detected in scan k, its
ground truth the reference position P_k, which is the scanner's position (30 mm ahead of the
robot centre). Length unit mm.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from comparisons.errors import LogFormatError
from estimators.models import DifferentialDrive, RangeBearingSensor

from .cylinders import RAYS, CylinderDetector, beam_angle
from .log import Log
from .textio import parse_floats, read_lines, read_table

MOTORS = "robot4_motors.txt"
SCAN = "robot4_scan.txt"
REFERENCE = "robot4_reference.txt"
LANDMARKS = "robot_arena_landmarks.txt"
FILES = (MOTORS, SCAN, REFERENCE, LANDMARKS)

TICKS_TO_MM = 0.349
WHEEL_GAUGE = 155.0
SCANNER_OFFSET = 30.0
START_POSE = (1850.0, 1897.0, math.radians(213.0))
SIGMA_RANGE = 200.0
SIGMA_BEARING = math.radians(15.0)
MIN_LIKELIHOOD = 0.001


def is_lego_folder(folder: Path) -> bool:
    return (folder / MOTORS).is_file() or (folder / SCAN).is_file()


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
    return np.array(ts), np.array(scans)


def read_landmarks(path: Path) -> np.ndarray:
    """True cylinder centres (L, 2) from `L C x y radius` records."""
    out = []
    for line_no, line in read_lines(path):
        tokens = line.split()
        if tokens[:2] != ["L", "C"] or len(tokens) != 5:
            raise LogFormatError(path, "expected 'L C x y radius'", line_no)
        out.append(parse_floats(path, line_no, tokens[2:4]))
    if not out:
        raise LogFormatError(path, "no records (empty file)")
    return np.array(out)


def read_lego(folder: str | Path, detector: CylinderDetector | None = None) -> Log:
    folder = Path(folder)
    detector = detector or CylinderDetector()
    motors, _ = read_table(folder / MOTORS, 13, tag="M")
    scan_ts, scans = read_scans(folder / SCAN)
    reference, _ = read_table(folder / REFERENCE, 3, tag="P")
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
