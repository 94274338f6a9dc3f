"""Reader for iSAM-format 2-D logs (ODOMETRY and LANDMARK lines), such as GTSAM's Victoria Park.

File format (one record per line, whitespace separated; empty lines and ``#`` lines ignored)::

    ODOMETRY id1 id2 dx dy dtheta  c11 c12 c13 c22 c23 c33
    LANDMARK id_pose id_landmark x y  c11 c12 c22

An ODOMETRY line is the pose increment (dx, dy, dtheta) of pose ``id2`` in the frame of pose
``id1``, with the upper triangle of its 3 x 3 covariance (the layout GTSAM's ``load2D`` detects
for these files). A LANDMARK line is a sighting from pose ``id_pose`` of landmark ``id_landmark``
at (x, y) in the robot frame, with the upper triangle of its 2 x 2 covariance.

Rules (each one changes the numbers, so they are stated here):

Steps
    Each ODOMETRY line is one step; its control is the :class:`OdometryIncrement`
    (dx, dy, dtheta), dtheta wrapped. The first line's ``id1`` is the start pose, at the origin
    with heading 0 (``start_pose``; ``start_cov`` = START_COV). Every ODOMETRY line must start
    at the current pose (the previous line's ``id2``) and ``id2`` must exceed ``id1``.
    The file has no times: step k's timestamp is k + 1 (``info["timestamps"]`` says so).

Observations
    A LANDMARK line is an observation of the step that ends at its pose, which must be the
    current pose (sightings come in time order; a LANDMARK line before any ODOMETRY line has
    no pose and is an error). (x, y) becomes range = hypot(x, y) and bearing = atan2(y, x)
    (as GTSAM's ``load2D`` converts it), with the sensor at the robot centre (offset 0). The
    file's landmark ids (the publishers' association) become ``truth_ids``: for scoring and
    oracle runs only, never given to an estimator otherwise.

Reference instead of ground truth
    The file has no ground truth. ``truth_xy``, ``truth_heading``, ``landmarks`` and
    ``landmark_ids`` hold a *reference*: the batch optimum of the full graph with the file's
    associations (:func:`solve_reference`: GTSAM Levenberg-Marquardt over Pose2 variables, a
    prior START_COV on the start pose, BetweenFactorPose2 per ODOMETRY line and
    BearingRangeFactor2D with a Huber kernel (HUBER_K whitened sigmas) per LANDMARK line). It is
    a known-association optimum, not a measurement, and ``info["reference"]`` says so.

    The graph has local minima far apart. The first solve (with the file's noise) runs
    Levenberg-Marquardt from two starts, dead reckoning and an incremental solve (iSAM2 over the
    graph in time order, each landmark started where its first sighting puts it), and keeps the
    solution of the lower error (``info["reference_start"]``; both errors in
    ``info["reference_start_errors"]``); the second starts from the first's optimum. On
    Victoria Park with the file's noise, dead reckoning's start ends at an error of 24 947
    (4.70 chi-square per factor) after 176 iterations, the incremental start at 2 261 (0.43);
    the reference built on the first lies 61 m (RMS over the poses) from the one built on the
    second, and the residuals at the second's optimum have an RMS of 0.24 m and 0.047 rad, where
    the first's had 2.6 m and 0.46 rad.

Noise model (derived from the data, not taken from the file)
    The file's covariances are not the sensor's (sightings 0.63 m and 0.2 rad, where the
    residuals at the optimum have a robust spread of 0.14 m and 0.033 rad), so they serve only
    to start: solve with them (GTSAM's reading: the ODOMETRY covariance as written; for a
    LANDMARK line with c11 = c22 the sigmas sqrt(c11) in range and sqrt(c11 / 10) in bearing,
    else 1 and 1), derive the noise from that optimum's residuals (:func:`derive_noise`), then
    solve again with the derived noise from that optimum. The second optimum is the log's
    reference and the derived noise the log's noise model: the reference is the optimum under
    the log's own noise model. The rule is applied once, not iterated: residuals against an
    optimum shrink where the optimum can absorb them (a pose seen by few sightings follows
    them), so iterating drifts towards ever smaller sigmas (``info["noise_rederived"]`` shows
    one more round).

    Sensor: the residuals z - h(x_ref, m_ref) of all sightings; sigma_range and sigma_bearing
    are their robust spreads 1.4826 * MAD (median absolute deviation about the median), so that
    the heavy tails (wrong associations in the file, trees merged or split) do not inflate the
    core's sigma. Field of view and maximum range: the extremes of the observed bearings and
    ranges.

    Motion: per-step residuals cannot measure the odometry noise (where no sighting constrains
    a step, the optimum follows the odometry whatever its noise), so the errors are taken over
    windows of ODOMETRY_WINDOW consecutive steps (20 steps, ~12 m on Victoria Park, about the
    median sighting range: far enough for the sightings, not the odometry, to fix the
    reference's relative pose). For each window (:func:`window_errors`) the composed odometry
    is compared with the reference's relative pose, e = x_odo - x_ref (3,), and the composed
    covariance is linear in the squared constants, Sigma = sum_c theta_c B_c, with
    theta = (k_along^2, k_across^2, k_turn^2, k_yaw_per_travel^2, s_xy^2, s_theta^2) and B_c
    propagated through the motion model's Jacobians. theta >= 0 is fitted by median (L1)
    regression of e_j^2 on CHI2_1_MEDIAN * (B_c)_jj over all windows and components j: for
    Gaussian errors e_j^2 / Sigma_jj is chi-square(1), whose median is CHI2_1_MEDIAN (0.455), so
    the fitted variance is the one whose median squared error matches the data's, the
    squared-error analogue of the MAD rule above. The odometry's errors are not independent
    from step to step (their spread grows faster than sqrt(window)), so the fitted constants
    describe drift over about one window, not over the whole run. s_xy and s_theta are floored
    at S_FLOOR and the sensor sigmas at SIGMA_FLOOR, so that every covariance stays positive
    definite.

Cache
    The reference (and the noise derived with it) is computed once per file and cached, keyed by
    the file's SHA-256 and REFERENCE_VERSION, in ``$SLAM_COMPARE_CACHE`` or else
    ``$XDG_CACHE_HOME/slam-compare`` or else ``~/.cache/slam-compare``. ``info`` records the
    solve time, iterations and whether the cache was used.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from comparisons.errors import LogFormatError
from estimators.models import (
    OdometryIncrement,
    RangeBearingSensor,
    expected_measurement,
    inverse_measurement,
    measurement_residual,
    wrap_angle,
)

from .log import Log
from .textio import parse_floats, read_lines

TAGS = {"ODOMETRY": 11, "LANDMARK": 7}  # numeric fields after the tag
REFERENCE_VERSION = 2  # bump when the reference or noise rule changes: invalidates the cache
REFERENCE_TEXT = "batch optimum with the file's associations (not a measurement)"
START_COV = np.diag([1e-6, 1e-6, 1e-8])  # the start pose defines the frame: a tight prior
HUBER_K = 1.345  # Huber threshold in whitened sigmas (95 % efficiency for Gaussian noise)
CHI2_1_MEDIAN = 0.454936423119572  # median of chi-square with 1 degree of freedom
S_FLOOR = 1e-4  # floor of s_xy (length unit) and s_theta (rad)
SIGMA_FLOOR = 1e-4  # floor of the sensor sigmas (length unit, rad)
MAX_ITERATIONS = 500
START_TIE = 1e-9  # relative error difference below which two starts count as equal
ODOMETRY_WINDOW = 20  # steps per window of the odometry fit (module docstring)
DATASETS = {"victoria-park": "victoria_park.txt"}  # name -> GTSAM example data file


@dataclass(frozen=True)
class IsamFile:
    """The parsed content of an iSAM file: T steps, N sightings.

    pose_ids (T + 1,): the pose ids in order (the start pose first).
    controls (T, 3): (dx, dy, dtheta) per step, dtheta wrapped.
    odometry_cov (T, 3, 3): the file's covariance of each control.
    obs_step (N,): the step at whose end each sighting is made.
    obs_z (N, 2): (range, bearing) of each sighting.
    obs_ids (N,): the file's landmark id of each sighting.
    sighting_cov (N, 2, 2): the file's x-y covariance of each sighting (robot frame).
    sha256: the file's SHA-256 (hex).
    """

    path: Path
    pose_ids: np.ndarray
    controls: np.ndarray
    odometry_cov: np.ndarray
    obs_step: np.ndarray
    obs_z: np.ndarray
    obs_ids: np.ndarray
    sighting_cov: np.ndarray
    sha256: str


def is_isam_file(path: Path) -> bool:
    """Whether the first record of a file is an ODOMETRY or LANDMARK line."""
    path = Path(path)
    if not path.is_file():
        return False
    try:
        with path.open(encoding="utf-8") as f:
            for line in f:
                tokens = line.split()
                if tokens and not tokens[0].startswith("#"):
                    return tokens[0] in TAGS
    except (OSError, UnicodeDecodeError):
        return False
    return False


def dataset_path(name: str) -> Path:
    """The file of a named dataset (DATASETS), found through gtsam.findExampleDataFile."""
    import gtsam

    try:
        return Path(gtsam.findExampleDataFile(DATASETS[name]))
    except (RuntimeError, IndexError) as exc:
        raise LogFormatError(name, f"GTSAM's example file {DATASETS[name]} not found ({exc})"
                             ) from None


def _integer(path: Path, line_no: int, value: float, what: str) -> int:
    if value != math.floor(value) or value < 0:
        raise LogFormatError(path, f"{what} must be a non-negative integer, got {value!r}", line_no)
    return int(value)


def _positive_definite(path: Path, line_no: int, cov: np.ndarray) -> None:
    if np.linalg.eigvalsh(cov)[0] <= 0:
        raise LogFormatError(path, "covariance is not positive definite", line_no)


def parse_isam(path: str | Path) -> IsamFile:
    """Parse and check an iSAM file (rules in the module docstring); LogFormatError names
    file:line for an unknown line type, a wrong field count, a non-number, a non-finite value,
    a non-integer or negative id, a pose id that is not the current pose or does not increase,
    a LANDMARK line before any ODOMETRY line, a sighting at range 0, a covariance that is not
    positive definite, or a file without ODOMETRY lines."""
    path = Path(path)
    lines = read_lines(path)
    pose_ids: list[int] = []
    controls: list[list[float]] = []
    odo_cov: list[np.ndarray] = []
    obs_step: list[int] = []
    obs_xy: list[list[float]] = []
    obs_ids: list[int] = []
    obs_cov: list[np.ndarray] = []
    for line_no, line in lines:
        if line.startswith("#"):
            continue
        tag, *tokens = line.split()
        if tag not in TAGS:
            raise LogFormatError(path, f"unknown line type {tag!r}; known: {', '.join(TAGS)}",
                                 line_no)
        if len(tokens) != TAGS[tag]:
            raise LogFormatError(path, f"{tag} needs {TAGS[tag]} fields, got {len(tokens)}",
                                 line_no)
        v = parse_floats(path, line_no, tokens)
        if tag == "ODOMETRY":
            id1 = _integer(path, line_no, v[0], "pose id")
            id2 = _integer(path, line_no, v[1], "pose id")
            if pose_ids and id1 != pose_ids[-1]:
                raise LogFormatError(path, f"ODOMETRY from pose {id1}, but the current pose is "
                                     f"{pose_ids[-1]}", line_no)
            if id2 <= id1:
                raise LogFormatError(path, f"pose ids must increase: ODOMETRY {id1} -> {id2}",
                                     line_no)
            c = v[5:]
            cov = np.array([[c[0], c[1], c[2]], [c[1], c[3], c[4]], [c[2], c[4], c[5]]])
            _positive_definite(path, line_no, cov)
            if not pose_ids:
                pose_ids.append(id1)
            pose_ids.append(id2)
            controls.append([v[2], v[3], float(wrap_angle(v[4]))])
            odo_cov.append(cov)
        else:
            pose = _integer(path, line_no, v[0], "pose id")
            landmark = _integer(path, line_no, v[1], "landmark id")
            if not pose_ids:
                raise LogFormatError(path, "LANDMARK line before any ODOMETRY line: no pose yet",
                                     line_no)
            if pose != pose_ids[-1]:
                known = pose in pose_ids
                why = "an earlier pose (sightings must come in time order)" if known else \
                    "an unknown pose id"
                raise LogFormatError(path, f"LANDMARK from pose {pose}: {why}; the current pose "
                                     f"is {pose_ids[-1]}", line_no)
            if v[2] == 0.0 and v[3] == 0.0:
                raise LogFormatError(path, "LANDMARK at the robot's own position (range 0)",
                                     line_no)
            cov = np.array([[v[4], v[5]], [v[5], v[6]]])
            _positive_definite(path, line_no, cov)
            obs_step.append(len(controls) - 1)
            obs_xy.append(v[2:4])
            obs_ids.append(landmark)
            obs_cov.append(cov)
    if not controls:
        raise LogFormatError(path, "no ODOMETRY lines (an empty log)")
    xy = np.array(obs_xy, dtype=float).reshape(-1, 2)
    # a sighting in the robot frame is h of that point seen from the origin (sensor offset 0)
    obs_z = expected_measurement(np.zeros(3), xy, 0.0)
    return IsamFile(
        path=path,
        pose_ids=np.array(pose_ids, dtype=int),
        controls=np.array(controls, dtype=float),
        odometry_cov=np.array(odo_cov, dtype=float),
        obs_step=np.array(obs_step, dtype=int),
        obs_z=obs_z,
        obs_ids=np.array(obs_ids, dtype=int),
        sighting_cov=np.array(obs_cov, dtype=float).reshape(-1, 2, 2),
        sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
    )


# ---------------------------------------------------------------------------------------------
# The reference: the batch optimum with the file's associations


@dataclass(frozen=True)
class Reference:
    """The batch optimum and the noise derived with it.

    poses (T + 1, 3): x, y, theta of every pose (the start pose first), heading wrapped.
    landmark_ids (L,), landmarks (L, 2): the landmarks' ids (sorted) and positions.
    motion, sensor: the derived noise model the optimum was solved with (module docstring).
    stats: solve times, iterations, errors and the derivation's figures.
    """

    poses: np.ndarray
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    motion: OdometryIncrement
    sensor: RangeBearingSensor
    stats: dict[str, Any]


def _file_noise(f: IsamFile) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """GTSAM load2D's noise for the file: per ODOMETRY line the covariance (3, 3); per LANDMARK
    line the sigmas (bearing, range)."""
    sig = []
    for c in f.sighting_cov:
        if abs(c[0, 0] - c[1, 1]) < 1e-4:
            sig.append(np.array([math.sqrt(c[0, 0] / 10.0), math.sqrt(c[0, 0])]))
        else:
            sig.append(np.array([1.0, 1.0]))
    return list(f.odometry_cov), sig


def _model_noise(f: IsamFile, motion: OdometryIncrement, sensor: RangeBearingSensor
                 ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    M = motion.control_covariance(f.controls)
    sig = np.tile([sensor.sigma_bearing, sensor.sigma_range], (len(f.obs_z), 1))
    return list(M), list(sig)


def _factors(f: IsamFile, odometry_cov: list[np.ndarray], sighting_sigmas: list[np.ndarray]
             ) -> tuple[Any, list[Any], list[list[Any]]]:
    """The file's graph as factors: the start prior, per step its BetweenFactorPose2 and the
    BearingRangeFactor2D (Huber-wrapped) of the sightings made at its end."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    prior = gtsam.PriorFactorPose2(X(0), gtsam.Pose2(0.0, 0.0, 0.0),
                                   gtsam.noiseModel.Gaussian.Covariance(START_COV))
    T = len(f.controls)
    odometry = [gtsam.BetweenFactorPose2(X(k), X(k + 1), gtsam.Pose2(*f.controls[k]),
                                         gtsam.noiseModel.Gaussian.Covariance(odometry_cov[k]))
                for k in range(T)]
    huber = gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K)
    sightings: list[list[Any]] = [[] for _ in range(T)]
    for n in range(len(f.obs_z)):
        noise = gtsam.noiseModel.Robust.Create(
            huber, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sighting_sigmas[n], dtype=float)))
        k = int(f.obs_step[n])
        sightings[k].append(gtsam.BearingRangeFactor2D(
            X(k + 1), L(int(f.obs_ids[n])), gtsam.Rot2(float(f.obs_z[n, 1])),
            float(f.obs_z[n, 0]), noise))
    return prior, odometry, sightings


