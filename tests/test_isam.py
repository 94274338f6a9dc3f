"""The iSAM reader: parsing, the reference optimum, the noise rule, the cache, bad input, real data.

The synthetic file is exact: a robot drives 1 m, turns left by 90 degrees while driving 1 m,
then drives 2 m, and sights two landmarks at (4, 4) and (0, 3) (robot-frame positions worked
out by hand below), so its reference must be that very path and map.
"""

from __future__ import annotations

import html
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from comparisons.errors import LogFormatError
from comparisons.logs import detect_format, isam, read_log
from comparisons.logs.isam import (
    DATASETS,
    REFERENCE_TEXT,
    S_FLOOR,
    IsamFile,
    cache_dir,
    cache_path,
    dataset_path,
    derive_noise,
    is_isam_file,
    motion_variances,
    nearest_neighbour_agreement,
    parse_isam,
    read_isam,
    window_errors,
)
from estimators.models import OdometryIncrement, expected_measurement, wrap_angle

ODO_COV = "0.0001 0 0 4e-06 0 4e-06"
LM_COV = "0.4 0 0.4"
# Poses after each step: (1, 0, 0), (2, 0, pi/2), (2, 1, pi/2), (2, 2, pi/2).
# Landmark 100 at (4, 4): from (1, 0, 0) at (3, 4); from (2, 0, pi/2) at (4, -2); from
# (2, 2, pi/2) at (2, -2). Landmark 7 at (0, 3): from (2, 1, pi/2) at (2, 2).
LINES = [
    f"ODOMETRY 0 1 1 0 0 {ODO_COV}",
    f"LANDMARK 1 100 3 4 {LM_COV}",
    f"ODOMETRY 1 2 1 0 {math.pi / 2!r} {ODO_COV}",
    f"LANDMARK 2 100 4 -2 {LM_COV}",
    f"ODOMETRY 2 3 1 0 0 {ODO_COV}",
    f"LANDMARK 3 7 2 2 {LM_COV}",
    f"ODOMETRY 3 5 1 0 0 {ODO_COV}",
    f"LANDMARK 5 100 2 -2 {LM_COV}",
]
TRUE_POSES = np.array([[0, 0, 0], [1, 0, 0], [2, 0, math.pi / 2], [2, 1, math.pi / 2],
                       [2, 2, math.pi / 2]], dtype=float)


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SLAM_COMPARE_CACHE", str(tmp_path / "cache"))


def write(tmp_path: Path, lines: list[str], name: str = "log.txt") -> Path:
    path = tmp_path / name
    path.write_text("".join(line + "\n" for line in lines))
    return path


# --- parsing ------------------------------------------------------------------------------------


