"""The MRCLAM reader: step rule, odometry integration, ground truth, drops, bad input, real data.

Synthetic folders are generated in tmp_path: a robot drives piecewise-constant (v, omega) with
odometry at irregular times; its true path is integrated independently on a 1 ms grid (midpoint
rule, each reading held from its own time to the next's), the Vicon samples every 10 ms and the
measurements are exact range-bearings of true landmarks.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from comparisons.errors import LogFormatError
from comparisons.logs.log import UNKNOWN
from comparisons.logs.mrclam import (
    FOV_MAX,
    FOV_MIN,
    K_ACROSS,
    K_ALONG,
    K_TURN,
    K_YAW_PER_TRAVEL,
    MAX_RANGE,
    S_THETA,
    S_XY,
    S_XY_FLOOR,
    SIGMA_BEARING,
    SIGMA_RANGE,
    derive_noise_constants,
    interpolate_groundtruth,
    is_mrclam_folder,
    read_mrclam,
    step_end_times,
)
from estimators.models import OdometryIncrement, expected_measurement, wrap_angle

T_ABS = 1_248_444_000.0  # absolute Unix times as in the real files
HEADER = "# synthetic\n# MRCLAM-like\n# format\n# columns\n"
LANDMARKS = {6: (2.0, 1.0), 7: (2.2, 1.1), 8: (-1.0, 2.0), 9: (0.5, -1.5)}
BARCODES = {1: 5, 2: 14, 3: 41, 4: 32, 5: 23, 6: 63, 7: 81, 8: 7, 9: 70}


def _write(path: Path, rows: list[str]) -> None:
    path.write_text(HEADER + "".join(r + "\n" for r in rows))


def make_folder(root: Path, *, gt_end: float | None = None, seed: int = 3) -> dict:
    """Write a synthetic MRCLAM folder for robot 1; return the generating truth."""
    rng = np.random.default_rng(seed)
    dt = 0.001
    grid = np.round(np.arange(-1.0, 12.0 + dt / 2, dt), 3)  # Vicon starts 1 s before odometry
    # Odometry times: irregular 10-30 ms, starting at 0, one 0.6 s gap; one repeated time.
    steps = rng.integers(10, 31, size=2000)
    odo_idx = np.cumsum(np.concatenate([[1000], steps]))
    odo_idx = odo_idx[odo_idx < len(grid) - 1]
    gap = odo_idx[100]
    odo_idx = odo_idx[(odo_idx <= gap) | (odo_idx >= gap + 600)]
    odo_t = grid[odo_idx]
    v = np.where(odo_t < 4.0, 0.15, np.where(odo_t < 8.0, 0.08, 0.12))
    w = np.where(odo_t < 4.0, 0.6, np.where(odo_t < 8.0, -0.4, 0.9)) + 0.05 * np.sin(odo_t)
    # Reference path: the reading active at each grid time (forward hold; none before t = 0).
    active = np.searchsorted(odo_t, grid, side="right") - 1
    gv = np.where(active >= 0, v[np.clip(active, 0, None)], 0.0)
    gw = np.where(active >= 0, w[np.clip(active, 0, None)], 0.0)
    pose = np.zeros((len(grid), 3))
    pose[0] = (0.3, -0.2, 3.0)  # heading crosses +pi while turning left
    for j in range(1, len(grid)):
        x, y, th = pose[j - 1]
        mid = th + 0.5 * gw[j - 1] * dt
        pose[j] = (x + gv[j - 1] * dt * math.cos(mid), y + gv[j - 1] * dt * math.sin(mid),
                   th + gw[j - 1] * dt)
    # A repeated odometry timestamp: a bogus reading first; the later (true) one must win.
    odo_rows = [f"{T_ABS + t:.3f} {vi:.6f} {wi:.6f}" for t, vi, wi in zip(odo_t, v, w, strict=True)]
    odo_rows.insert(50, f"{T_ABS + odo_t[50]:.3f} 5.0 -3.0")
    _write(root / "Robot1_Odometry.dat", odo_rows)

    gt_idx = np.arange(0, len(grid), 10)
    if gt_end is not None:
        gt_idx = gt_idx[grid[gt_idx] <= gt_end]
    _write(root / "Robot1_Groundtruth.dat",
           [f"{T_ABS + grid[i]:.3f} {pose[i, 0]:.9f} {pose[i, 1]:.9f} "
            f"{float(wrap_angle(pose[i, 2])):.9f}" for i in gt_idx])

    # Measurements: (grid index, barcode) rows. 1 ms duplicates, a 2.5 s gap, a robot, a 43.
    lm_codes = [BARCODES[s] for s in LANDMARKS]
    meas_times = [0.5, 0.9, 1.3, 1.301, 1.8, 4.3, 4.3, 4.6, 5.2, 5.9, 6.5, 7.0, 7.002, 9.0, 10.4]
    rows, subjects, kinds = [], [], []
    for n, t in enumerate(meas_times):
        j = round((t + 1.0) / dt)
        code = lm_codes[n % len(lm_codes)]
        subject = next(s for s, b in BARCODES.items() if b == code)
        z = expected_measurement(pose[j], np.array(LANDMARKS[subject]), 0.0)
        rows.append(f"{T_ABS + grid[j]:.3f} {code} {z[0]:.9f} {z[1]:.9f}")
        subjects.append(subject)
        kinds.append("landmark")
        if n == 4:
            rows.append(f"{T_ABS + grid[j]:.3f} 14 2.5 0.1")  # robot 2
            kinds.append("robot")
        if n == 8:
            rows.append(f"{T_ABS + grid[j]:.3f} 43 3.0 -0.2")  # in no table
            kinds.append("unknown")
    _write(root / "Robot1_Measurement.dat", rows)
    _write(root / "Landmark_Groundtruth.dat",
           [f"{s} {x} {y} 0.0001 0.0001" for s, (x, y) in LANDMARKS.items()])
    _write(root / "Barcodes.dat", [f"{s} {b}" for s, b in BARCODES.items()])
    return {"grid": grid, "pose": pose, "meas_times": meas_times, "subjects": subjects,
            "kinds": kinds}


@pytest.fixture
def synth(tmp_path: Path) -> tuple[Path, dict]:
    return tmp_path, make_folder(tmp_path)


def dead_reckon(log) -> np.ndarray:
    poses = [log.start_pose]
    for u in log.controls:
        poses.append(log.motion.move(poses[-1], u))
    return np.array(poses[1:])


# --- synthetic: rules --------------------------------------------------------------------------


def test_detects_folder(synth):
    folder, _ = synth
    assert is_mrclam_folder(folder)
    assert not is_mrclam_folder(folder / "nowhere")


def test_steps_merge_split_and_counts(synth):
    folder, truth = synth
    log = read_mrclam(folder)
    kinds = np.array(truth["kinds"])
    assert log.info["dropped_robot_measurements"] == int(np.sum(kinds == "robot")) == 1
    assert log.info["dropped_unknown_barcodes"] == int(np.sum(kinds == "unknown")) == 1
    assert log.num_observations == len(truth["meas_times"])
    # Distinct times, minus the two 1-2 ms duplicates merged into their predecessors.
    times = np.array(truth["meas_times"])
    merged = int(np.sum(np.diff(np.unique(times)) < 0.005))
    assert merged == 2 and log.info["merged_measurement_times"] == merged
    meas_steps = len(np.unique(times)) - merged
    assert log.info["measurement_steps"] == meas_steps
    dt = np.diff(np.concatenate([[0.0], log.timestamps]))
    assert np.all(dt <= 1.0 + 1e-9) and np.all(dt >= 0)
    assert log.num_steps == meas_steps + log.info["filler_steps"]
    # 4.3 - 1.8 = 2.5 s -> 3 steps of 0.833 s; 9.0 - 7.002 and 10.4 - 9.0 -> 2 steps each.
    assert log.info["filler_steps"] == 2 + 1 + 1
    # Every observation sits at a step whose end time is its own time or within 5 ms after it.
    t_obs = log.timestamps[log.obs_step]
    assert np.all((t_obs - times >= -1e-6) & (t_obs - times < 0.005))
    assert log.info["repeated_odometry_times"] == 1


def test_truth_ids_and_landmarks(synth):
    folder, truth = synth
    log = read_mrclam(folder)
    np.testing.assert_array_equal(log.truth_ids, truth["subjects"])
    np.testing.assert_array_equal(log.landmark_ids, list(LANDMARKS))
    np.testing.assert_allclose(log.landmarks, list(LANDMARKS.values()))
    assert log.truth_point == "centre" and log.length_unit == "m"
    assert log.min_likelihood is None and log.sensor.offset == 0.0
    assert isinstance(log.motion, OdometryIncrement)


def test_dead_reckoning_reproduces_the_true_path(synth):
    """Exact arcs, forward hold and the last of a repeated timestamp: dead reckoning from the
    start pose follows the independently integrated path (a backward hold misses by cm)."""
    folder, truth = synth
    log = read_mrclam(folder)
    grid, pose = truth["grid"], truth["pose"]
    j0 = int(np.argmin(np.abs(grid - 0.0)))
    np.testing.assert_allclose(log.start_pose[:2], pose[j0, :2], atol=1e-6)
    dr = dead_reckon(log)
    assert np.all(np.isfinite(log.truth_xy))
    np.testing.assert_allclose(dr[:, :2], log.truth_xy, atol=2e-5)
    # Headings at the measurement steps against the reference itself (linear interpolation of
    # the 10 ms Vicon samples is not exact where omega changes).
    at = np.isin(np.round(log.timestamps, 6), np.round(truth["meas_times"], 6))
    assert at.sum() == log.info["measurement_steps"]
    j = np.round((log.timestamps[at] + 1.0) / 0.001).astype(int)
    np.testing.assert_allclose(dr[at, :2], pose[j, :2], atol=1e-5)
    assert np.max(np.abs(wrap_angle(dr[at, 2] - pose[j, 2]))) < 1e-5
    # The controls are increments in the frame of the step's start pose.
    assert np.all(np.abs(log.controls[:, 1]) < np.abs(log.controls[:, 0]) + 1e-12)


def test_observations_match_the_true_geometry(synth):
    folder, _ = synth
    log = read_mrclam(folder)
    pose = np.column_stack([log.truth_xy, log.truth_heading])[log.obs_step]
    lm = np.array([LANDMARKS[int(i)] for i in log.truth_ids])
    z_hat = expected_measurement(pose, lm, 0.0)
    # Within what 2 ms of motion at the merged duplicates can move them.
    assert np.max(np.abs(log.obs_z[:, 0] - z_hat[:, 0])) < 1e-3
    assert np.max(np.abs(wrap_angle(log.obs_z[:, 1] - z_hat[:, 1]))) < 2e-3


def test_heading_interpolates_across_the_wrap():
    t = np.array([0.0, 1.0])
    gt = np.column_stack([t, [0.0, 0.0], [0.0, 0.0], [math.pi - 0.1, -math.pi + 0.1]])
    mid = interpolate_groundtruth(gt, np.array([0.5, -0.1, 1.1]), 0.0)
    assert abs(wrap_angle(mid[0, 2] - math.pi)) < 1e-12
    assert np.all(np.isnan(mid[1:]))


def test_ground_truth_gap_gives_nan():
    gt = np.array([[0.0, 0, 0, 0], [0.5, 1, 0, 0], [3.0, 2, 0, 0], [3.5, 3, 0, 0]])
    out = interpolate_groundtruth(gt, np.array([0.25, 1.5, 3.25]), 0.0, max_gap=1.0)
    assert out[0, 0] == pytest.approx(0.5) and out[2, 0] == pytest.approx(2.5)
    assert np.isnan(out[1]).all()


def test_steps_outside_ground_truth_get_nan(tmp_path):
    make_folder(tmp_path, gt_end=6.0)
    log = read_mrclam(tmp_path)
    outside = log.timestamps > 6.0 + 1e-9
    assert outside.any() and (~outside).any()
    assert np.isnan(log.truth_xy[outside]).all() and np.isnan(log.truth_heading[outside]).all()
    assert np.isfinite(log.truth_xy[~outside]).all()
    assert log.info["steps_without_truth"] == int(outside.sum())


def test_step_end_times_rule():
    times, step, is_meas = step_end_times(np.array([0.2, 0.2, 0.203, 0.2055, 3.2]), 0.0)
    # 0.2 and 0.203 merge (anchored at 0.2); 0.2055 starts a new step; 3.2 - 0.2055 is split.
    assert is_meas.tolist() == [True, True, False, False, True]
    np.testing.assert_allclose(times[:2], [0.203, 0.2055])
    np.testing.assert_allclose(np.diff(times[1:]), (3.2 - 0.2055) / 3)
    assert step.tolist() == [0, 0, 0, 1, 4]


def test_unmapped_landmark_subject_is_unknown(tmp_path):
    make_folder(tmp_path)
    lines = (tmp_path / "Landmark_Groundtruth.dat").read_text().splitlines()
    (tmp_path / "Landmark_Groundtruth.dat").write_text(
        "\n".join(ln for ln in lines if not ln.startswith("9 ")) + "\n")
    log = read_mrclam(tmp_path)
    assert np.sum(log.truth_ids == UNKNOWN) == log.info["observations_without_landmark_truth"] > 0


# --- synthetic: bad input ----------------------------------------------------------------------


def _replace_line(path: Path, line_no: int, text: str | None) -> None:
    lines = path.read_text().splitlines()
    if text is None:
        del lines[line_no - 1]
    else:
        lines[line_no - 1] = text
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("name", ["Robot1_Odometry.dat", "Robot1_Measurement.dat",
                                  "Robot1_Groundtruth.dat", "Landmark_Groundtruth.dat",
                                  "Barcodes.dat"])
def test_missing_file(tmp_path, name):
    make_folder(tmp_path)
    (tmp_path / name).unlink()
    with pytest.raises(LogFormatError) as err:
        read_mrclam(tmp_path)
    assert err.value.path.name == name and name in str(err.value)


def test_missing_robot(tmp_path):
    make_folder(tmp_path)
    with pytest.raises(LogFormatError, match=r"Robot3_Odometry\.dat"):
        read_mrclam(tmp_path, robot=3)


CORRUPTIONS = [
    ("Robot1_Odometry.dat", 9, "{t} 0.1", "expected 3 fields"),            # truncated
    ("Robot1_Odometry.dat", 9, "{t} 0.1 0.2 0.3", "expected 3 fields"),    # too many
    ("Robot1_Odometry.dat", 9, "{t} fast 0.2", "not a number"),
    ("Robot1_Odometry.dat", 9, "{t} nan 0.2", "finite"),
    ("Robot1_Groundtruth.dat", 9, "{t} 1.0 inf 0.0", "finite"),
    ("Robot1_Measurement.dat", 6, "{t} 63 2.0", "expected 4 fields"),
    ("Robot1_Measurement.dat", 6, "{t} 63.5 2.0 0.1", "integer"),
    ("Robot1_Measurement.dat", 6, "{t} 63 -2.0 0.1", "positive"),
    ("Landmark_Groundtruth.dat", 6, "7 1.0 2.0", "expected 5 fields"),
    ("Barcodes.dat", 6, "2 x", "not a number"),
    ("Barcodes.dat", 6, "2 5", "listed twice"),
]


@pytest.mark.parametrize(("name", "line", "text", "message"), CORRUPTIONS)
def test_corrupted_line(tmp_path, name, line, text, message):
    make_folder(tmp_path)
    path = tmp_path / name
    t = path.read_text().splitlines()[line - 1].split()[0]
    _replace_line(path, line, text.format(t=t))
    with pytest.raises(LogFormatError, match=message) as err:
        read_mrclam(tmp_path)
    assert err.value.path.name == name and err.value.line == line
    assert f"{name}:{line}:" in str(err.value)


@pytest.mark.parametrize("name", ["Robot1_Odometry.dat", "Robot1_Measurement.dat",
                                  "Robot1_Groundtruth.dat"])
def test_time_going_back(tmp_path, name):
    make_folder(tmp_path)
    path = tmp_path / name
    lines = path.read_text().splitlines()
    fields = lines[8].split()
    fields[0] = f"{float(lines[6].split()[0]) - 0.5:.3f}"
    _replace_line(path, 9, " ".join(fields))
    with pytest.raises(LogFormatError, match="times must not decrease") as err:
        read_mrclam(tmp_path)
    assert err.value.path.name == name and err.value.line == 9


@pytest.mark.parametrize("name", ["Robot1_Odometry.dat", "Robot1_Measurement.dat",
                                  "Robot1_Groundtruth.dat", "Landmark_Groundtruth.dat",
                                  "Barcodes.dat"])
def test_empty_file(tmp_path, name):
    make_folder(tmp_path)
    (tmp_path / name).write_text(HEADER)
    with pytest.raises(LogFormatError, match="empty") as err:
        read_mrclam(tmp_path)
    assert err.value.path.name == name


def test_only_robot_measurements_is_an_empty_log(tmp_path):
    make_folder(tmp_path)
    path = tmp_path / "Robot1_Measurement.dat"
    rows = [ln.split() for ln in path.read_text().splitlines()[4:]]
    _write(path, [f"{r[0]} 14 {r[2]} {r[3]}" for r in rows])
    with pytest.raises(LogFormatError, match="no landmark measurement") as err:
        read_mrclam(tmp_path)
    assert err.value.path.name == "Robot1_Measurement.dat"


def test_ground_truth_not_overlapping_odometry(tmp_path):
    make_folder(tmp_path, gt_end=-0.5)
    with pytest.raises(LogFormatError, match="no odometry reading inside") as err:
        read_mrclam(tmp_path)
    assert err.value.path.name == "Robot1_Odometry.dat"


def test_cli_exit_status_2(tmp_path, capsys):
    cli = pytest.importorskip("comparisons.cli")
    pytest.importorskip("comparisons.commands.run")
    make_folder(tmp_path)
    _replace_line(tmp_path / "Robot1_Odometry.dat", 7, "1.0 oops 0.0")
    status = cli.main(["run", "--log", str(tmp_path), "--format", "mrclam",
                       "--estimators", "deadreckoning", "--out", str(tmp_path / "out")])
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Robot1_Odometry.dat:7:" in err[0]


# --- the real dataset 6, robot 1 ---------------------------------------------------------------


@pytest.fixture(scope="module")
def real_log(mrclam_path):
    return read_mrclam(mrclam_path, robot=1)


def test_real_counts(real_log, mrclam_path):
    meas = np.loadtxt(mrclam_path / "Robot1_Measurement.dat", comments="#")
    codes = np.loadtxt(mrclam_path / "Barcodes.dat", comments="#").astype(int)
    robot_codes = codes[codes[:, 0] <= 5, 1]
    n_robot = int(np.isin(meas[:, 1], robot_codes).sum())
    n_unknown = int((~np.isin(meas[:, 1], codes[:, 1])).sum())
    info = real_log.info
    assert (info["dropped_robot_measurements"], info["dropped_unknown_barcodes"]) == \
        (n_robot, n_unknown) == (407, 1)
    assert info["measurement_rows"] == len(meas) == 1942
    assert real_log.num_observations == len(meas) - n_robot - n_unknown == 1534
    assert info["dropped_before_start"] == info["dropped_after_odometry"] == 0
    assert real_log.num_steps == 1346
    assert info["measurement_steps"] + info["filler_steps"] == real_log.num_steps
    assert set(np.unique(real_log.truth_ids)) <= set(real_log.landmark_ids.tolist())
    assert real_log.landmark_ids.tolist() == list(range(6, 21))
    assert np.isfinite(real_log.truth_xy).all()  # the log ends before the Vicon does


def test_real_association_sanity(real_log):
    pose = np.column_stack([real_log.truth_xy, real_log.truth_heading])[real_log.obs_step]
    index = {int(i): j for j, i in enumerate(real_log.landmark_ids)}
    lm = real_log.landmarks[[index[int(i)] for i in real_log.truth_ids]]
    z_hat = expected_measurement(pose, lm, real_log.sensor.offset)
    assert np.median(np.abs(real_log.obs_z[:, 0] - z_hat[:, 0])) < 0.1
    assert np.median(np.abs(wrap_angle(real_log.obs_z[:, 1] - z_hat[:, 1]))) < 0.02
    assert real_log.sensor.in_field_of_view(real_log.obs_z).all()


def test_real_dead_reckoning_ate(real_log):
    from comparisons.metrics import ate
    from comparisons.runner import run_estimator
    from estimators import DeadReckoningParams

    trace = run_estimator(real_log, "deadreckoning", DeadReckoningParams.from_log(real_log),
                          np.random.default_rng(0))
    ok = np.all(np.isfinite(real_log.truth_xy), axis=1)
    err = ate(trace.poses[ok, :2], real_log.truth_xy[ok])
    assert 1.0 < err < 2.5


@pytest.mark.slow
def test_noise_constants_rederive(mrclam_path):
    d = derive_noise_constants(mrclam_path, robot=1)
    for const, key in [(SIGMA_RANGE, "sigma_range"), (SIGMA_BEARING, "sigma_bearing"),
                       (K_ALONG, "k_along"), (K_ACROSS, "k_across"), (K_TURN, "k_turn"),
                       (K_YAW_PER_TRAVEL, "k_yaw_per_travel"), (S_THETA, "s_theta"),
                       (MAX_RANGE, "max_range"), (FOV_MIN, "fov_min"), (FOV_MAX, "fov_max")]:
        assert const == pytest.approx(d[key], rel=0.25), key
    assert pytest.approx(max(d["s_xy"], S_XY_FLOOR), rel=0.25) == S_XY
    # The field of view covers every kept bearing, the max range every kept range.
    assert d["fov_min"] >= FOV_MIN and d["fov_max"] <= FOV_MAX and d["max_range"] <= MAX_RANGE
    # The RMS (the defaults' rule) is inflated by the outliers and the bias, the robust spread is
    # not; only the RMS keeps the 99 % gate honest (the robust spread leaves ~20 % outside it).
    assert d["robust_range"] < d["std_range"] <= d["sigma_range"]
    assert d["robust_bearing"] < d["std_bearing"] <= d["sigma_bearing"]
    assert d["outside_gate_99"] < 0.06


def test_real_default_sigmas_cover_the_residuals(real_log):
    """With the default Q, the true observations (at the Vicon pose) mostly pass the 99 %
    chi-square gate: the sigmas describe the whole error distribution, outliers included."""
    from scipy.stats import chi2

    pose = np.column_stack([real_log.truth_xy, real_log.truth_heading])[real_log.obs_step]
    index = {int(i): j for j, i in enumerate(real_log.landmark_ids)}
    lm = real_log.landmarks[[index[int(i)] for i in real_log.truth_ids]]
    z_hat = expected_measurement(pose, lm, real_log.sensor.offset)
    res = real_log.obs_z - z_hat
    res[:, 1] = wrap_angle(res[:, 1])
    d2 = (res[:, 0] / SIGMA_RANGE) ** 2 + (res[:, 1] / SIGMA_BEARING) ** 2
    assert (real_log.sensor.sigma_range, real_log.sensor.sigma_bearing) == (SIGMA_RANGE,
                                                                              SIGMA_BEARING)
    outside = np.mean(d2 > chi2.ppf(0.99, 2))
    assert 0.01 < outside < 0.06  # ~0.04 measured; robust-spread sigmas give ~0.20


@pytest.mark.parametrize("robot, min_accuracy, max_ate", [(1, 0.77, 0.14), (2, 0.78, 0.11),
                                                          (4, 0.87, 0.165)])
def test_shipped_smoother_on_each_robot(mrclam_path, robot, min_accuracy, max_ate):
    """data/configs/mrclam.toml's GTSAM smoother (final re-association, hypotheses and map
    search included) keeps the figures data/configs/README.md gives for it (0.787 / 0.797 /
    0.890 at 0.123 / 0.098 / 0.151 m), within a small margin; without the map search it gets
    0.689 / 0.641 / 0.784 at 0.141 / 0.095 / 0.152 m, its own setting alone (hypothesis 0)
    0.570 / 0.641 / 0.784 at 0.331 / 0.095 / 0.152 m, without the re-association 0.371 / 0.508
    / 0.609."""
    from pathlib import Path

    from comparisons.config import build_params, load_config
    from comparisons.harness import stream_rng
    from comparisons.metrics.evaluate import evaluate
    from comparisons.runner import run_estimator

    cfg = load_config(Path(__file__).resolve().parents[1] / "data" / "configs" / "mrclam.toml")
    log = read_mrclam(mrclam_path, robot=robot)
    params = build_params(log, cfg, "gtsam")
    assert params.reassociate and len(params.hypotheses) == 5 and params.map_search
    trace = run_estimator(log, "gtsam", params, stream_rng(1, "gtsam"))
    m = evaluate(log, trace)
    assert trace.final.status == "ok" and trace.final.info["reassociation_rounds"] >= 1
    assert all(j is not None for j in trace.final.info["hypothesis_objectives"])
    search = trace.final.info["map_search"]
    assert search["objective_after"] < search["objective_before"]
    assert m["association_accuracy"] >= min_accuracy and m["ate_rmse"] <= max_ate
