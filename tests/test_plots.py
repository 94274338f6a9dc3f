"""Plots: every figure is produced (PNG + SVG) for a dead-reckoning run and fake SLAM traces on a
small synthetic log; the alignment and the association outcomes they draw are right.

The builders here (synthetic_log, fake_slam_trace, small_run) are also used by test_report*.py.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from matplotlib.collections import EllipseCollection

from comparisons.logs.log import CLUTTER, UNKNOWN, Log
from comparisons.metrics import ate
from comparisons.metrics.association import association_scores
from comparisons.metrics.evaluate import evaluate
from comparisons.plots import (
    CORRECT,
    FIGURES,
    NOT_USED,
    TRUTH_UNKNOWN,
    WRONG,
    align_trace,
    association_outcomes,
    association_sequence,
    ellipse_axes,
    estimator_colors,
    make_figures,
    plot_association_diversity,
    plot_association_timeline,
    plot_map,
    plot_position_error,
    plot_runtime,
    plot_trajectories,
    save_figure,
    transform_poses,
)
from comparisons.runner import run_estimator
from comparisons.trace import MapSnapshot, Trace
from estimators import DeadReckoningParams, FinalEstimate
from estimators.models import (
    DifferentialDrive,
    RangeBearingSensor,
    expected_measurement,
    sensor_position,
    wrap_angle,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def true_poses(T: int = 60) -> tuple[DifferentialDrive, np.ndarray, np.ndarray]:
    """A gently turning path: the motion model, true controls (T, 2) and true poses (T, 3)."""
    motion = DifferentialDrive(155.0, 0.35, 0.6)
    controls = np.tile([40.0, 46.0], (T, 1))
    controls[0] = 0.0
    poses = np.zeros((T, 3))
    pose = np.array([500.0, 300.0, 0.3])
    for k in range(T):
        pose = motion.move(pose, controls[k])
        poses[k] = pose
    return motion, controls, poses


def synthetic_log(T: int = 60, seed: int = 3, with_truth_ids: bool = True) -> Log:
    """A small log in mm: noisy odometry, 6 landmarks seen within 1500 mm, some clutter, the
    sensor's true position and the true associations."""
    rng = np.random.default_rng(seed)
    motion, controls, poses = true_poses(T)
    sensor = RangeBearingSensor(offset=30.0, sigma_range=20.0, sigma_bearing=math.radians(3.0),
                                max_range=1500.0)
    landmarks = np.array([[900.0, 500.0], [1300.0, 1200.0], [600.0, 1500.0], [200.0, 900.0],
                          [1500.0, 400.0], [1000.0, 900.0]])
    z_all, ids_all, start = [], [], [0]
    for k in range(T):
        z_hat = expected_measurement(poses[k], landmarks, sensor.offset)
        seen = np.flatnonzero(z_hat[:, 0] < sensor.max_range)
        z = z_hat[seen] + rng.normal(0.0, [sensor.sigma_range, sensor.sigma_bearing],
                                     (len(seen), 2))
        ids = seen.copy()
        if k % 7 == 3:  # a clutter detection now and then
            z = np.vstack([z, [rng.uniform(100, 1400), rng.uniform(-1.0, 1.0)]])
            ids = np.append(ids, CLUTTER)
        z[:, 1] = wrap_angle(z[:, 1])
        z_all.append(z)
        ids_all.append(ids)
        start.append(start[-1] + len(z))
    noisy = controls * (1.0 + rng.normal(0.0, 0.03, controls.shape))
    truth_ids = np.concatenate(ids_all).astype(int)
    truth_ids[5] = UNKNOWN  # one observation whose truth the log cannot tell
    return Log(
        name="synthetic", length_unit="mm", timestamps=np.arange(T) * 0.1, controls=noisy,
        obs_start=np.array(start), obs_z=np.vstack(z_all), motion=motion, sensor=sensor,
        start_pose=np.array([500.0, 300.0, 0.3]), start_cov=np.diag([1e-6, 1e-6, 1e-10]),
        truth_xy=sensor_position(poses, sensor.offset), truth_heading=poses[:, 2],
        truth_point="sensor", landmarks=landmarks, landmark_ids=np.arange(len(landmarks)),
        truth_ids=truth_ids if with_truth_ids else None, info={"scenario": "unit-test"},
    )


