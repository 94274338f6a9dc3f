"""The comparison's figures. Each function takes the log and the traces (name -> Trace) and returns
a :class:`matplotlib.figure.Figure`; none reads or writes files (see :func:`save_figure`).

Everything drawn over the reference is in the ground truth's frame (:mod:`.aligned`): the final
trajectory and map with the final trajectory's alignment, online estimates with the online one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from matplotlib.collections import EllipseCollection
from matplotlib.figure import Figure
from matplotlib.layout_engine import ConstrainedLayoutEngine
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ..logs.log import CLUTTER, UNKNOWN, Log
from ..metrics.alignment import RigidTransform2D
from ..metrics.association import majority_labels, primary_estimates
from ..metrics.evaluate import has_true_poses, map_gate, nees_test, nis_test
from ..metrics.gospa import map_gospa
from ..metrics.trajectory import position_errors
from ..trace import Trace
from .aligned import align_trace, has_truth_positions
from .style import TRUTH_COLOR, ellipse_axes, estimator_colors, message_figure

# Association outcome per observation (see association_outcomes).
NO_ID = -(2**31)
CORRECT, WRONG, NOT_USED, TRUTH_UNKNOWN = 0, 1, 2, 3
OUTCOME_STYLE = {
    CORRECT: ("correct", "#2ca02c"),
    WRONG: ("wrong", "#d62728"),
    NOT_USED: ("not used", "#9e9e9e"),
    TRUTH_UNKNOWN: ("truth unknown", "#1f77b4"),
}


def _legend(ax: Any, **kwargs: Any) -> None:
    """The axes' legend, if anything on them has a label (every estimator may have failed)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _legend_outside(ax: Any, **kwargs: Any) -> None:
    """The legend right of the axes, where it covers no data (a trajectory, a landmark, a
    curve's peak); the constrained layout makes room for it."""
    _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


def _unit(log: Log) -> str:
    return log.length_unit or "length unit"


def _colors(traces: Mapping[str, Trace], colors: Mapping[str, str] | None) -> dict[str, str]:
    return dict(colors) if colors is not None else estimator_colors(traces)


def _draw_truth(ax, log: Log, *, path: bool = True, alpha: float = 1.0) -> None:
    if path and has_truth_positions(log):
        ax.plot(log.truth_xy[:, 0], log.truth_xy[:, 1], color=TRUTH_COLOR, lw=1.6, alpha=alpha,
                label=f"{log.truth_name} ({log.truth_point})", zorder=2)
    if log.landmarks is not None and len(log.landmarks):
        ax.scatter(log.landmarks[:, 0], log.landmarks[:, 1], marker="*", s=140,
                   facecolor="none", edgecolor=TRUTH_COLOR, linewidth=1.2,
                   label=log.truth_landmarks_name, zorder=5)


def _ellipses(ax, centres: np.ndarray, covs: np.ndarray, color: str, **kw) -> None:
    """2-sigma ellipses of covs (M, 2, 2) at centres (M, 2), in data units."""
    if len(centres) == 0:
        return
    major, minor, angle = ellipse_axes(covs, 2.0)
    ax.add_collection(EllipseCollection(
        2.0 * major, 2.0 * minor, np.degrees(angle), units="xy", offsets=centres,
        offset_transform=ax.transData, facecolors="none", edgecolors=color, **kw))
    # a collection in data units does not widen the view: each ellipse's bounding square does
    finite = np.isfinite(major) & np.all(np.isfinite(centres), axis=1)
    r = major[finite, None]
    ax.update_datalim(np.vstack([centres[finite] - r, centres[finite] + r]))
    ax.autoscale_view()


def _xy_axes(ax, log: Log, aligned: bool, adjustable: str = "datalim") -> None:
    ax.set_aspect("equal", adjustable=adjustable)
    ax.set_xlabel(f"x [{_unit(log)}]")
    ax.set_ylabel(f"y [{_unit(log)}]")
    ax.grid(True, alpha=0.3)
    if not aligned:
        ax.text(0.01, 0.01, "no ground truth: estimates drawn unaligned", transform=ax.transAxes,
                fontsize=8, color="#555555")


