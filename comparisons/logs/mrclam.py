"""Reader for a UTIAS MRCLAM dataset folder (Leung et al., IJRR 2011), one robot at a time.

Files (four ``#`` header lines each, whitespace separated; see shared/data/README.md):
    Robot<N>_Odometry.dat     time[s] v[m/s] omega[rad/s]
    Robot<N>_Measurement.dat  time[s] barcode range[m] bearing[rad]
    Robot<N>_Groundtruth.dat  time[s] x[m] y[m] theta[rad]   (Vicon)
    Landmark_Groundtruth.dat  subject x[m] y[m] sd_x[m] sd_y[m]
    Barcodes.dat              subject barcode

Rules (each one changes the numbers, so they are stated here):

Time span
    The log starts at ``t0``, the first odometry time inside the ground truth's time span
    (MRCLAM's Vicon starts 6-13 s before the odometry, so this is normally the first odometry
    reading). It ends at the last kept landmark measurement: the odometry that goes on after it
    (about 150 s on dataset 6 robot 1) carries neither observations nor, mostly, ground truth.
    Measurements before ``t0`` or after the last odometry reading are dropped and counted.
    Timestamps are seconds since ``t0`` (``info["time_origin"]`` holds ``t0`` in Unix seconds).

Steps
    A step ends at each time with kept landmark measurements. Measurement times closer than
    MERGE_WINDOW (5 ms) to the first time of a group are merged into one step (one camera image
    is sometimes logged twice, about 1 ms apart), which ends at the group's last time. A stretch
    of more than MAX_STEP_S (1.0 s) without measurements is split into ceil(gap / MAX_STEP_S)
    equal steps without observations. Step k's timestamp is its end time; its observations are
    made there.

Controls
    Odometry reading i (v_i, omega_i) is applied from its own time t_i to the next reading's
    time t_{i+1} (zero-order hold forward); of readings with a repeated timestamp only the last
    one therefore acts. Each reading is integrated as an exact circular arc (constant v and
    omega), not an Euler step, and a step's control is the resulting pose change from the
    step's start time to its end time, expressed in the frame of the pose at the step's start:
    one :class:`OdometryIncrement` control (dx, dy, dtheta), cut at the step boundaries inside a
    reading's interval.

Observations
    Barcodes map to subjects through Barcodes.dat. Subjects 1-5 are the robots: those rows are
    dropped (``info["dropped_robot_measurements"]``), as are rows whose barcode is in no table
    (``info["dropped_unknown_barcodes"]``; barcode 43 on dataset 6). ``truth_ids`` are the
    landmark subject numbers (6-20), which are also ``landmark_ids``; a subject with a barcode
    but no landmark ground truth gets UNKNOWN.

Ground truth
    Vicon x, y and the unwrapped heading are linearly interpolated to the step times; steps
    outside the Vicon time span, or between two Vicon samples more than GT_MAX_GAP_S apart, get
    NaN. Vicon measures the robot centre (``truth_point = "centre"``). MRCLAM publishes no start
    pose, so ``start_pose`` is the interpolated ground truth at ``t0`` with a small ``start_cov``.

Constants
    MRCLAM publishes no noise constants. The defaults below were derived from the data by
    :func:`derive_noise_constants` (run on dataset 6, robot 1). The sensor sigmas are the RMS
    of the residuals against Vicon (rule and reason at SIGMA_RANGE), so that Q describes the
    whole error distribution the estimators meet, outliers included; the camera is taken to sit at
    the robot centre (offset 0: MRCLAM's measurements are given relative to the robot). The
    log has no likelihood threshold of its own (``min_likelihood = None``): EstimatorParams derives
    an equivalent one from the sensor noise.

Bounds
    Values no MRCLAM robot can produce are a LogFormatError naming the file and line (listed
    per field in data/README.md), so that a corrupted record fails at reading instead of
    overflowing an estimator. The robots (iRobot Create bases) drive below 0.5 m/s (dataset 6:
    |v| <= 0.086 m/s, |omega| <= 0.57 rad/s); the bounds are generous: |v| <= MAX_SPEED (10
    m/s), |omega| <= MAX_TURN_RATE (20 rad/s). Ranges: 0 < range <= MAX_MEASURED_RANGE (100 m;
    the camera sees landmarks up to about 9 m), |bearing| <= 2 pi. Positions of the ground truth
    and the landmarks: |x|, |y| <= ARENA_BOUND (100 m; the Vicon arena is about 5 m x 10 m),
    |theta| <= 2 pi. Times are Unix seconds: 0 <= t <= MAX_TIME (2**32 s, the year 2106).
    Subjects and barcodes are integers in [0, 2**31).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import nnls
from scipy.stats import chi2

from comparisons.errors import LogFormatError
from estimators.models import (
    OdometryIncrement,
    RangeBearingSensor,
    wrap_angle,
)

from .log import UNKNOWN, Log, truth_residuals
from .textio import check_bounds, check_file, plain, read_table

BARCODES = "Barcodes.dat"
LANDMARKS = "Landmark_Groundtruth.dat"

ROBOT_SUBJECTS = frozenset(range(1, 6))
MERGE_WINDOW_S = 0.005
MAX_STEP_S = 1.0
GT_MAX_GAP_S = 1.0

# Derived by derive_noise_constants(shared/data/mrclam_dataset6, robot=1) and rounded.
# Sensor: the RMS (about zero, bias and outliers included) of the range and bearing residuals
# against the interpolated Vicon pose and the true landmarks (derived 0.1227 m, 0.0194 rad;
# median range bias +0.038 m, left in the data). The estimators take the noise as zero-mean
# Gaussian with these sigmas, so the sigmas must cover what the residuals really do: with the
# robust spread (1.4826 * MAD: 0.079 m, 0.0109 rad, the earlier default) 20 % of the true
# observations fall outside the 99 % chi-square gate (4 % with the RMS), so outliers start new
# landmarks or pull the estimates too hard (benchmarks/mrclam_study.py measures the effect; the
# tuned inflation for estimation lives in data/configs/mrclam.toml, not here).
# Field of view and max range: the extremes of the kept bearings (-0.575, +0.478 rad) and ranges
# (8.63 m), rounded outward.
# Motion: the OdometryIncrement k_* and s_* fitted by non-negative least squares on the squared
# per-step errors of the odometry increments against the Vicon increments (derived k_along 0.206,
# k_across 0.061, k_turn 0.168, k_yaw_per_travel 0.420, s_theta 0.0173; s_xy came out 0, so S_XY
# is the floor S_XY_FLOOR that keeps the covariance of a step without motion positive definite).
SIGMA_RANGE = 0.12
SIGMA_BEARING = 0.019
FOV_MIN = -0.60
FOV_MAX = 0.50
MAX_RANGE = 9.0
CAMERA_OFFSET = 0.0  # MRCLAM gives range and bearing relative to the robot: camera at the centre
K_ALONG = 0.21
K_ACROSS = 0.061
K_TURN = 0.17
K_YAW_PER_TRAVEL = 0.42
S_XY_FLOOR = 1e-3
S_XY = S_XY_FLOOR
S_THETA = 0.017
START_COV = np.diag([1e-4, 1e-4, 1e-4])  # 1 cm, 0.01 rad: Vicon is far better than that

# Reader bounds (module docstring, "Bounds").
MAX_SPEED = 10.0
MAX_TURN_RATE = 20.0
MAX_MEASURED_RANGE = 100.0
ARENA_BOUND = 100.0
MAX_TIME = float(2**32)
MAX_INTEGER = 2**31 - 1


def robot_files(robot: int) -> tuple[str, str, str]:
    """The (odometry, measurement, ground truth) file names of robot N."""
    return (f"Robot{robot}_Odometry.dat", f"Robot{robot}_Measurement.dat",
            f"Robot{robot}_Groundtruth.dat")


def is_mrclam_folder(folder: Path) -> bool:
    folder = Path(folder)
    # lexists: a folder or a broken link where a file should be is still this format, so that
    # the reader reports what is wrong with it
    return os.path.lexists(folder / BARCODES) or any(folder.glob("Robot[0-9]*_Odometry.dat"))


def default_motion() -> OdometryIncrement:
    return OdometryIncrement(k_along=K_ALONG, k_across=K_ACROSS, k_turn=K_TURN,
                             k_yaw_per_travel=K_YAW_PER_TRAVEL, s_xy=S_XY, s_theta=S_THETA)


def default_sensor() -> RangeBearingSensor:
    return RangeBearingSensor(offset=CAMERA_OFFSET, sigma_range=SIGMA_RANGE,
                              sigma_bearing=SIGMA_BEARING, fov_min=FOV_MIN, fov_max=FOV_MAX,
                              max_range=MAX_RANGE)


# ---------------------------------------------------------------------------------------------
# File readers


def _check_time(path: Path, t: np.ndarray, lines: list[int], strict: bool) -> None:
    """Times must lie in [0, MAX_TIME] and not decrease (strict: must increase); the error names
    the offending line."""
    check_bounds(path, t, lines, "time [s]", 0.0, MAX_TIME, "Unix seconds")
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0 if strict else d < 0)
    if len(bad):
        i = int(bad[0]) + 1
        rule = "increase" if strict else "not decrease"
        raise LogFormatError(path, f"time {plain(t[i])} after {plain(t[i - 1])}: times must {rule}",
                             lines[i])


def _check_integers(path: Path, values: np.ndarray, lines: list[int], what: str) -> None:
    bad = np.flatnonzero(values != np.round(values))
    if len(bad):
        raise LogFormatError(path, f"{what} must be an integer, got {plain(values[bad[0]])}",
                             lines[int(bad[0])])
    check_bounds(path, values, lines, what, 0, MAX_INTEGER, "a non-negative 32-bit integer")


def _check_angles(path: Path, values: np.ndarray, lines: list[int], what: str) -> None:
    check_bounds(path, values, lines, what, -2 * math.pi, 2 * math.pi, "an angle")


def _check_positions(path: Path, xy: np.ndarray, lines: list[int], what: str) -> None:
    for j, axis in enumerate("xy"):
        check_bounds(path, xy[:, j], lines, f"{what} {axis} [m]", -ARENA_BOUND, ARENA_BOUND,
                     "far beyond the arena")


def read_barcodes(path: Path) -> dict[int, int]:
    """barcode -> subject."""
    table, lines = read_table(path, 2)
    _check_integers(path, table.ravel(), [ln for ln in lines for _ in range(2)], "subject/barcode")
    out: dict[int, int] = {}
    for (subject, barcode), line in zip(table.astype(int), lines, strict=True):
        if int(barcode) in out:
            raise LogFormatError(path, f"barcode {barcode} listed twice", line)
        out[int(barcode)] = int(subject)
    return out


def read_landmarks(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(subject ids (L,), positions (L, 2))."""
    table, lines = read_table(path, 5)
    _check_integers(path, table[:, 0], lines, "subject")
    ids = table[:, 0].astype(int)
    _, first = np.unique(ids, return_index=True)
    if len(first) != len(ids):
        dup = sorted(set(range(len(ids))) - set(first.tolist()))[0]
        raise LogFormatError(path, f"subject {ids[dup]} listed twice", lines[dup])
    _check_positions(path, table[:, 1:3], lines, "landmark")
    return ids, table[:, 1:3].copy()