def fake_slam_trace(log: Log, seed: int = 1, angle: float = 0.4,
                    shift: tuple[float, float] = (250.0, -120.0)) -> Trace:
    """A SLAM-like trace in a frame rotated by ``angle`` and shifted from the ground truth: noisy
    poses, a growing map with covariances, particles, associations (a few wrong) and FastSLAM-style
    diversity extras."""
    rng = np.random.default_rng(seed)
    _, _, poses = true_poses(log.num_steps)
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    t = np.asarray(shift)

    def to_est(xy: np.ndarray) -> np.ndarray:  # the estimator's frame = R^T (truth - t)
        return (np.asarray(xy) - t) @ R

    T, N = log.num_steps, log.num_observations
    est = poses.copy()
    est[:, :2] = to_est(poses[:, :2]) + rng.normal(0.0, 8.0, (T, 2))
    est[:, 2] = wrap_angle(poses[:, 2] - angle)
    covs = np.tile(np.diag([50.0, 30.0, 1e-3]), (T, 1, 1))
    truth = np.where(log.truth_ids >= 0, log.truth_ids, -1)
    assoc = np.where(truth >= 0, truth + 10, -1)  # ids 10.. stand for true 0..
    assoc[3] = 12 if assoc[3] != 12 else 13  # one wrong association
    is_new = np.zeros(N, dtype=bool)
    seen: set[int] = set()
    for i, a in enumerate(assoc):
        if a >= 0 and a not in seen:
            is_new[i] = True
            seen.add(int(a))
    lm_est = to_est(log.landmarks) + rng.normal(0.0, 15.0, log.landmarks.shape)
    maps, samples = [], []
    for k in range(T):
        ids = np.unique(assoc[: log.obs_start[k + 1]])
        ids = ids[ids >= 0]
        shrink = 1.0 + 10.0 / (k + 1)
        cov = np.array([[400.0, 120.0], [120.0, 200.0]]) * shrink
        maps.append(MapSnapshot(ids, lm_est[ids - 10], np.tile(cov, (len(ids), 1, 1))))
        samples.append(est[k] + rng.normal(0.0, [10.0, 10.0, 0.01], (20, 3)))
    choices = rng.integers(1, 4, N).astype(float)
    top_share = rng.uniform(0.4, 1.0, N)
    final = FinalEstimate(est.copy(), covs.copy(), np.arange(10, 16), lm_est,
                          np.tile(np.diag([300.0, 150.0]), (6, 1, 1)), assoc.copy())
    return Trace("fastslam", False, est, covs, assoc, is_new, rng.uniform(0, 3, N),
                 {"choices": choices, "top_share": top_share}, np.full(T, 2e-3), final, 0.05,
                 maps, samples)


def small_run(seed: int = 0) -> tuple[Log, dict[str, Trace]]:
    """The synthetic log with a real dead-reckoning run and a fake SLAM trace."""
    log = synthetic_log()
    params = DeadReckoningParams.from_log(log)
    dr = run_estimator(log, "deadreckoning", params, np.random.default_rng(seed), record_maps=True)
    return log, {"deadreckoning": dr, "fastslam": fake_slam_trace(log)}


@pytest.fixture(scope="module")
def run() -> tuple[Log, dict[str, Trace]]:
    return small_run()


def test_every_figure_is_written_as_png_and_svg(run, tmp_path):
    log, traces = run
    figs = make_figures(log, traces)
    assert list(figs) == [stem for stem, _ in FIGURES]  # the fake trace has diversity extras
    for stem, fig in figs.items():
        png, svg = save_figure(fig, tmp_path, stem)
        assert png.read_bytes()[:8] == PNG_MAGIC
        assert png.stat().st_size > 5000
        root = ET.parse(svg).getroot()
        assert root.tag.endswith("svg")