def plot_trajectories(log: Log, traces: Mapping[str, Trace],
                      colors: Mapping[str, str] | None = None) -> Figure:
    """Each estimator's final trajectory (solid) and online estimates (dashed, where they differ)
    over the ground truth and the true landmarks, all aligned to the ground truth."""
    colors = _colors(traces, colors)
    fig = Figure(figsize=(10.0, 6.5), layout="constrained")
    ax = fig.add_subplot()
    _draw_truth(ax, log)
    for name, trace in traces.items():
        view = align_trace(log, trace)
        c = colors[name]
        ax.plot(view.final_xy[:, 0], view.final_xy[:, 1], color=c, lw=1.3, label=f"{name} (final)",
                zorder=3)
        same = (view.final_xy.shape == view.online_xy.shape
                and np.allclose(view.final_xy, view.online_xy, equal_nan=True))
        if not same:
            ax.plot(view.online_xy[:, 0], view.online_xy[:, 1], color=c, lw=0.8, ls="--",
                    alpha=0.7, label=f"{name} (online)", zorder=3)
    if has_truth_positions(log):
        first = np.flatnonzero(np.all(np.isfinite(log.truth_xy), axis=1))[0]
        ax.plot(*log.truth_xy[first], marker="o", color=TRUTH_COLOR, ms=6, ls="none",
                label="start", zorder=6)
    _xy_axes(ax, log, has_truth_positions(log))
    ax.set_title(f"Trajectories of the {log.truth_point} over the reference ({log.name})")
    _legend_outside(ax, fontsize=8)
    return fig


PATH_LABEL = "the estimator's path"


def plot_map(log: Log, traces: Mapping[str, Trace],
             colors: Mapping[str, str] | None = None, gate: float | None = None) -> Figure:
    """Each estimator's final map (one panel per estimator that has one): landmarks with their
    2-sigma ellipses, aligned like the final trajectory, over the true landmarks; the title
    gives the map's GOSPA (p = 2, cut-off ``gate``, default the metrics' map gate) and its parts
    where the log has true landmarks."""
    gate = map_gate(log) if gate is None else gate
    colors = _colors(traces, colors)
    with_map = {n: t for n, t in traces.items() if len(t.final.landmarks) > 0}
    if not with_map:
        return message_figure("Maps", "no estimator produced a map")
    n = len(with_map)
    cols = 1 if n == 1 else 2
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(6.0 * cols, 5.0 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True, sharey=True)
    for ax, (name, trace) in zip(axes.flat, with_map.items(), strict=False):
        view = align_trace(log, trace)
        c = colors[name]
        _draw_truth(ax, log, alpha=0.25)
        ax.plot(view.final_xy[:, 0], view.final_xy[:, 1], color=c, lw=0.8, alpha=0.5,
                label=PATH_LABEL)
        lm = view.final_tf.apply(np.asarray(trace.final.landmarks, dtype=float).reshape(-1, 2))
        covs = view.final_tf.apply_covariance(
            np.asarray(trace.final.landmark_covs, dtype=float).reshape(-1, 2, 2))
        _ellipses(ax, lm, covs, c, linewidths=1.0)
        ax.scatter(lm[:, 0], lm[:, 1], s=14, color=c, zorder=4)
        _xy_axes(ax, log, view.aligned, "box" if n > 1 else "datalim")
        status = "" if trace.final.status == "ok" else f" [{trace.final.status}]"
        title = f"{name}: final map{status}"
        if log.landmarks is not None and view.aligned:
            g = map_gospa(lm, log.landmarks, c=gate)
            title += (f"\nGOSPA {g.total:.4g} {_unit(log)} (localisation "
                      f"{g.localisation ** 0.5:.4g}, missed {g.missed}, false {g.false})")
        ax.set_title(f"{title}\n{len(lm)} landmarks", fontsize=10)
    # one legend for every panel, above them, where it covers no landmark or ellipse; the
    # estimator's own artists in grey (each panel has its colour)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    handles = [Line2D([], [], color="#888888", lw=0.8) if label == PATH_LABEL else h
               for h, label in zip(handles, labels, strict=True)]
    handles.append(Line2D([], [], color="#888888", marker="o", ms=4, ls="none"))
    labels.append("its landmarks (2-sigma ellipses)")
    fig.legend(handles, labels, loc="outside upper center", fontsize=8,
               ncol=len(labels) if n > 1 else 2)
    for ax in list(axes.flat)[n:]:
        ax.set_axis_off()
    # shared axes: x labels and ticks on the lowest panel of each column, y on the first column
    for i, ax in enumerate(list(axes.flat)[:n]):
        if i + cols < n:
            ax.set_xlabel("")
            ax.tick_params(labelbottom=False)
        if i % cols:
            ax.set_ylabel("")
            ax.tick_params(labelleft=False)
    return fig