def dead_reckoning_start(f: IsamFile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(poses (T + 1, 3), landmark ids (L,), landmarks (L, 2)): the odometry composed from the
    start, each landmark at its first sighting."""
    motion = OdometryIncrement()
    T = len(f.controls)
    poses = np.zeros((T + 1, 3))
    for k in range(T):
        poses[k + 1] = motion.move(poses[k], f.controls[k])
    ids, first = np.unique(f.obs_ids, return_index=True)
    lms = inverse_measurement(poses[f.obs_step[first] + 1], f.obs_z[first], 0.0)
    return poses, ids, lms.reshape(-1, 2)


def incremental_start(f: IsamFile, odometry_cov: list[np.ndarray],
                      sighting_sigmas: list[np.ndarray]
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(poses (T + 1, 3), landmark ids (L,), landmarks (L, 2)): iSAM2 over the file's graph in
    time order, one update per step, each new pose predicted from the last estimate and each new
    landmark started at its first sighting from it. QR factorisation: Victoria Park's long
    chains of tight headings under loose positions defeat Cholesky. Raises GTSAM's errors."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    prior, odometry, sightings = _factors(f, odometry_cov, sighting_sigmas)
    params = gtsam.ISAM2Params()
    params.setFactorization("QR")
    isam = gtsam.ISAM2(params)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(prior)
    values.insert(X(0), gtsam.Pose2(0.0, 0.0, 0.0))
    isam.update(graph, values)
    bounds = np.searchsorted(f.obs_step, np.arange(len(f.controls) + 1))  # in time order
    motion = OdometryIncrement()
    xk = np.zeros(3)
    started: set[int] = set()
    for k, between in enumerate(odometry):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(between)
        xk = motion.move(xk, f.controls[k])
        values.insert(X(k + 1), gtsam.Pose2(*xk))
        for n in range(bounds[k], bounds[k + 1]):
            j = int(f.obs_ids[n])
            if j not in started:
                values.insert(L(j), gtsam.Point2(*inverse_measurement(xk, f.obs_z[n], 0.0)))
                started.add(j)
        for factor in sightings[k]:
            graph.add(factor)
        isam.update(graph, values)
        pose = isam.calculateEstimatePose2(X(k + 1))
        xk = np.array([pose.x(), pose.y(), pose.theta()])
    return _solution(isam.calculateEstimate(), f)


def _solution(values: Any, f: IsamFile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(poses (T + 1, 3), landmark ids (L,), landmarks (L, 2)) of GTSAM values over the file's
    variables, headings wrapped."""
    from gtsam.symbol_shorthand import L, X

    poses = np.array([[p.x(), p.y(), p.theta()] for p in
                      (values.atPose2(X(k)) for k in range(len(f.controls) + 1))])
    poses[:, 2] = wrap_angle(poses[:, 2])
    ids = np.unique(f.obs_ids)
    return poses, ids, np.array([values.atPoint2(L(int(j))) for j in ids]).reshape(-1, 2)


def solve_reference(f: IsamFile, odometry_cov: list[np.ndarray], sighting_sigmas: list[np.ndarray],
                    initial: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """The batch optimum of the file's graph with the given noise (module docstring).

    odometry_cov: per step the (3, 3) covariance of the BetweenFactorPose2.
    sighting_sigmas: per sighting the (2,) sigmas (bearing, range), Huber-wrapped.
    initial: (poses (T + 1, 3), landmark ids (L,), landmarks (L, 2)) to start from. Default:
        Levenberg-Marquardt from both :func:`dead_reckoning_start` and
        :func:`incremental_start`, keeping the solution of the lower error (the incremental one
        only when lower by more than START_TIE, relatively; an iSAM2 pass that GTSAM refuses is
        left out).
    Returns (poses (T + 1, 3), landmark ids (L,), landmarks (L, 2), stats); stats["start"]
    names the start of the solution, stats["start_errors"] each start's final error (or why
    it was refused), stats["seconds"] the time of every start, stats["iterations"] those of
    the kept solve.
    """
    if initial is not None:
        return _levenberg_marquardt(f, odometry_cov, sighting_sigmas, initial, "given")
    t0 = time.perf_counter()
    best = _levenberg_marquardt(f, odometry_cov, sighting_sigmas, dead_reckoning_start(f),
                                "dead reckoning")
    errors: dict[str, float | str] = {"dead reckoning": best[3]["error"]}
    try:
        start = incremental_start(f, odometry_cov, sighting_sigmas)
    except RuntimeError as e:   # GTSAM's errors (an indeterminate system): that start is left out
        errors["incremental"] = f"refused: {' '.join(str(e).split())[:200]}"
    else:
        other = _levenberg_marquardt(f, odometry_cov, sighting_sigmas, start, "incremental")
        errors["incremental"] = other[3]["error"]
        # lower by more than round-off: exact data end both starts at zero error
        if other[3]["error"] < best[3]["error"] * (1.0 - START_TIE):
            best = other
    best[3]["seconds"] = time.perf_counter() - t0   # every start's, as documented
    best[3]["start_errors"] = errors
    return best


def _levenberg_marquardt(f: IsamFile, odometry_cov: list[np.ndarray],
                         sighting_sigmas: list[np.ndarray],
                         initial: tuple[np.ndarray, np.ndarray, np.ndarray], start: str
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """Levenberg-Marquardt on the file's graph from ``initial``; see :func:`solve_reference`."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    T = len(f.controls)
    ids = np.unique(f.obs_ids)
    poses, init_ids, lms = initial
    if not np.array_equal(init_ids, ids):
        raise ValueError("initial landmark ids differ from the file's")
    prior, odometry, sightings = _factors(f, odometry_cov, sighting_sigmas)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(prior)
    for factor in odometry:
        graph.add(factor)
    for step in sightings:
        for factor in step:
            graph.add(factor)
    values = gtsam.Values()
    for k in range(T + 1):
        values.insert(X(k), gtsam.Pose2(*poses[k]))
    for j, lm in zip(ids, lms, strict=True):
        values.insert(L(int(j)), gtsam.Point2(*lm))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(MAX_ITERATIONS)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    seconds = time.perf_counter() - t0
    out_poses, _, out_lms = _solution(result, f)
    stats = {"seconds": seconds, "iterations": int(opt.iterations()),
             "error": float(graph.error(result)), "factors": int(graph.size()), "start": start}
    return out_poses, ids, out_lms, stats


def _median_regression(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Non-negative theta minimising sum |y - A theta| (A (n, p), y (n,)): the linear program
    min 1^T (s+ + s-) subject to A theta + s+ - s- = y, theta, s+, s- >= 0."""
    from scipy.optimize import linprog
    from scipy.sparse import csr_matrix, eye, hstack

    n, p = A.shape
    col = np.max(np.abs(A), axis=0)
    col[col == 0] = 1.0
    scale = float(np.median(np.abs(y))) or 1.0
    A_eq = hstack([csr_matrix(A / col), eye(n), -eye(n)], format="csr")
    c = np.concatenate([np.zeros(p), np.ones(2 * n)])
    res = linprog(c, A_eq=A_eq, b_eq=y / scale, bounds=(0, None), method="highs-ipm")
    if not res.success:
        raise RuntimeError(f"median regression failed: {res.message}")
    return res.x[:p] / col * scale


def motion_variances(motion: OdometryIncrement) -> tuple[float, ...]:
    """The squared constants (k_along^2, k_across^2, k_turn^2, k_yaw_per_travel^2, s_xy^2,
    s_theta^2) in which OdometryIncrement.control_covariance is linear."""
    return (motion.k_along**2, motion.k_across**2, motion.k_turn**2,
            motion.k_yaw_per_travel**2, motion.s_xy**2, motion.s_theta**2)


def window_errors(controls: np.ndarray, poses: np.ndarray, window: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Odometry errors over consecutive windows of ``window`` steps and their noise basis.

    controls (T, 3); poses (T + 1, 3) the reference. For each of the n = T // window windows the
    controls are composed from the identity (x_{i+1} = g(x_i, u_i)) and the error is
    e = x_window - (x_ref[start]^-1 x_ref[end]) (heading wrapped), in the window's start frame.
    The composition's covariance is linear in the squared constants theta_c
    (:func:`motion_variances`): Sigma = sum_c theta_c B_c, with B_c propagated like a covariance,
    B_c <- G B_c G^T + V D_c(u) V^T, where G = dg/dx, V = dg/du and D_c(u) the c-th term of
    M(u) (for example diag(d^2, 0, 0) for k_along). Returns (e (n, 3), B (6, n, 3, 3)).
    """
    model = OdometryIncrement()
    T = len(controls)
    n = T // window
    U = controls[: n * window].reshape(n, window, 3)
    x = np.zeros((n, 3))
    B = np.zeros((6, n, 3, 3))
    for i in range(window):
        u = U[:, i]
        G = model.jacobian_state(x, u)
        V = model.jacobian_control(x, u)
        d2 = u[:, 0] ** 2 + u[:, 1] ** 2
        turn2 = wrap_angle(u[:, 2]) ** 2
        D = np.zeros((6, n, 3, 3))
        D[0, :, 0, 0] = d2
        D[1, :, 1, 1] = d2
        D[2, :, 2, 2] = turn2
        D[3, :, 2, 2] = d2
        D[4, :, 0, 0] = D[4, :, 1, 1] = 1.0
        D[5, :, 2, 2] = 1.0
        Gt = np.swapaxes(G, -1, -2)
        B = G @ B @ Gt + V @ D @ np.swapaxes(V, -1, -2)
        x = model.move(x, u)
    a, b = poses[0 : n * window : window], poses[window : n * window + 1 : window]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dxy = b[:, :2] - a[:, :2]
    rel = np.column_stack([c * dxy[:, 0] + s * dxy[:, 1], -s * dxy[:, 0] + c * dxy[:, 1],
                           wrap_angle(b[:, 2] - a[:, 2])])
    e = x - rel
    e[:, 2] = wrap_angle(e[:, 2])
    return e, B


def derive_noise(f: IsamFile, poses: np.ndarray, landmark_ids: np.ndarray,
                 landmarks: np.ndarray, window: int = ODOMETRY_WINDOW
                 ) -> tuple[OdometryIncrement, RangeBearingSensor, dict[str, float]]:
    """The noise model from the residuals against poses (T + 1, 3) and landmarks (L, 2) (rule in
    the module docstring). Returns (motion, sensor, figures): the figures add the residuals'
    RMS (``rms_*``), medians (``bias_*``) and the fraction of sightings outside the 99 %
    chi-square gate of the derived Q (``outside_gate_99``)."""
    from scipy.stats import chi2, median_abs_deviation

    index = np.searchsorted(landmark_ids, f.obs_ids)
    z_hat = expected_measurement(poses[f.obs_step + 1], landmarks[index], 0.0)
    res = measurement_residual(f.obs_z, z_hat)
    out: dict[str, float] = {}
    sig = []
    for j, name in enumerate(("range", "bearing")):
        r = res[:, j] if len(res) else np.zeros(1)
        sig.append(max(float(median_abs_deviation(r, scale="normal")), SIGMA_FLOOR))
        out[f"rms_{name}"] = float(np.sqrt(np.mean(r**2)))
        out[f"bias_{name}"] = float(np.median(r))
    if len(res):
        d2 = (res[:, 0] / sig[0]) ** 2 + (res[:, 1] / sig[1]) ** 2
        out["outside_gate_99"] = float(np.mean(d2 > chi2.ppf(0.99, 2)))
    z = f.obs_z if len(f.obs_z) else np.array([[0.0, -math.pi], [0.0, math.pi]])
    sensor = RangeBearingSensor(offset=0.0, sigma_range=sig[0], sigma_bearing=sig[1],
                                fov_min=max(-math.pi, float(z[:, 1].min())),
                                fov_max=min(math.pi, float(z[:, 1].max())),
                                max_range=float(z[:, 0].max()) if len(f.obs_z) else math.inf)

    W = max(1, min(window, len(f.controls)))
    e, B = window_errors(f.controls, poses, W)
    y = np.concatenate([e[:, j] ** 2 for j in range(3)])
    A = CHI2_1_MEDIAN * np.concatenate([B[:, :, j, j].T for j in range(3)])
    theta = [float(t) for t in np.sqrt(_median_regression(A, y))]
    motion = OdometryIncrement(k_along=theta[0], k_across=theta[1], k_turn=theta[2],
                               k_yaw_per_travel=theta[3], s_xy=max(theta[4], S_FLOOR),
                               s_theta=max(theta[5], S_FLOOR))
    out["odometry_window"] = W
    for j, name in enumerate(("dx", "dy", "dtheta")):
        out[f"robust_window_{name}"] = float(np.sqrt(np.median(e[:, j] ** 2) / CHI2_1_MEDIAN))
    Sigma = np.einsum("c,cwij->wij", np.array(motion_variances(motion)), B)
    var = np.diagonal(Sigma, axis1=-2, axis2=-1)
    out["window_chi2_median"] = float(np.median(np.sum(e**2 / var, axis=1)))
    return motion, sensor, out


def compute_reference(f: IsamFile) -> Reference:
    """Solve with the file's noise, derive the noise from that optimum, solve again with the
    derived noise: the second optimum is the reference, the derived noise the log's (module
    docstring). ``stats["rederived"]`` holds the noise derived once more from the reference,
    for information only (residuals against an optimum shrink where the optimum can absorb
    them, so iterating this rule drifts towards ever smaller sigmas)."""
    odo, sig = _file_noise(f)
    p0, ids, l0, s0 = solve_reference(f, odo, sig)
    motion, sensor, figures = derive_noise(f, p0, ids, l0)
    p1, _, l1, s1 = solve_reference(f, *_model_noise(f, motion, sensor), initial=(p0, ids, l0))
    m2, q2, figures2 = derive_noise(f, p1, ids, l1)
    stats = {
        "seconds": s0["seconds"] + s1["seconds"],
        "file_noise_solve": {**s0, "chi2_per_factor": 2 * s0["error"] / s0["factors"]},
        "reference_solve": {**s1, "chi2_per_factor": 2 * s1["error"] / s1["factors"]},
        "noise_figures": figures,
        "rederived": {"motion": m2.to_dict(), "sensor": q2.to_dict(), "figures": figures2},
    }
    return Reference(poses=p1, landmark_ids=ids, landmarks=l1, motion=motion, sensor=sensor,
                     stats=stats)


# ---------------------------------------------------------------------------------------------
# The cache


def cache_dir() -> Path:
    """$SLAM_COMPARE_CACHE, else $XDG_CACHE_HOME/slam-compare, else ~/.cache/slam-compare."""
    if os.environ.get("SLAM_COMPARE_CACHE"):
        return Path(os.environ["SLAM_COMPARE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "slam-compare"


def cache_path(sha256: str) -> Path:
    return cache_dir() / f"isam-reference-v{REFERENCE_VERSION}-{sha256}.npz"


def _save(path: Path, ref: Reference) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"motion": ref.motion.to_dict(), "sensor": ref.sensor.to_dict(), "stats": ref.stats}
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
    np.savez(tmp, poses=ref.poses, landmark_ids=ref.landmark_ids, landmarks=ref.landmarks,
             meta=np.array(json.dumps(meta)))
    os.replace(tmp, path)


STATS_KEYS = {"seconds", "file_noise_solve", "reference_solve", "noise_figures", "rederived"}


def _load(path: Path) -> Reference | None:
    try:
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            motion = dict(meta["motion"])
            motion.pop("model")
            if not set(meta["stats"]) >= STATS_KEYS:
                return None
            return Reference(poses=data["poses"], landmark_ids=data["landmark_ids"],
                             landmarks=data["landmarks"], motion=OdometryIncrement(**motion),
                             sensor=RangeBearingSensor(**meta["sensor"]), stats=meta["stats"])
    except (OSError, ValueError, KeyError, TypeError):
        return None  # a missing or unreadable cache entry is recomputed


def reference(f: IsamFile) -> tuple[Reference, bool]:
    """The file's reference from the cache, or computed and cached. Returns (reference, whether
    it came from the cache)."""
    path = cache_path(f.sha256)
    ref = _load(path) if path.is_file() else None
    if ref is not None and len(ref.poses) == len(f.pose_ids):
        return ref, True
    # progress on long work: the solve takes a minute on Victoria Park and says nothing itself
    print(f"{f.path.name}: computing the reference (a batch solve with the file's associations, "
          f"once per file; about a minute for Victoria Park), to be cached in {path}",
          file=sys.stderr, flush=True)
    ref = compute_reference(f)
    with contextlib.suppress(OSError):  # an unwritable cache costs time, not correctness
        _save(path, ref)
    return ref, False


# ---------------------------------------------------------------------------------------------
# The reader


def read_isam(path: str | Path, *, name: str | None = None, length_unit: str = "m") -> Log:
    """Read an iSAM-format 2-D file as a Log (rules in the module docstring).

    name: the log's name (default the file's stem). length_unit: the file's (it does not say).
    """
    path = Path(path)
    f = parse_isam(path)
    ref, cached = reference(f)
    T = len(f.controls)
    counts = np.bincount(f.obs_step, minlength=T)
    info: dict[str, Any] = {
        "format": "isam",
        "path": str(path),
        "sha256": f.sha256,
        "reference": REFERENCE_TEXT,
        "reference_rule": ("GTSAM Levenberg-Marquardt over the whole graph, from the lower-error "
                           "of two starts (dead reckoning, an incremental iSAM2 solve): prior on "
                           "the start pose, BetweenFactorPose2 per ODOMETRY line, "
                           "BearingRangeFactor2D with a "
                           f"Huber kernel (k = {HUBER_K}) per LANDMARK line; noise derived from the "
                           "residuals (1.4826 MAD for the sensor, median regression for the "
                           "odometry), not the file's"),
        "reference_solve_seconds": ref.stats["seconds"],
        "reference_iterations": ref.stats["reference_solve"]["iterations"],
        "reference_chi2_per_factor": ref.stats["reference_solve"]["chi2_per_factor"],
        "reference_from_cache": cached,
        "reference_cache": str(cache_path(f.sha256)),
        "file_noise_chi2_per_factor": ref.stats["file_noise_solve"]["chi2_per_factor"],
        "reference_start": ref.stats["file_noise_solve"].get("start"),
        "reference_start_errors": ref.stats["file_noise_solve"].get("start_errors"),
        "noise_figures": ref.stats["noise_figures"],
        "noise_rederived": ref.stats["rederived"],
        "timestamps": "step numbers (the file has no times)",
        "pose_ids": [int(f.pose_ids[0]), int(f.pose_ids[-1])],
        "sightings": len(f.obs_z),
        "distinct_landmarks": len(ref.landmark_ids),
    }
    return Log(
        name=name or path.stem,
        length_unit=length_unit,
        timestamps=np.arange(1, T + 1, dtype=float),
        controls=f.controls,
        obs_start=np.concatenate([[0], np.cumsum(counts)]),
        obs_z=f.obs_z,
        motion=ref.motion,
        sensor=ref.sensor,
        start_pose=np.zeros(3),
        start_cov=START_COV.copy(),
        truth_xy=ref.poses[1:, :2].copy(),
        truth_heading=ref.poses[1:, 2].copy(),
        truth_point="centre",
        landmarks=ref.landmarks,
        landmark_ids=ref.landmark_ids,
        truth_ids=f.obs_ids,
        min_likelihood=None,
        info=info,
    )


def nearest_neighbour_agreement(log: Log) -> float:
    """The fraction of observations whose smallest-Mahalanobis landmark (innovation covariance
    Q, the log's true poses and map) is the one ``truth_ids`` names: the ceiling of a
    nearest-neighbour association that knew the poses and the map."""
    poses = np.column_stack([log.truth_xy, log.truth_heading])[log.obs_step]
    z_hat = expected_measurement(poses[:, None, :], log.landmarks[None, :, :], log.sensor.offset)
    res = measurement_residual(log.obs_z[:, None, :], z_hat)
    d2 = (res[..., 0] / log.sensor.sigma_range) ** 2 + (res[..., 1] / log.sensor.sigma_bearing) ** 2
    chosen = log.landmark_ids[np.argmin(d2, axis=1)]
    return float(np.mean(chosen == log.truth_ids))