def test_run_times_are_the_metrics_means_over_the_runs(run):
    """The bars show what the metrics table shows: the mean over an estimator's runs with its
    interval; an estimator without run times in its metrics shows its trace's one run."""
    _, traces = run
    fs = traces["fastslam"]
    metrics = {"fastslam": {"runtime_s": 3.0, "runtime_s_ci95": [2.5, 3.75], "finish_s": 0.5,
                            "ms_per_step": 50.0, "per_seed": [{}] * 5},
               "deadreckoning": {"runtime_s": None, "finish_s": None, "ms_per_step": 1.0}}
    ax = plot_runtime(traces, metrics=metrics).axes[0]
    bars = [(round(b.get_x() + b.get_width() / 2), b.get_y(), b.get_height())
            for b in ax.patches if b.get_height() > 0 or b.get_y() > 0]
    dr = traces["deadreckoning"]
    assert (0, 0.0, pytest.approx(dr.runtime_s)) in bars
    assert (1, 0.0, 3.0) in bars and (1, 3.0, 0.5) in bars
    assert fs.runtime_s != 3.0
    texts = [t.get_text() for t in ax.texts]
    assert "50 ms/step\n(mean of 5 runs)" in texts
    assert any(t.startswith(f"{dr.ms_per_step:.3g} ms/step\n(one run)") for t in texts)
    lines = ax.containers[-1].lines[2]  # the error bar of the steps: 2.5 to 3.75
    segments = lines[0].get_segments()  # only where there is an interval
    assert len(segments) == 1 and np.allclose(segments[0], [[1, 2.5], [1, 3.75]])


def test_saved_figures_are_reproducible(run, tmp_path):
    log, traces = run
    a = save_figure(plot_map(log, traces), tmp_path / "a", "map")
    b = save_figure(plot_map(log, traces), tmp_path / "b", "map")
    for pa, pb in zip(a, b, strict=True):
        assert pa.read_bytes() == pb.read_bytes()


def test_axes_carry_the_length_unit(run):
    log, traces = run
    fig = plot_trajectories(log, traces)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x [mm]" and ax.get_ylabel() == "y [mm]"
    assert "[mm]" in plot_position_error(log, traces).axes[0].get_ylabel()


def test_trajectory_plot_draws_the_aligned_estimate_over_the_truth(run):
    log, traces = run
    fig = plot_trajectories(log, traces)
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    drawn = np.asarray(lines["fastslam (final)"].get_xydata())
    # The fake trace lives in a rotated, shifted frame; drawn, it lies on the truth (8 mm noise).
    err = np.linalg.norm(drawn - log.truth_xy, axis=1)
    assert np.sqrt(np.mean(err**2)) < 20.0
    raw = log.truth_point_of(traces["fastslam"].final.trajectory)
    assert np.sqrt(np.mean(np.sum((raw - log.truth_xy) ** 2, axis=1))) > 100.0
    # The same alignment as the metric: the RMSE of the drawn path is the ATE.
    assert math.isclose(np.sqrt(np.mean(err**2)), ate(raw, log.truth_xy), rel_tol=1e-9)


def test_map_plot_draws_two_sigma_ellipses_in_the_truth_frame(run):
    log, traces = run
    fig = plot_map(log, traces)  # dead reckoning has no map: one panel
    visible = [ax for ax in fig.axes if ax.axison]
    assert len(visible) == 1
    colls = [c for c in visible[0].collections if isinstance(c, EllipseCollection)]
    assert len(colls) == 1
    offsets = colls[0].get_offsets()
    view = align_trace(log, traces["fastslam"])
    np.testing.assert_allclose(offsets, view.final_tf.apply(traces["fastslam"].final.landmarks))
    # The fake map lies near the true landmarks once aligned.
    assert np.max(np.linalg.norm(offsets - log.landmarks, axis=1)) < 80.0
    widths = colls[0].get_widths()  # full axes in data units: 2 * 2 sigma
    np.testing.assert_allclose(np.sort(widths), np.full(6, 4.0 * math.sqrt(300.0)))


def test_map_plot_has_one_panel_per_mapping_estimator(run, tmp_path):
    log, traces = run
    three = {**traces, "other": fake_slam_trace(log, seed=5, angle=-1.0),
             "third": fake_slam_trace(log, seed=6, angle=2.0)}
    fig = plot_map(log, three)
    titles = [ax.get_title() for ax in fig.axes if ax.axison]
    assert [t.splitlines()[0] for t in titles] == [
        "fastslam: final map", "other: final map", "third: final map"]
    # the second line is the map's GOSPA as the metrics compute it (same alignment and cut-off)
    mapping = [t for t in three.values() if len(t.final.landmarks)]  # not dead reckoning
    for title, trace in zip(titles, mapping, strict=True):
        m = evaluate(log, trace)
        assert title.splitlines()[1] == (
            f"GOSPA {m['map_gospa']:.4g} mm (localisation {m['map_gospa_localisation']:.4g}, "
            f"missed {m['map_gospa_missed']}, false {m['map_gospa_false']})")
    # shared axes: an x label under the lowest panel of each column (the top right one has
    # none below it), a y label in the first column
    panels = [ax for ax in fig.axes if ax.axison]
    assert [ax.get_xlabel() for ax in panels] == ["", "x [mm]", "x [mm]"]
    assert [ax.get_ylabel() for ax in panels] == ["y [mm]", "", "y [mm]"]
    save_figure(fig, tmp_path, "map")  # shared axes must still lay out and draw