def plot_position_error(log: Log, traces: Mapping[str, Trace],
                        colors: Mapping[str, str] | None = None) -> Figure:
    """Position error of the truth point per step after alignment: final (solid) and online
    (dashed, where they differ from the final) estimates; the legend gives each curve's RMSE."""
    if not has_truth_positions(log):
        return message_figure("Position error", "the log has no ground-truth positions")
    colors = _colors(traces, colors)
    fig = Figure(figsize=(11.0, 4.5), layout="constrained")
    ax = fig.add_subplot()
    T = len(log.truth_xy)
    for name, trace in traces.items():
        view = align_trace(log, trace)
        curves = [(view.final_xy, "final", "-")]
        if not (view.online_xy.shape == view.final_xy.shape
                and np.allclose(view.online_xy, view.final_xy, equal_nan=True)):
            curves.append((view.online_xy, "online", "--"))
        for xy, tf_label, ls in curves:
            n = min(len(xy), T)
            err = position_errors(xy[:n], log.truth_xy[:n], RigidTransform2D.identity())
            rmse = float(np.sqrt(np.nanmean(err**2))) if np.any(np.isfinite(err)) else float("nan")
            ax.plot(np.arange(n), err, color=colors[name], ls=ls, lw=1.1 if ls == "-" else 0.8,
                    label=f"{name} {tf_label} (RMSE {rmse:.4g} {_unit(log)})")
    ax.set_xlabel("step")
    ax.set_ylabel(f"position error [{_unit(log)}]")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.set_title(f"Position error of the {log.truth_point} (aligned to the {log.truth_name})")
    _legend_outside(ax, fontsize=8)
    return fig