def read_odometry(path: Path) -> tuple[np.ndarray, int]:
    """(rows (K, 3) of time, v, omega, number of repeated timestamps). Times must not decrease."""
    table, lines = read_table(path, 3)
    _check_time(path, table[:, 0], lines, strict=False)
    check_bounds(path, table[:, 1], lines, "v [m/s]", -MAX_SPEED, MAX_SPEED,
                 "faster than the robot can drive")
    check_bounds(path, table[:, 2], lines, "omega [rad/s]", -MAX_TURN_RATE, MAX_TURN_RATE,
                 "faster than the robot can turn")
    return table, int(np.sum(np.diff(table[:, 0]) == 0))


def read_groundtruth(path: Path) -> tuple[np.ndarray, int]:
    """(rows (G, 4) of time, x, y, theta with repeated times collapsed to the last sample,
    number of repeated times). Times must not decrease."""
    table, lines = read_table(path, 4)
    _check_time(path, table[:, 0], lines, strict=False)
    _check_positions(path, table[:, 1:3], lines, "ground truth")
    _check_angles(path, table[:, 3], lines, "theta [rad]")
    keep = np.append(np.diff(table[:, 0]) > 0, True)  # of a repeated time keep the last sample
    return table[keep], int(np.sum(~keep))


def read_measurements(path: Path) -> np.ndarray:
    """Rows (N, 4) of time, barcode, range, bearing. Times must not decrease."""
    table, lines = read_table(path, 4)
    _check_time(path, table[:, 0], lines, strict=False)
    _check_integers(path, table[:, 1], lines, "barcode")
    bad = np.flatnonzero(table[:, 2] <= 0)
    if len(bad):
        raise LogFormatError(path, f"range must be positive, got {plain(table[bad[0], 2])}",
                             lines[int(bad[0])])
    check_bounds(path, table[:, 2], lines, "range [m]", 0.0, MAX_MEASURED_RANGE,
                 "farther than the camera can see a landmark")
    _check_angles(path, table[:, 3], lines, "bearing [rad]")
    return table