def _extent(fig, artist):
    fig.canvas.draw()   # Agg, for the artists' extents in pixels
    return artist.get_window_extent()


def test_legends_cover_no_data(run):
    """The trajectory, position-error and map legends sit outside the axes (a landmark, a
    trajectory, a curve's peak under a legend box is hidden); every ellipse lies inside the
    map panel's view."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    log, traces = run
    for fig in (plot_trajectories(log, traces), plot_position_error(log, traces)):
        FigureCanvasAgg(fig)
        ax = fig.axes[0]
        legend = ax.get_legend()
        assert legend is not None and not _extent(fig, legend).overlaps(_extent(fig, ax))
    fig = plot_map(log, traces)             # one panel: the narrowest map figure
    FigureCanvasAgg(fig)
    ax = next(a for a in fig.axes if a.axison)
    assert ax.get_legend() is None and len(fig.legends) == 1
    legend = _extent(fig, fig.legends[0])
    assert not legend.overlaps(_extent(fig, ax))
    assert fig.bbox.x0 <= legend.x0 and legend.x1 <= fig.bbox.x1   # and not cut off
    coll = next(c for c in ax.collections if isinstance(c, EllipseCollection))
    centres, r = coll.get_offsets(), coll.get_widths() / 2.0     # r: the semi-major axes
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert np.all(centres[:, 0] - r >= x0) and np.all(centres[:, 0] + r <= x1)
    assert np.all(centres[:, 1] - r >= y0) and np.all(centres[:, 1] + r <= y1)


def test_figures_of_repeated_runs_say_they_draw_the_first(run):
    from comparisons.plots.figures import first_run_note

    log, traces = run
    metrics = {"fastslam": {"per_seed": [{"seed": 3}, {"seed": 4}]},
               "deadreckoning": {"per_seed": [{"seed": 3}]}}
    note = first_run_note(metrics)
    assert note == ("drawn: each estimator's first run (fastslam: seed 3, the first of 2 runs); "
                    "the tables give the mean over the runs")
    figs = make_figures(log, traces, metrics=metrics)
    for stem, fig in figs.items():
        assert (note in [t.get_text() for t in fig.texts]) == (stem != "runtime"), stem
    assert first_run_note({"ekf": {"per_seed": [{"seed": 0}]}}) == ""
    assert not any(fig.texts for fig in make_figures(log, traces).values())


def test_ellipse_axes_match_an_explicit_covariance():
    angle = 0.7
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    cov = R @ np.diag([9.0, 1.0]) @ R.T
    major, minor, ang = ellipse_axes(cov[None], 2.0)
    assert math.isclose(major[0], 6.0) and math.isclose(minor[0], 2.0)
    assert math.isclose(math.cos(2 * (ang[0] - angle)), 1.0, abs_tol=1e-12)  # axis, sign-free
    major, minor, _ = ellipse_axes(np.full((1, 2, 2), np.nan))
    assert major[0] == 0.0 and minor[0] == 0.0


def test_transform_poses_rotates_headings():
    view = align_trace(synthetic_log(), fake_slam_trace(synthetic_log(), angle=0.4))
    out = transform_poses(view.final_tf, np.array([[0.0, 0.0, 0.0]]))
    assert math.isclose(out[0, 2], wrap_angle(view.final_tf.angle))
    assert abs(view.final_tf.angle - 0.4) < 0.05


def test_association_outcomes_majority_mapping():
    truth = np.array([0, 0, 0, 1, 1, CLUTTER, CLUTTER, UNKNOWN, 2, CLUTTER, CLUTTER, 1, 1, 1])
    assoc = np.array([5, 5, 6, 6, 6, -1, 5, 5, -1, 9, 9, 6, 7, 7])
    out = association_outcomes(assoc, truth)
    # 5 is true 0's primary estimate, 6 true 1's (7 a duplicate of it), 9 is labelled clutter.
    expected = [CORRECT, CORRECT, WRONG, CORRECT, CORRECT, CORRECT, WRONG, TRUTH_UNKNOWN,
                NOT_USED, CORRECT, CORRECT, CORRECT, WRONG, WRONG]
    assert out.tolist() == expected
    assert np.all(association_outcomes(assoc, None) == TRUTH_UNKNOWN)
    known = out != TRUTH_UNKNOWN
    score = association_scores(assoc, truth, np.array([5, 6, 7, 9]))["association_accuracy"]
    assert math.isclose(np.mean(out[known] == CORRECT), score)


def test_association_timeline_marks_outcomes_and_new_landmarks(run):
    log, traces = run
    fig = plot_association_timeline(log, traces)
    assert len(fig.axes) == 1  # dead reckoning associates nothing and gets no panel
    labels = [c.get_label() for c in fig.axes[0].collections]
    assoc, new = association_sequence(log, traces["fastslam"])
    np.testing.assert_array_equal(assoc, traces["fastslam"].final.associations)
    assert int(new.sum()) == len(np.unique(assoc[assoc >= 0]))
    assert any(lbl.startswith("wrong (") for lbl in labels)
    assert f"new landmark ({int(new.sum())})" in labels
    # Drawn densely by id, the ids as tick labels.
    ids = np.unique(assoc[assoc >= 0])
    ys = np.concatenate([c.get_offsets()[:, 1] for c in fig.axes[0].collections])
    assert set(ys.tolist()) <= set(range(-1, len(ids)))
    ticks = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert ticks == ["none", *(str(i) for i in ids)]
    # The share in the title is the metric's association accuracy.
    score = association_scores(assoc, log.truth_ids, traces["fastslam"].final.landmark_ids)
    assert f"association accuracy {score['association_accuracy']:.3f} " in fig.axes[0].get_title()


def test_diversity_plot_only_from_traces_that_record_it(run):
    log, traces = run
    assert plot_association_diversity(log, {"deadreckoning": traces["deadreckoning"]}) is None
    renamed = {"anything": traces["fastslam"]}  # found by the extras, not the name
    fig = plot_association_diversity(log, renamed)
    assert fig is not None and len(fig.axes) == 2
    line = fig.axes[1].get_lines()[0]
    steps = log.obs_step
    k = int(steps[10])
    expect = np.mean(traces["fastslam"].extras["top_share"][steps == k])
    assert math.isclose(line.get_ydata()[k], expect)


def test_plots_without_ground_truth(tmp_path):
    full = synthetic_log()
    traces = {"fastslam": fake_slam_trace(full)}
    log = Log(**{**full.__dict__, "truth_xy": None, "truth_heading": None, "truth_ids": None})
    figs = make_figures(log, traces)
    for stem, fig in figs.items():
        save_figure(fig, tmp_path, stem)
    # Unaligned: the drawn path is the estimate itself.
    drawn = figs["trajectories"].axes[0].get_lines()[0].get_xydata()
    np.testing.assert_allclose(drawn, log.truth_point_of(traces["fastslam"].final.trajectory))


def test_colours_are_fixed_per_name():
    a = estimator_colors(["gtsam", "mine", "fastslam"])
    b = estimator_colors(["fastslam", "gtsam", "other", "mine"])
    assert a["gtsam"] == b["gtsam"] and a["fastslam"] == b["fastslam"]
    assert len(set(b.values())) == 4


def test_association_outcomes_count_a_merged_primary_estimate_as_wrong():
    """Landmark 1's observations went into its primary estimate (10), but 10 mostly holds
    landmark 2's: the metric counts them wrong, and so does the figure's outcome."""
    truth = np.array([1, 1, 2, 2, 2])
    assoc = np.array([10, 10, 10, 10, 10])
    outcome = association_outcomes(assoc, truth)
    np.testing.assert_array_equal(outcome, [WRONG, WRONG, CORRECT, CORRECT, CORRECT])
    score = association_scores(assoc, truth, np.array([10]))
    assert np.mean(outcome == CORRECT) == score["association_accuracy"] == 0.6