def association_outcomes(associations: np.ndarray, truth_ids: np.ndarray | None) -> np.ndarray:
    """Outcome of each observation's association, (N,) of CORRECT, WRONG, NOT_USED, TRUTH_UNKNOWN.

    The rule of the association metric (:mod:`comparisons.metrics.association`), over the
    observations whose truth is known: each true landmark's primary estimate is the estimated
    landmark holding most of its observations; each estimated id is labelled with the true id
    (CLUTTER counts) most often associated with it. A real landmark's observation is CORRECT when
    it went into its true landmark's primary estimate and that estimate is labelled with its true
    landmark, WRONG when into another landmark (a duplicate or a wrong merge: a primary estimate
    that mostly holds another landmark's observations counts too), NOT_USED when into none;
    clutter is CORRECT when unused or put into a landmark labelled CLUTTER, else WRONG.
    TRUTH_UNKNOWN where the log cannot tell. The share of CORRECT among the known observations
    is the metric's ``association_accuracy`` (the same rule, one definition).
    """
    assoc = np.asarray(associations, dtype=int)
    out = np.full(assoc.shape, TRUTH_UNKNOWN, dtype=int)
    if truth_ids is None:
        return out
    truth = np.asarray(truth_ids, dtype=int)
    known = truth != UNKNOWN
    labels = majority_labels(assoc[known], truth[known])
    label = np.full(assoc.shape, UNKNOWN, dtype=int)
    if labels:
        ids = np.array(sorted(labels), dtype=int)
        vals = np.array([labels[i] for i in ids], dtype=int)
        idx = np.clip(np.searchsorted(ids, assoc), 0, len(ids) - 1)
        hit = (assoc >= 0) & (ids[idx] == assoc)
        label[hit] = vals[idx[hit]]
    used = assoc >= 0
    real = known & (truth != CLUTTER)
    clutter = truth == CLUTTER
    primary = primary_estimates(assoc[known], truth[known])
    own = np.full(assoc.shape, NO_ID, dtype=int)  # the primary estimate of each true id
    if primary:
        tids = np.array(sorted(primary), dtype=int)
        pids = np.array([primary[i] for i in tids], dtype=int)
        idx = np.clip(np.searchsorted(tids, truth), 0, len(tids) - 1)
        hit = real & (tids[idx] == truth)
        own[hit] = pids[idx[hit]]
    hit = (assoc == own) & (label == truth)  # its primary estimate, labelled with it
    out[real & used] = np.where(hit[real & used], CORRECT, WRONG)
    out[real & ~used] = NOT_USED
    out[clutter] = np.where(~used[clutter] | (label[clutter] == CLUTTER), CORRECT, WRONG)
    return out