# ---------------------------------------------------------------------------------------------
# Odometry integration and ground-truth interpolation


def _arc(v: np.ndarray, w: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Exact pose change (..., 3) of constant (v, omega) over dt, in the frame of its start."""
    alpha = w * dt
    half = 0.5 * alpha
    chord = v * dt * np.sinc(half / np.pi)  # chord length of the arc: v dt sin(a/2) / (a/2)
    return np.stack([chord * np.cos(half), chord * np.sin(half), alpha], axis=-1)


class OdometryPath:
    """The integrated odometry as a function of time, from (K, 3) rows of (t, v, omega).

    Reading i holds over [t_i, t_{i+1}); the poses at the reading times are the exact
    composition of the arcs (heading kept unwrapped), so that :meth:`pose_at` is exact at any
    time in [t_0, t_{K-1}].
    """

    def __init__(self, odometry: np.ndarray, t_origin: float) -> None:
        self.t = odometry[:, 0] - t_origin
        self.v = odometry[:, 1]
        self.w = odometry[:, 2]
        dt = np.diff(self.t)
        arcs = _arc(self.v[:-1], self.w[:-1], dt)
        theta = np.concatenate([[0.0], np.cumsum(arcs[:, 2])])
        c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
        step_xy = np.stack([c * arcs[:, 0] - s * arcs[:, 1], s * arcs[:, 0] + c * arcs[:, 1]], -1)
        xy = np.vstack([np.zeros((1, 2)), np.cumsum(step_xy, axis=0)])
        self.poses = np.column_stack([xy, theta])

    def pose_at(self, times: np.ndarray) -> np.ndarray:
        """Integrated poses (n, 3) at times (n,) (relative to the origin), heading unwrapped."""
        times = np.asarray(times, dtype=float)
        i = np.clip(np.searchsorted(self.t, times, side="right") - 1, 0, len(self.t) - 1)
        base = self.poses[i]
        part = _arc(self.v[i], self.w[i], times - self.t[i])
        c, s = np.cos(base[:, 2]), np.sin(base[:, 2])
        return np.column_stack([base[:, 0] + c * part[:, 0] - s * part[:, 1],
                                base[:, 1] + s * part[:, 0] + c * part[:, 1],
                                base[:, 2] + part[:, 2]])


def relative_poses(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(dx, dy, dtheta) (n, 3) of ``end`` in the frame of ``start`` (both (n, 3)), wrapped."""
    c, s = np.cos(start[:, 2]), np.sin(start[:, 2])
    d = end[:, :2] - start[:, :2]
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1],
                            wrap_angle(end[:, 2] - start[:, 2])])