def test_parse_by_hand(tmp_path):
    f = parse_isam(write(tmp_path, LINES))
    np.testing.assert_array_equal(f.pose_ids, [0, 1, 2, 3, 5])
    np.testing.assert_allclose(f.controls, [[1, 0, 0], [1, 0, math.pi / 2], [1, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(f.obs_step, [0, 1, 2, 3])
    np.testing.assert_array_equal(f.obs_ids, [100, 100, 7, 100])
    np.testing.assert_allclose(f.obs_z[:, 0], [5.0, math.sqrt(20), math.sqrt(8), math.sqrt(8)])
    np.testing.assert_allclose(f.obs_z[:, 1], [math.atan2(4, 3), math.atan2(-2, 4), math.pi / 4,
                                               -math.pi / 4])
    np.testing.assert_allclose(f.odometry_cov[0], np.diag([1e-4, 4e-6, 4e-6]))
    np.testing.assert_allclose(f.sighting_cov[0], np.diag([0.4, 0.4]))


def test_read_by_hand(tmp_path):
    log = read_isam(write(tmp_path, LINES))
    assert log.num_steps == 4 and log.num_observations == 4
    np.testing.assert_array_equal(log.obs_start, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(log.timestamps, [1, 2, 3, 4])
    np.testing.assert_array_equal(log.truth_ids, [100, 100, 7, 100])
    np.testing.assert_array_equal(log.landmark_ids, [7, 100])
    assert log.motion.name == "odometry_increment" and log.sensor.offset == 0.0
    assert log.name == "log" and log.info["format"] == "isam"
    assert log.info["reference"] == REFERENCE_TEXT
    assert log.summary()["reference"] == REFERENCE_TEXT  # reaches metrics.json
    # exact data: the reference is the generating path and map
    np.testing.assert_allclose(log.truth_xy, TRUE_POSES[1:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(log.truth_heading - TRUE_POSES[1:, 2]), 0, atol=1e-6)
    np.testing.assert_allclose(log.landmarks, [[0, 3], [4, 4]], atol=1e-6)
    np.testing.assert_allclose(log.start_pose, 0.0)


def test_nearest_neighbour_agreement(tmp_path):
    log = read_isam(write(tmp_path, LINES))
    assert nearest_neighbour_agreement(log) == 1.0
    wrong = np.array([100, 7, 7, 100])  # the second sighting is of landmark 100, not 7
    assert nearest_neighbour_agreement(replace(log, truth_ids=wrong)) == 0.75


def test_comments_blank_lines_crlf(tmp_path):
    path = tmp_path / "log.txt"
    path.write_bytes(("# a comment\r\n\r\n" + "\r\n".join(LINES)).encode())
    f = parse_isam(path)
    assert len(f.controls) == 4 and len(f.obs_z) == 4


def test_detection_and_read_log(tmp_path):
    path = write(tmp_path, LINES)
    assert is_isam_file(path)
    assert detect_format(path) == "isam"
    assert read_log(path).num_steps == 4
    assert read_log(path, format="isam").num_steps == 4
    other = write(tmp_path, ["1 2 3"], "other.txt")
    assert not is_isam_file(other)
    with pytest.raises(LogFormatError, match="not a log"):
        read_log(other)
    with pytest.raises(LogFormatError, match="unknown line type"):
        read_log(other, format="isam")


def test_cli_run_report_names_the_reference(tmp_path, capsys):
    """The reference is called what it is wherever the run speaks of its truth: the console,
    the report's head, legends and captions, summary.md."""
    from comparisons.cli import main

    path = write(tmp_path, LINES)
    out = tmp_path / "out"
    assert main(["run", "--log", str(path), "--estimators", "deadreckoning", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"no ground truth: the reference is a {REFERENCE_TEXT}" in said
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["log"]["reference"] == REFERENCE_TEXT
    page = (out / "report.html").read_text()
    assert html.escape(REFERENCE_TEXT) in page and 'id="reference-note"' in page
    assert "reference in black (stars: reference landmarks)" in page
    assert "no ground truth: its reference is a" in (out / "summary.md").read_text()
    log = read_log(path)
    assert (log.truth_name, log.truth_landmarks_name) == ("reference", "reference landmarks")


def test_cli_bad_file_exit_2(tmp_path, capsys):
    from comparisons.cli import main

    path = write(tmp_path, [LINES[0], "ODOMETRY 1 2 1 0"])
    assert main(["run", "--log", str(path), "--no-report", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"{path}:2:" in err


# --- bad input ----------------------------------------------------------------------------------

BAD = {
    "unknown tag": ([LINES[0], "VERTEX2 1 0 0 0"], 2, "unknown line type 'VERTEX2'"),
    "too few fields": ([LINES[0], "LANDMARK 1 100 3 4 0.4 0"], 2, "LANDMARK needs 7 fields, got 6"),
    "too many fields": ([f"ODOMETRY 0 1 1 0 0 {ODO_COV} 9"], 1, "ODOMETRY needs 11 fields, got 12"),
    "not a number": ([f"ODOMETRY 0 1 1 x 0 {ODO_COV}"], 1, "not a number: 'x'"),
    "nan": ([f"ODOMETRY 0 1 1 nan 0 {ODO_COV}"], 1, "must be finite"),
    "inf": ([LINES[0], "LANDMARK 1 100 inf 4 0.4 0 0.4"], 2, "must be finite"),
    "fractional id": ([f"ODOMETRY 0 1.5 1 0 0 {ODO_COV}"], 1, "pose id must be a non-negative integer"),
    "negative landmark id": ([LINES[0], "LANDMARK 1 -3 3 4 0.4 0 0.4"], 2,
                             "landmark id must be a non-negative integer"),
    "odometry not from the current pose": ([LINES[0], f"ODOMETRY 2 3 1 0 0 {ODO_COV}"], 2,
                                           "ODOMETRY from pose 2, but the current pose is 1"),
    "pose ids not increasing": ([LINES[0], f"ODOMETRY 1 1 1 0 0 {ODO_COV}"], 2,
                                "pose ids must increase"),
    "landmark before any odometry": (["LANDMARK 0 100 3 4 0.4 0 0.4", LINES[0]], 1,
                                     "LANDMARK line before any ODOMETRY line"),
    "landmark from an earlier pose": ([*LINES[:3], "LANDMARK 1 100 3 4 0.4 0 0.4"], 4,
                                      "an earlier pose"),
    "landmark from an unknown pose": ([*LINES[:2], "LANDMARK 9 100 3 4 0.4 0 0.4"], 3,
                                      "an unknown pose id"),
    "sighting at range 0": ([LINES[0], "LANDMARK 1 100 0 0 0.4 0 0.4"], 2, "range 0"),
    "odometry covariance not positive definite": (["ODOMETRY 0 1 1 0 0 0.0001 0 0 -4e-06 0 4e-06"],
                                                  1, "not positive definite"),
    "sighting covariance not positive definite": ([LINES[0], "LANDMARK 1 100 3 4 0.4 1 0.4"], 2,
                                                  "not positive definite"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input(tmp_path, case):
    lines, line_no, message = BAD[case]
    path = write(tmp_path, ["# header", *lines])
    with pytest.raises(LogFormatError) as info:
        read_isam(path)
    assert info.value.line == line_no + 1  # the header comment is line 1
    assert str(info.value).startswith(f"{path}:{line_no + 1}: ")
    assert message in str(info.value)


@pytest.mark.parametrize("lines", [[], ["# only a comment"]])
def test_no_odometry(tmp_path, lines):
    path = write(tmp_path, lines)
    with pytest.raises(LogFormatError, match="no ODOMETRY lines"):
        read_isam(path)


def test_missing_file(tmp_path):
    with pytest.raises(LogFormatError, match="no such file"):
        read_log(tmp_path / "absent.txt")


# --- the noise rule -----------------------------------------------------------------------------


def _synthetic_file(rng: np.random.Generator, motion: OdometryIncrement, T: int, sigma: tuple
                    ) -> tuple[IsamFile, np.ndarray, np.ndarray]:
    """A file whose controls are true increments plus motion noise and whose sightings are
    exact plus sensor noise, with its true poses (T + 1, 3) and landmarks (20, 2)."""
    true_u = np.column_stack([rng.uniform(0.5, 1.5, T), np.zeros(T), rng.uniform(-0.3, 0.3, T)])
    poses = np.zeros((T + 1, 3))
    for k in range(T):
        poses[k + 1] = motion.move(poses[k], true_u[k])
    std = np.sqrt(np.diagonal(motion.control_covariance(true_u), axis1=-2, axis2=-1))
    controls = true_u + rng.standard_normal((T, 3)) * std
    landmarks = rng.uniform(-20, 20, (20, 2))
    step = np.arange(T)
    ids = rng.integers(0, 20, T)
    z = expected_measurement(poses[step + 1], landmarks[ids], 0.0)
    z = z + rng.standard_normal(z.shape) * np.array(sigma)
    f = IsamFile(path=Path("synthetic"), pose_ids=np.arange(T + 1), controls=controls,
                 odometry_cov=np.zeros((T, 3, 3)), obs_step=step, obs_z=z, obs_ids=ids,
                 sighting_cov=np.zeros((T, 2, 2)), sha256="")
    return f, poses, landmarks


def test_derive_noise_recovers_the_generating_noise():
    rng = np.random.default_rng(5)
    truth = OdometryIncrement(k_along=0.05, k_across=0.02, k_turn=0.1, k_yaw_per_travel=0.01,
                              s_xy=0.01, s_theta=0.005)
    f, poses, landmarks = _synthetic_file(rng, truth, 6000, (0.1, 0.02))
    motion, sensor, _ = derive_noise(f, poses, np.arange(20), landmarks, window=1)
    assert sensor.sigma_range == pytest.approx(0.1, rel=0.05)
    assert sensor.sigma_bearing == pytest.approx(0.02, rel=0.05)
    # the field of view spans the sightings, within [-pi, pi] (noise pushes some past pi)
    assert sensor.fov_min == pytest.approx(max(-np.pi, f.obs_z[:, 1].min()))
    assert sensor.max_range == pytest.approx(f.obs_z[:, 0].max())
    # The dominant terms of each component (travel 0.5-1.5, turn up to 0.3).
    assert motion.k_along == pytest.approx(0.05, rel=0.15)
    assert motion.k_across == pytest.approx(0.02, rel=0.25)
    assert motion.k_turn == pytest.approx(0.1, rel=0.25)
    var = np.diagonal(motion.control_covariance(f.controls), axis1=-2, axis2=-1)
    true_var = np.diagonal(truth.control_covariance(f.controls), axis1=-2, axis2=-1)
    np.testing.assert_allclose(np.median(var / true_var, axis=0), 1.0, rtol=0.15)


def test_derive_noise_windowed_on_independent_noise():
    # Independent per-step noise, windows of 10 steps: the window's covariance is recovered,
    # and with it the per-step variances along the travel and of the turn (the per-step lateral
    # term is hidden under the lateral error the heading error causes over the window).
    rng = np.random.default_rng(6)
    truth = OdometryIncrement(k_along=0.05, k_across=0.03, k_turn=0.1, k_yaw_per_travel=0.02,
                              s_xy=0.01, s_theta=0.005)
    f, poses, landmarks = _synthetic_file(rng, truth, 20000, (0.1, 0.02))
    motion, _, _ = derive_noise(f, poses, np.arange(20), landmarks, window=10)
    var = np.diagonal(motion.control_covariance(f.controls), axis1=-2, axis2=-1)
    true_var = np.diagonal(truth.control_covariance(f.controls), axis1=-2, axis2=-1)
    np.testing.assert_allclose(np.median(var / true_var, axis=0)[[0, 2]], 1.0, rtol=0.3)
    _, B = window_errors(f.controls, poses, 10)
    window_var = np.einsum("c,cwjj->wj", np.array(motion_variances(motion)), B)
    true_window_var = np.einsum("c,cwjj->wj", np.array(motion_variances(truth)), B)
    np.testing.assert_allclose(np.median(window_var / true_window_var, axis=0), 1.0, rtol=0.2)


def test_derive_noise_floors_exact_data(tmp_path):
    f = parse_isam(write(tmp_path, LINES))
    motion, sensor, _ = derive_noise(f, TRUE_POSES, np.array([7, 100]),
                                     np.array([[0.0, 3.0], [4.0, 4.0]]))
    assert motion.s_xy == S_FLOOR and motion.s_theta == S_FLOOR
    assert sensor.sigma_range > 0 and sensor.sigma_bearing > 0


def test_window_errors_zero_for_the_true_path_and_covariance_basis():
    motion = OdometryIncrement()
    u = np.array([[1.0, 0.0, 0.2], [0.5, 0.1, -0.1], [1.0, 0.0, 0.0], [0.3, 0.0, 0.5]])
    poses = np.zeros((5, 3))
    for k in range(4):
        poses[k + 1] = motion.move(poses[k], u[k])
    e, B = window_errors(u, poses, 2)
    np.testing.assert_allclose(e, 0.0, atol=1e-12)
    # One window of one step: the basis is the model's covariance terms themselves.
    _, B1 = window_errors(u[:1], poses[:2], 1)
    d2 = 1.0
    np.testing.assert_allclose(B1[0, 0], np.diag([d2, 0, 0]))
    np.testing.assert_allclose(B1[2, 0], np.diag([0, 0, 0.04]))
    np.testing.assert_allclose(B1[4, 0], np.diag([1, 1, 0]))
    assert B.shape == (6, 2, 3, 3)


# --- the cache ----------------------------------------------------------------------------------


def test_cache_second_read_and_changed_file(tmp_path):
    path = write(tmp_path, LINES)
    first = read_isam(path)
    assert first.info["reference_from_cache"] is False
    assert Path(first.info["reference_cache"]).is_file()
    assert Path(first.info["reference_cache"]).parent == tmp_path / "cache"
    second = read_isam(path)
    assert second.info["reference_from_cache"] is True
    np.testing.assert_array_equal(second.truth_xy, first.truth_xy)
    np.testing.assert_array_equal(second.landmarks, first.landmarks)
    assert second.motion == first.motion and second.sensor == first.sensor
    assert second.info["reference_solve_seconds"] == first.info["reference_solve_seconds"]
    assert second.info["reference_start"] == first.info["reference_start"]
    assert second.info["reference_start_errors"] == first.info["reference_start_errors"]
    path.write_text(path.read_text() + "# changed\n")
    third = read_isam(path)
    assert third.info["sha256"] != first.info["sha256"]
    assert third.info["reference_from_cache"] is False


def test_corrupt_cache_is_recomputed(tmp_path):
    path = write(tmp_path, LINES)
    f = parse_isam(path)
    cache_path(f.sha256).parent.mkdir(parents=True)
    cache_path(f.sha256).write_bytes(b"not a cache")
    log = read_isam(path)
    assert log.info["reference_from_cache"] is False
    assert read_isam(path).info["reference_from_cache"] is True


def test_cache_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("SLAM_COMPARE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "slam-compare"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache_dir() == Path.home() / ".cache" / "slam-compare"
    monkeypatch.setenv("SLAM_COMPARE_CACHE", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"


# --- the real file ------------------------------------------------------------------------------


def test_victoria_park_file():
    f = parse_isam(dataset_path("victoria-park"))
    assert len(f.controls) == 6968
    assert len(f.obs_z) == 3640
    assert len(np.unique(f.obs_ids)) == 151
    assert set(DATASETS) == {"victoria-park"}


@pytest.mark.slow
def test_victoria_park_named_dataset(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no folder of that name here: the name is the dataset
    log = read_log(Path("victoria-park"))
    assert log.name == "victoria-park"
    assert log.num_steps == 6968 and log.num_observations == 3640
    assert len(log.landmark_ids) == 151
    assert np.all(np.isfinite(log.truth_xy)) and np.all(np.isfinite(log.truth_heading))
    assert log.info["reference"] == REFERENCE_TEXT
    assert log.info["reference_solve_seconds"] > 0
    # the derived noise fits the reference better than the file's own noise fits its optimum
    assert log.info["reference_chi2_per_factor"] < log.info["file_noise_chi2_per_factor"]
    # dead reckoning's start ends in a poorer local minimum (module docstring of isam.py)
    errors = log.info["reference_start_errors"]
    assert log.info["reference_start"] == "incremental"
    assert errors["incremental"] < 0.2 * errors["dead reckoning"]
    assert read_log("victoria-park").info["reference_from_cache"] is True


# --- the reference's starts ---------------------------------------------------------------------


def _file_noise_of(path: Path) -> tuple[IsamFile, list, list]:
    f = parse_isam(path)
    return (f, *isam._file_noise(f))


def test_incremental_start_is_the_exact_path_and_map(tmp_path):
    f, odo, sig = _file_noise_of(write(tmp_path, LINES))
    poses, ids, lms = isam.incremental_start(f, odo, sig)
    np.testing.assert_allclose(poses[:, :2], TRUE_POSES[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(poses[:, 2] - TRUE_POSES[:, 2]), 0.0, atol=1e-6)
    assert ids.tolist() == [7, 100]
    np.testing.assert_allclose(lms, [[0.0, 3.0], [4.0, 4.0]], atol=1e-6)


def test_incremental_start_follows_the_sightings_not_the_odometry(tmp_path):
    """Third step's odometry 0.3 m long: dead reckoning keeps the error, the incremental solve
    (like the batch optimum) pulls the path back towards the sightings."""
    lines = [line.replace("ODOMETRY 2 3 1 0 0", "ODOMETRY 2 3 1.3 0 0")
             .replace(ODO_COV, "0.01 0 0 0.0004 0 0.0004").replace(LM_COV, "0.0001 0 0.0001")
             for line in LINES]             # odometry 0.1 m, sightings 0.01 m: they correct it
    f, odo, sig = _file_noise_of(write(tmp_path, lines))
    dr = isam.dead_reckoning_start(f)
    inc = isam.incremental_start(f, odo, sig)
    opt = isam._levenberg_marquardt(f, odo, sig, dr, "dead reckoning")
    far = np.abs(dr[0] - opt[0])[:, :2].max()
    assert far > 0.1                                   # dead reckoning is off the optimum
    assert np.abs(inc[0] - opt[0])[:, :2].max() < 0.2 * far
    np.testing.assert_allclose(inc[2], opt[2], atol=0.2 * far)


_DEAD_RECKONING_START = isam.dead_reckoning_start


def _far_start(f: IsamFile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A start far from the optimum: dead reckoning turned by 2 rad, its poses moved by 5 m and
    its landmarks by -5 m."""
    poses, ids, lms = _DEAD_RECKONING_START(f)
    c, s = math.cos(2.0), math.sin(2.0)
    R = np.array([[c, -s], [s, c]])
    poses = np.column_stack([poses[:, :2] @ R.T + 5.0, poses[:, 2] + 2.0])
    return poses, ids, lms @ R.T - 5.0


@pytest.mark.parametrize("bad", ["dead reckoning", "incremental"])
def test_solve_reference_keeps_the_start_of_lower_error(tmp_path, monkeypatch, bad):
    f, odo, sig = _file_noise_of(write(tmp_path, LINES))
    # two iterations: the far start stays far, the good ones (exact data) converge in one
    monkeypatch.setattr(isam, "MAX_ITERATIONS", 2)
    if bad == "dead reckoning":
        monkeypatch.setattr(isam, "dead_reckoning_start", _far_start)
    else:
        monkeypatch.setattr(isam, "incremental_start", lambda f, o, s: _far_start(f))
    poses, _, lms, stats = isam.solve_reference(f, odo, sig)
    errors = stats["start_errors"]
    np.testing.assert_allclose(lms, [[0.0, 3.0], [4.0, 4.0]], atol=1e-4)
    assert set(errors) == {"dead reckoning", "incremental"}
    good = "incremental" if bad == "dead reckoning" else "dead reckoning"
    assert errors[good] < 1e-6 < errors[bad]         # the far start ends in a worse place
    assert stats["start"] == good and stats["error"] == errors[good]
    np.testing.assert_allclose(poses[:, :2], TRUE_POSES[:, :2], atol=1e-4)


def test_solve_reference_without_a_refused_incremental_start(tmp_path, monkeypatch):
    f, odo, sig = _file_noise_of(write(tmp_path, LINES))

    def refuse(*args: object) -> None:
        raise RuntimeError("Indeterminate linear system detected\n near variable x3")

    monkeypatch.setattr(isam, "incremental_start", refuse)
    poses, _, _, stats = isam.solve_reference(f, odo, sig)
    assert stats["start"] == "dead reckoning"
    assert stats["start_errors"]["incremental"].startswith("refused: Indeterminate linear")
    np.testing.assert_allclose(poses[:, :2], TRUE_POSES[:, :2], atol=1e-4)
    info = read_isam(write(tmp_path, LINES, "again.txt")).info
    assert info["reference_start"] == "dead reckoning"
    assert info["reference_start_errors"]["incremental"].startswith("refused: Indeterminate")