def association_sequence(log: Log, trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    """The association sequence scored by the metrics (the one that goes with the final estimate,
    ``FinalEstimate.associations``; the online one if that has the wrong length) and its
    new-landmark events (the first observation of each id in it), both (N,)."""
    final = np.asarray(trace.final.associations, dtype=int)
    assoc = final if len(final) == log.num_observations else np.asarray(trace.associations, int)
    new = np.zeros(len(assoc), dtype=bool)
    _, first = np.unique(assoc, return_index=True)
    new[first] = True
    new &= assoc >= 0
    return assoc, new


def plot_association_timeline(log: Log, traces: Mapping[str, Trace],
                              colors: Mapping[str, str] | None = None) -> Figure:
    """Per estimator that associates, each observation's chosen landmark id over the steps (the
    sequence the metrics score, :func:`association_sequence`), coloured by outcome where the log
    has true associations; new-landmark events ringed."""
    seqs = {n: association_sequence(log, t) for n, t in traces.items()}
    associating = {n: t for n, t in traces.items() if np.any(seqs[n][0] >= 0)}
    if not associating:
        return message_figure("Association timeline", "no estimator associated observations")
    colors = _colors(traces, colors)
    n = len(associating)
    fig = Figure(figsize=(9.0, 2.6 * n + 0.8), layout="constrained")
    axes = fig.subplots(n, 1, squeeze=False, sharex=True)[:, 0]
    steps = log.obs_step
    for ax, name in zip(axes, associating, strict=True):
        assoc, new = seqs[name]
        outcome = association_outcomes(assoc, log.truth_ids)
        known = outcome != TRUTH_UNKNOWN
        # Ids drawn densely in order (ids only grow, so: order of creation), labelled with the id.
        ids = np.unique(assoc[assoc >= 0])
        row = np.where(assoc >= 0, np.searchsorted(ids, assoc), -1)
        for code, (label, c) in OUTCOME_STYLE.items():
            sel = outcome == code
            if not np.any(sel):
                continue
            if code == TRUTH_UNKNOWN:
                c = colors[name]
            ax.scatter(steps[sel], row[sel], s=9, color=c, label=f"{label} ({int(sel.sum())})",
                       zorder=3, linewidths=0)
        if np.any(new):
            ax.scatter(steps[new], row[new], s=46, facecolor="none", edgecolor="#000000",
                       linewidth=0.9, label=f"new landmark ({int(new.sum())})", zorder=4)
        title = f"{name}: chosen landmark per observation"
        if np.any(known):
            share = float(np.mean(outcome[known] == CORRECT))
            title += (f" (association accuracy {share:.3f} over {int(known.sum())} observations"
                      " with known truth)")
        ax.set_title(title, fontsize=10)
        ax.set_ylabel("landmark (by id)")
        if len(ids) <= 24:
            ax.set_yticks(np.arange(-1, len(ids)), ["none", *(str(i) for i in ids)])
        else:
            ax.set_ylabel("landmark (id rank; -1: none)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), framealpha=0.85)
    axes[-1].set_xlabel("step")
    return fig


def _per_step_mean(values: np.ndarray, steps: np.ndarray, T: int) -> np.ndarray:
    """Mean of the finite values of each step, (T,), NaN for steps without any."""
    values = np.asarray(values, dtype=float)
    ok = np.isfinite(values)
    total = np.bincount(steps[ok], weights=values[ok], minlength=T)
    count = np.bincount(steps[ok], minlength=T)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


DIVERSITY_KEYS = (
    ("choices", "distinct choices across particles"),
    ("top_share", "share of the most common choice"),
)


def plot_association_diversity(log: Log, traces: Mapping[str, Trace],
                               colors: Mapping[str, str] | None = None) -> Figure | None:
    """Association diversity over time of every trace that recorded it (extras ``choices``: how
    many different landmarks the particles chose for an observation; ``top_share``: the share of
    particles behind the most common choice), as the mean per step. None when no trace has them."""
    keys = [(k, label) for k, label in DIVERSITY_KEYS
            if any(k in t.extras for t in traces.values())]
    if not keys:
        return None
    colors = _colors(traces, colors)
    fig = Figure(figsize=(9.0, 2.6 * len(keys) + 0.6), layout="constrained")
    axes = fig.subplots(len(keys), 1, squeeze=False, sharex=True)[:, 0]
    steps, T = log.obs_step, log.num_steps
    for ax, (key, label) in zip(axes, keys, strict=True):
        for name, trace in traces.items():
            if key not in trace.extras:
                continue
            mean = _per_step_mean(trace.extras[key], steps, T)
            ax.plot(np.arange(T), mean, color=colors[name], lw=1.0, marker=".", ms=3,
                    label=name)
        ax.set_ylabel(label, fontsize=9)
        if key == "top_share":
            ax.set_ylim(0.0, 1.05)
        else:
            ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
        _legend(ax, fontsize=8, loc="best")
    axes[0].set_title("Association diversity (mean over each step's observations)")
    axes[-1].set_xlabel("step")
    return fig


def plot_runtime(traces: Mapping[str, Trace], colors: Mapping[str, str] | None = None,
                 metrics: Mapping[str, Mapping[str, Any]] | None = None) -> Figure:
    """Run time per estimator: the steps (predict + correct) and the final solve stacked, with the
    milliseconds per step written on each bar. ``metrics``: name -> the estimator's metrics
    (``metrics.json``); where they hold its run times, the bars are their means over the runs
    that ran to the end, with the 95 % interval of the steps' time, as in the metrics table;
    else (and for a run that failed) the bar is the trace's one run."""
    colors = _colors(traces, colors)
    names = list(traces)
    steps, finish, ms, err, label = [], [], [], [], []
    for n in names:
        m = (metrics or {}).get(n) or {}
        runs = len(m.get("per_seed") or ())
        if m.get("runtime_s") is not None and m.get("finish_s") is not None:
            steps.append(float(m["runtime_s"]))
            finish.append(float(m["finish_s"]))
            ms.append(None if m.get("ms_per_step") is None else float(m["ms_per_step"]))
            lo, hi = m.get("runtime_s_ci95") or (steps[-1], steps[-1])
            err.append((steps[-1] - lo, hi - steps[-1]))
            label.append(f"mean of {runs} runs" if runs > 1 else "one run")
        else:
            t = traces[n]
            steps.append(t.runtime_s)
            finish.append(t.finish_seconds)
            ms.append(t.ms_per_step)
            err.append((0.0, 0.0))
            label.append("failed" if t.failed else "one run")
    steps_a, finish_a = np.array(steps), np.array(finish)
    fig = Figure(figsize=(max(4.5, 1.5 * len(names) + 2.0), 4.0), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(names))
    ax.bar(x, steps_a, color=[colors[n] for n in names])
    ax.bar(x, finish_a, bottom=steps_a, color=[colors[n] for n in names], alpha=0.45,
           hatch="//")
    yerr = np.array(err).reshape(-1, 2).T
    spread = yerr.any(axis=0)
    if spread.any():
        ax.errorbar(x[spread], steps_a[spread], yerr=yerr[:, spread], fmt="none",
                    ecolor="#333333", capsize=3, lw=1)
    top = steps_a + finish_a + yerr[1]
    for i in range(len(names)):
        cost = "no step timed" if ms[i] is None else f"{ms[i]:.3g} ms/step"
        ax.annotate(f"{cost}\n({label[i]})", (x[i], top[i]),
                    ha="center", va="bottom", fontsize=8, xytext=(0, 2),
                    textcoords="offset points")
    ax.set_xticks(x, names)
    ax.set_ylabel("run time [s]")
    ax.set_ylim(0.0, max(float(np.max(top, initial=0.0)) * 1.25, 1e-6))
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_title("Run time per estimator")
    ax.legend(handles=[Patch(facecolor="#bbbbbb", label="steps (predict + correct)"),
                       Patch(facecolor="#dddddd", hatch="//", label="finish (final solve)")],
              fontsize=8, loc="upper left")
    return fig


def plot_consistency(log: Log, traces: Mapping[str, Trace],
                     colors: Mapping[str, str] | None = None,
                     nis_traces: Mapping[str, Trace] | None = None) -> Figure:
    """Per-step NEES of every estimator's online pose (log scale) with the two-sided 95 % band
    of chi2(3), and the per-step NIS (sum over the step's updates divided by its degrees of
    freedom 2 n_k) with the band of chi2(2 n_k) / (2 n_k). The legend gives the share of the
    steps inside the band (``comparisons/metrics/monte_carlo.py``: the test of one run, no
    average over steps). ``nis_traces``: the traces whose NIS includes the pose uncertainty
    (default: all)."""
    colors = _colors(traces, colors)
    nis_traces = traces if nis_traces is None else nis_traces
    fig = Figure(figsize=(11.0, 6.4), layout="constrained")
    ax_nees, ax_nis = fig.subplots(2, 1, sharex=True)
    T = log.num_steps
    steps = np.arange(T)
    if has_true_poses(log):
        band = None
        for name, trace in traces.items():
            test = nees_test(log, trace)
            if test is None or not test.scored_steps:
                continue
            band = test
            ax_nees.plot(steps, test.statistic, color=colors[name], lw=1.0,
                         label=f"{name} ({100 * test.share_inside:.0f} % of steps in band)")
        if band is not None:
            ax_nees.fill_between(steps, band.lower, band.upper, color="#000000", alpha=0.12,
                                 lw=0, label="95 % band of chi2(3)")
        ax_nees.set_yscale("log")
        _legend_outside(ax_nees, fontsize=8)
    else:
        ax_nees.text(0.5, 0.5, "the log has no true poses with headings: no NEES",
                     ha="center", va="center", transform=ax_nees.transAxes, color="#777777")
    ax_nees.set_ylabel("NEES (pose, 3 dof)")
    ax_nees.set_title("Consistency per step: NEES of the online pose, NIS of the updates")
    ax_nees.grid(True, alpha=0.3)
    drawn = False
    for name, trace in nis_traces.items():
        test = nis_test(log, trace)
        if test is None:
            continue
        drawn = True
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(test.runs > 0, test.dof, np.nan)
            ax_nis.plot(steps, test.statistic / d, color=colors[name], lw=0.8, marker=".", ms=2,
                        label=f"{name} ({100 * test.share_inside:.0f} % of steps in band)")
            ax_nis.plot(steps, test.lower / d, color=colors[name], lw=0.6, ls=":")
            ax_nis.plot(steps, test.upper / d, color=colors[name], lw=0.6, ls=":")
    if drawn:
        ax_nis.set_yscale("log")
        _legend_outside(ax_nis, fontsize=8)
    else:
        ax_nis.text(0.5, 0.5, "no estimator's NIS includes the pose uncertainty",
                    ha="center", va="center", transform=ax_nis.transAxes, color="#777777")
    ax_nis.set_ylabel("NIS / dof (dotted: 95 % band)")
    ax_nis.set_xlabel("step")
    ax_nis.grid(True, alpha=0.3)
    return fig


# (stem, caption) of every figure, in report order.
FIGURES: tuple[tuple[str, str], ...] = (
    ("trajectories", "Trajectories over the reference (aligned to the ground truth)"),
    ("map", "Final maps with 2-sigma ellipses and the true landmarks"),
    ("position_error", "Position error over time"),
    ("consistency", "NEES and NIS over time with the per-step 95 % chi-square bands"),
    ("associations", "Association timeline"),
    ("association_diversity", "Association diversity over time"),
    ("runtime", "Run time per estimator"),
)


def make_figures(log: Log, traces: Mapping[str, Trace],
                 colors: Mapping[str, str] | None = None, *, gate: float | None = None,
                 nis_traces: Mapping[str, Trace] | None = None,
                 metrics: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Figure]:
    """All figures by stem (see FIGURES), skipping the ones with nothing to show (diversity).

    gate: the map gate of the GOSPA cut-off (default the metrics'); nis_traces: the traces whose
    NIS includes the pose uncertainty (default all); metrics: name -> the estimator's metrics,
    for the run times over all runs (``plot_runtime``)."""
    colors = _colors(traces, colors)
    figs: dict[str, Figure | None] = {
        "trajectories": plot_trajectories(log, traces, colors),
        "map": plot_map(log, traces, colors, gate),
        "position_error": plot_position_error(log, traces, colors),
        "consistency": plot_consistency(log, traces, colors, nis_traces),
        "associations": plot_association_timeline(log, traces, colors),
        "association_diversity": plot_association_diversity(log, traces, colors),
        "runtime": plot_runtime(traces, colors, metrics),
    }
    note = first_run_note(metrics)
    if note:
        for stem, fig in figs.items():
            # the run times are over all runs; a message figure draws no run
            if fig is not None and stem != "runtime" and any(a.axison for a in fig.axes):
                _footnote(fig, note)
    return {k: v for k, v in figs.items() if v is not None}


def first_run_note(metrics: Mapping[str, Mapping[str, Any]] | None) -> str:
    """What the figures of a comparison with repeated runs show: each estimator's first run;
    "" when every estimator ran once."""
    repeated = []
    for name, m in (metrics or {}).items():
        runs = m.get("per_seed") or ()
        if len(runs) > 1:
            repeated.append(f"{name}: seed {runs[0].get('seed')}, the first of {len(runs)} runs")
    if not repeated:
        return ""
    return ("drawn: each estimator's first run (" + "; ".join(repeated)
            + "); the tables give the mean over the runs")


def _footnote(fig: Figure, text: str) -> None:
    """``text`` in small print under the figure, in room the constrained layout keeps free for
    it (every figure here has that layout; another one gets the text over its bottom edge)."""
    engine = fig.get_layout_engine()
    if isinstance(engine, ConstrainedLayoutEngine):
        engine.set(rect=(0.0, 0.035, 1.0, 0.965))
    fig.text(0.995, 0.004, text, ha="right", va="bottom", fontsize=7, color="#555555")