def interpolate_groundtruth(gt: np.ndarray, times: np.ndarray, t_origin: float,
                            max_gap: float = GT_MAX_GAP_S) -> np.ndarray:
    """Ground-truth poses (n, 3) at times (n,) (relative to ``t_origin``), heading wrapped; NaN
    outside the span of ``gt`` (G, 4) or between samples more than ``max_gap`` apart."""
    t = gt[:, 0] - t_origin
    times = np.asarray(times, dtype=float)
    theta = np.unwrap(gt[:, 3])  # interpolate the heading without its 2 pi jumps
    out = np.column_stack([np.interp(times, t, gt[:, 1]), np.interp(times, t, gt[:, 2]),
                           wrap_angle(np.interp(times, t, theta))])
    hi = np.clip(np.searchsorted(t, times, side="left"), 1, len(t) - 1)
    gap = t[hi] - t[hi - 1] if len(t) > 1 else np.zeros_like(times)
    bad = (times < t[0]) | (times > t[-1]) | (gap > max_gap)
    out[bad] = np.nan
    return out


def step_end_times(meas_t: np.ndarray, t_start: float, merge_window: float = MERGE_WINDOW_S,
                   max_step: float = MAX_STEP_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The step rule (module docstring) for non-decreasing measurement times (N,) >= t_start.

    Returns (step end times (T,), step index of each measurement (N,), whether each step ends at
    a measurement (T,)).
    """
    uniq, inverse = np.unique(meas_t, return_inverse=True)
    group = np.zeros(len(uniq), dtype=int)
    first = uniq[0] if len(uniq) else 0.0
    for j in range(1, len(uniq)):  # anchored to the group's first time, so merging cannot chain
        if uniq[j] - first < merge_window:
            group[j] = group[j - 1]
        else:
            group[j] = group[j - 1] + 1
            first = uniq[j]
    ends = uniq[np.append(np.flatnonzero(np.diff(group)), len(uniq) - 1)] if len(uniq) else uniq
    times: list[float] = []
    is_meas: list[bool] = []
    meas_step = np.zeros(len(ends), dtype=int)
    prev = t_start
    for g, end in enumerate(ends):
        n_fill = max(math.ceil((end - prev) / max_step) - 1, 0)
        for i in range(1, n_fill + 1):
            times.append(prev + (end - prev) * i / (n_fill + 1))
            is_meas.append(False)
        meas_step[g] = len(times)
        times.append(float(end))
        is_meas.append(True)
        prev = end
    return np.array(times), meas_step[group[inverse]], np.array(is_meas, dtype=bool)


# ---------------------------------------------------------------------------------------------
# The reader


def read_mrclam(folder: str | Path, robot: int = 1, *, motion: OdometryIncrement | None = None,
                sensor: RangeBearingSensor | None = None) -> Log:
    """Read robot ``robot``'s log from an MRCLAM folder (rules in the module docstring).

    motion, sensor: the constants to put in the log (default: the derived module constants).
    """
    folder = Path(folder)
    if not isinstance(robot, int) or robot < 1:
        raise LogFormatError(folder, f"robot must be a positive integer, got {robot!r}")
    odo_name, meas_name, gt_name = robot_files(robot)
    for name in (odo_name, meas_name, gt_name, LANDMARKS, BARCODES):
        check_file(folder / name, f" (MRCLAM robot {robot})")
    barcodes = read_barcodes(folder / BARCODES)
    landmark_ids, landmarks = read_landmarks(folder / LANDMARKS)
    odometry, repeated_odo = read_odometry(folder / odo_name)
    gt, repeated_gt = read_groundtruth(folder / gt_name)
    meas = read_measurements(folder / meas_name)

    inside = (odometry[:, 0] >= gt[0, 0]) & (odometry[:, 0] <= gt[-1, 0])
    if not np.any(inside):
        raise LogFormatError(folder / odo_name, "no odometry reading inside the ground truth's "
                             f"time span ({gt[0, 0]:.3f} - {gt[-1, 0]:.3f} s)")
    odometry = odometry[int(np.argmax(inside)):]
    t0 = float(odometry[0, 0])
    t_last = float(odometry[-1, 0]) - t0

    # Classify the measurement rows.
    subject = np.array([barcodes.get(int(b), -1) for b in meas[:, 1]], dtype=int)
    unknown = subject < 0
    is_robot = np.isin(subject, list(ROBOT_SUBJECTS))
    t_meas = meas[:, 0] - t0
    before = (t_meas < 0) & ~unknown & ~is_robot
    after = (t_meas > t_last) & ~unknown & ~is_robot
    keep = ~(unknown | is_robot | before | after)
    if not np.any(keep):
        raise LogFormatError(folder / meas_name, "no landmark measurement inside the odometry's "
                             "time span (an empty log)")
    kept = meas[keep]
    kept_t = t_meas[keep]
    kept_subject = subject[keep]

    times, obs_step, is_meas = step_end_times(kept_t, 0.0)
    T = len(times)
    order = np.argsort(obs_step, kind="stable")  # already sorted: times do not decrease
    obs_z = np.column_stack([kept[order, 2], wrap_angle(kept[order, 3])])
    counts = np.bincount(obs_step, minlength=T)
    obs_start = np.concatenate([[0], np.cumsum(counts)])
    truth_ids = np.where(np.isin(kept_subject, landmark_ids), kept_subject, UNKNOWN)[order]

    path = OdometryPath(odometry, t0)
    bounds = np.concatenate([[0.0], times])
    odo_poses = path.pose_at(bounds)
    controls = relative_poses(odo_poses[:-1], odo_poses[1:])

    truth = interpolate_groundtruth(gt, bounds, t0)
    start_pose = truth[0]

    merged = int(len(np.unique(kept_t)) - np.count_nonzero(is_meas))
    info: dict[str, Any] = {
        "format": "mrclam",
        "path": str(folder),
        "robot": robot,
        "time_origin": t0,
        "measurement_rows": len(meas),
        "dropped_robot_measurements": int(is_robot.sum()),
        "dropped_unknown_barcodes": int(unknown.sum()),
        "dropped_before_start": int(before.sum()),
        "dropped_after_odometry": int(after.sum()),
        "kept_observations": int(keep.sum()),
        "measurement_steps": int(is_meas.sum()),
        "filler_steps": int((~is_meas).sum()),
        "merged_measurement_times": merged,
        "steps_without_truth": int(np.sum(~np.isfinite(truth[1:, 0]))),
        "observations_without_landmark_truth": int(np.sum(truth_ids == UNKNOWN)),
        "odometry_readings": len(odometry),
        "repeated_odometry_times": repeated_odo,
        "repeated_groundtruth_times": repeated_gt,
        "step_rule": (f"a step ends at each measurement time (times within {MERGE_WINDOW_S} s "
                      f"merged), gaps over {MAX_STEP_S} s split evenly; odometry held from each "
                      "reading to the next, exact arcs"),
    }
    return Log(
        name=f"{folder.name or 'mrclam'}_robot{robot}",
        length_unit="m",
        timestamps=times,
        controls=controls,
        obs_start=obs_start,
        obs_z=obs_z,
        motion=motion or default_motion(),
        sensor=sensor or default_sensor(),
        start_pose=start_pose,
        start_cov=START_COV.copy(),
        truth_xy=truth[1:, :2].copy(),
        truth_heading=truth[1:, 2].copy(),
        truth_point="centre",
        landmarks=landmarks,
        landmark_ids=landmark_ids,
        truth_ids=truth_ids,
        min_likelihood=None,
        info=info,
    )


# ---------------------------------------------------------------------------------------------
# Deriving the default noise constants


def _robust_std(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def derive_noise_constants(folder: str | Path, robot: int = 1) -> dict[str, float]:
    """Noise constants of one MRCLAM robot derived from its data against the Vicon ground truth.

    Sensor: residuals z - h(x_true, m_true) of every observation of a known landmark at a step
    with ground truth; ``sigma_*`` = their RMS about zero (the default constants' rule: bias and
    outliers included), ``std_*`` the plain standard deviations, ``robust_*`` = 1.4826 * MAD
    (the spread of the core, blind to the outliers), ``bias_*`` the medians;
    ``outside_gate_99`` the fraction of observations whose residual lies outside the 99 %
    chi-square gate of Q = diag(sigma_range^2, sigma_bearing^2); ``fov_*`` and ``max_range``
    the extremes of the kept bearings and ranges.

    Motion: per step with ground truth at both ends, e = u_odometry - u_true (dtheta wrapped);
    the OdometryIncrement variances are fitted by non-negative least squares on the squared
    errors, with d = |(dx, dy)| and |dtheta| of the odometry control::

        e_dx^2 ~ k_along^2 d^2 + s_xy^2,   e_dy^2 ~ k_across^2 d^2 + s_xy^2
        e_dtheta^2 ~ k_turn^2 dtheta^2 + k_yaw_per_travel^2 d^2 + s_theta^2

    ``yaw_scale`` is the least-squares ratio of odometry to true turn (> 1: odometry overstates).
    """
    log = read_mrclam(folder, robot)
    out: dict[str, float] = {}

    # Sensor residuals.
    used, _, res = truth_residuals(log)
    out["observations_used"] = len(used)
    for j, name in enumerate(("range", "bearing")):
        out[f"sigma_{name}"] = float(np.sqrt(np.mean(res[:, j] ** 2)))
        out[f"std_{name}"] = float(np.std(res[:, j]))
        out[f"robust_{name}"] = _robust_std(res[:, j])
        out[f"bias_{name}"] = float(np.median(res[:, j]))
    d2 = (res[:, 0] / out["sigma_range"]) ** 2 + (res[:, 1] / out["sigma_bearing"]) ** 2
    out["outside_gate_99"] = float(np.mean(d2 > chi2.ppf(0.99, 2)))
    out["fov_min"] = float(log.obs_z[:, 1].min())
    out["fov_max"] = float(log.obs_z[:, 1].max())
    out["max_range"] = float(log.obs_z[:, 0].max())

    # Odometry increments against ground-truth increments.
    truth = np.vstack([log.start_pose, np.column_stack([log.truth_xy, log.truth_heading])])
    both = np.all(np.isfinite(truth[:-1]), axis=1) & np.all(np.isfinite(truth[1:]), axis=1)
    true_inc = relative_poses(truth[:-1][both], truth[1:][both])
    u = log.controls[both]
    e = u - true_inc
    e[:, 2] = wrap_angle(e[:, 2])
    d2 = u[:, 0] ** 2 + u[:, 1] ** 2
    turn2 = wrap_angle(u[:, 2]) ** 2
    n = len(u)
    zeros, ones = np.zeros(n), np.ones(n)
    A_xy = np.vstack([np.column_stack([d2, zeros, ones]), np.column_stack([zeros, d2, ones])])
    (ka2, kc2, sxy2), _ = nnls(A_xy, np.concatenate([e[:, 0] ** 2, e[:, 1] ** 2]))
    A_th = np.column_stack([turn2, d2, ones])
    (kt2, ky2, sth2), _ = nnls(A_th, e[:, 2] ** 2)
    out.update(k_along=math.sqrt(ka2), k_across=math.sqrt(kc2), s_xy=math.sqrt(sxy2),
               k_turn=math.sqrt(kt2), k_yaw_per_travel=math.sqrt(ky2), s_theta=math.sqrt(sth2))
    out["yaw_scale"] = float(np.sum(u[:, 2] * true_inc[:, 2]) / np.sum(true_inc[:, 2] ** 2))
    out["steps_used"] = int(n)
    return out
