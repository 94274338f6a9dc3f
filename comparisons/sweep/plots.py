"""Robustness figures of a sweep (matplotlib ``Figure`` objects, never pyplot; PNG + SVG).

* ``<label>_<axis>``: for one log and one grid axis, six panels against the axis: association
  accuracy, ATE, spurious and duplicate landmarks, FastSLAM's association diversity (mean number
  of distinct association choices among the particles per observation) and the share of
  diverged runs; one line per estimator (FastSLAM per particle count), the mean over seeds with
  its 95 % t-interval as a band.
* ``diverged``: the share of diverged runs per log and estimator line, over all cells.
* ``<label>_nees``: for one simulated log, the pose NEES averaged over the seeds at the easiest
  cell, per step and line, with the two-sided 95 % bounds of chi2(3 R) / R.
* ``paired_<line>_vs_<baseline>``: for one comparison of the sweep's ``compare``, the per-seed
  difference line - baseline in every (log, cell), one panel per metric, with its 95 %
  t-interval; filled where the interval excludes 0.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from comparisons.plots import estimator_colors, save_figure

from .analysis import (
    AXIS_NAMES,
    CURVE_METRICS,
    Curve,
    NeesCurve,
    Overview,
    PairedCell,
    by_pair,
    cell_text,
)


def line_colors(lines: list[str]) -> dict[str, str]:
    """Estimator colours of the run report; FastSLAM lines in shades of its blue, darker for more
    particles."""
    base = estimator_colors([ln.partition("-")[0] for ln in lines])
    counts = sorted({int(ln.partition("-")[2]) for ln in lines
                     if ln.partition("-")[2].isdigit()})
    out = {}
    blues = colormaps["Blues"]
    for ln in lines:
        name, _, count = ln.partition("-")
        if count.isdigit() and len(counts) > 1:
            out[ln] = blues(0.4 + 0.55 * counts.index(int(count)) / (len(counts) - 1))
        else:
            out[ln] = base[name]
    return out


# Lines that share a colour (variants of one estimator: "ekf", "ekf-jcbb", ...) differ in dash,
# marker and bar hatch, in this order.
VARIANT_STYLES = (("-", "o", ""), ("--", "s", "//"), (":", "^", ".."), ("-.", "D", "xx"),
                  ((0, (5, 1, 1, 1)), "v", "\\\\"), ((0, (1, 1)), "P", "++"))


def line_styles(lines: list[str]) -> dict[str, tuple[object, str, str]]:
    """(dash, marker, hatch) per line: the k-th line of a colour (:func:`line_colors`) gets the
    k-th of VARIANT_STYLES, so that an estimator's variants stay apart."""
    colors = line_colors(lines)
    seen: dict[str, int] = {}
    out = {}
    for ln in lines:
        key = str(colors[ln])
        k = seen.get(key, 0)
        seen[key] = k + 1
        out[ln] = VARIANT_STYLES[k % len(VARIANT_STYLES)]
    return out


def safe_stem(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "x"


def curve_figure(curve: Curve, unit: str | None = None) -> Figure:
    metrics = list(CURVE_METRICS)
    fig = Figure(figsize=(13.0, 7.2), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    colors = line_colors(list(curve.stats))
    styles = line_styles(list(curve.stats))
    xs = np.asarray(curve.xs, dtype=float)
    for ax, (metric, title) in zip(axes, metrics, strict=True):
        drawn = False
        for line, table in curve.stats.items():
            row = table[metric]
            mean = np.array([s.mean for s in row])
            half = np.array([s.half_width if s.n > 1 else math.nan for s in row])
            if not np.any(np.isfinite(mean)):
                continue
            drawn = True
            dash, marker, _ = styles[line]
            ax.plot(xs, mean, marker=marker, ms=4, lw=1.6, ls=dash, color=colors[line],
                    label=line)
            ok = np.isfinite(half) & (metric != "diverged")  # a share: no t-band
            if ok.any():
                ax.fill_between(xs, np.where(ok, mean - half, np.nan),
                                np.where(ok, mean + half, np.nan), color=colors[line],
                                alpha=0.18, lw=0)
        label = title if metric != "ate_rmse" or not unit else f"{title} [{unit}]"
        ax.set_title(label, fontsize=10)
        ax.set_xlabel(AXIS_NAMES.get(curve.axis, curve.axis), fontsize=9)
        ax.grid(True, alpha=0.3)
        if metric in ("association_accuracy", "diverged"):
            ax.set_ylim(-0.03, 1.03)
        if not drawn:
            ax.text(0.5, 0.5, "not defined for this log\n(or no estimator reports it)",
                    ha="center", va="center", transform=ax.transAxes, color="#777777",
                    fontsize=9)
    handles, labels = axes[0].get_legend_handles_labels()
    for ax in axes[1:]:
        h, lab = ax.get_legend_handles_labels()
        for hh, ll in zip(h, lab, strict=True):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    if handles:
        fig.legend(handles, labels, loc="outside right center", fontsize=9)
    fig.suptitle(f"{curve.label}: robustness against {curve.axis} "
                 "(mean over seeds, 95 % t-interval)", fontsize=12)
    return fig


def diverged_figure(rows: list[Overview]) -> Figure | None:
    rows = [r for r in rows if r.stats["diverged"].n > 0]
    if not rows:
        return None
    labels = list(dict.fromkeys(r.label for r in rows))
    lines = list(dict.fromkeys(r.line for r in rows))
    colors = line_colors(lines)
    styles = line_styles(lines)
    fig = Figure(figsize=(max(6.0, 1.6 * len(labels) + 3), 3.8), layout="constrained")
    ax = fig.add_subplot()
    width = 0.8 / max(len(lines), 1)
    for j, line in enumerate(lines):
        xs, ys, counts = [], [], []
        for i, label in enumerate(labels):
            match = [r for r in rows if r.label == label and r.line == line]
            if match:
                stat = match[0].stats["diverged"]
                xs.append(i + (j - (len(lines) - 1) / 2) * width)
                ys.append(stat.mean)
                counts.append(f"{round(stat.mean * stat.n)}/{stat.n}")
        ax.bar(xs, ys, width=width * 0.95, color=colors[line], hatch=styles[line][2],
               edgecolor="white", label=line)
        # the count on every bar: a share of 0 draws no bar, and says so
        for x, y, text in zip(xs, ys, counts, strict=True):
            ax.annotate(text, (x, y), xytext=(0, 2), textcoords="offset points", ha="center",
                        va="bottom", fontsize=7)
    ax.set_xticks(range(len(labels)), labels)
    ax.set_ylim(0, 1.12)
    ax.set_ylabel("share of runs diverged")
    ax.set_title("Diverged runs per log and estimator, all cells and seeds\n(ATE above the "
                 "log's threshold, no finite estimate, or the estimator failed)", fontsize=10)
    ax.grid(True, axis="y", alpha=0.3)
    # under the axes: right of them it would cover the end of a title wider than they are
    fig.legend(loc="outside lower center", fontsize=9, ncol=min(len(lines), 4))
    return fig


def nees_figure(label: str, nees: list[NeesCurve]) -> Figure:
    """The Monte Carlo NEES over time of one log's lines (log scale) and the chi2(3 R) / R
    bounds; the legend gives each line's share of steps inside and its R."""
    fig = Figure(figsize=(10.0, 4.6), layout="constrained")
    ax = fig.add_subplot()
    colors = line_colors([c.line for c in nees])
    styles = line_styles([c.line for c in nees])
    for c in nees:
        t = c.test
        steps = np.arange(len(t.statistic))
        R = int(t.runs.max())
        ax.plot(steps, t.statistic, color=colors[c.line], lw=1.0, ls=styles[c.line][0],
                label=f"{c.line} (R = {R}: {100 * t.share_inside:.0f} % of steps inside)")
        ax.plot(steps, t.upper, color=colors[c.line], lw=0.6, ls=":")
        ax.plot(steps, t.lower, color=colors[c.line], lw=0.6, ls=":")
    ax.set_yscale("log")
    # Degenerate particle sets reach 1e10 and more: keep the bounds readable, clip above.
    highest = max((float(np.nanmax(c.test.statistic, initial=1.0)) for c in nees), default=1.0)
    bound = max((float(np.nanmax(c.test.upper, initial=1.0)) for c in nees), default=1.0)
    if highest > 1e3 * bound:
        ax.set_ylim(top=1e3 * bound)
        ax.text(0.99, 0.98, "values above the axis clipped", transform=ax.transAxes,
                ha="right", va="top", fontsize=8, color="#555555")
    ax.set_xlabel("step")
    ax.set_ylabel("pose NEES averaged over the seeds")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{label}: Monte Carlo NEES at the easiest cell (dotted: 95 % bounds of "
                 "chi2(3 R) / R)", fontsize=11)
    ax.legend(fontsize=8, loc="upper left")
    return fig


# Metrics in the log's length unit, which differs between logs: drawn relative to the baseline.
RELATIVE_METRICS = ("ate_rmse",)


def paired_figure(cells: list[PairedCell]) -> Figure:
    """The differences of one (line, baseline) pair: one row per (log, cell), one panel per
    metric (a length relative to the baseline's mean); a filled marker where the 95 % interval
    excludes 0."""
    metrics = list(dict.fromkeys(c.metric for c in cells))
    rows = list(dict.fromkeys((c.label, cell_text(c.cell)) for c in cells))
    fig = Figure(figsize=(4.2 * len(metrics) + 2.6, 0.28 * len(rows) + 1.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(metrics), sharey=True))
    names = dict(CURVE_METRICS)
    for ax, metric in zip(axes, metrics, strict=True):
        relative = metric in RELATIVE_METRICS
        for c in (c for c in cells if c.metric == metric):
            y = rows.index((c.label, cell_text(c.cell)))
            d = c.difference
            half = d.half_width if d.n > 1 and math.isfinite(d.half_width) else 0.0
            if relative and not c.baseline_mean > 0:
                continue  # no relative difference to a zero baseline
            scale = 100.0 / c.baseline_mean if relative else 1.0
            excluded = c.verdict in ("higher", "lower")
            ax.errorbar(d.mean * scale, y, xerr=half * scale, fmt="o", ms=5, color="#1f4e79",
                        capsize=2, mfc="#1f4e79" if excluded else "white", lw=1.2)
        ax.axvline(0.0, color="#555555", lw=0.8)
        ax.set_title(names.get(metric, metric), fontsize=10)
        ax.set_xlabel(f"{cells[0].line} - {cells[0].baseline}"
                      + (" [% of the baseline's mean]" if relative else ""), fontsize=9)
        ax.grid(True, axis="x", alpha=0.3)
        # at most 5 ticks: the labels of small differences are long
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5))
    axes[0].set_yticks(range(len(rows)), [f"{lb}: {ct}" for lb, ct in rows], fontsize=8)
    axes[0].invert_yaxis()
    fig.suptitle(f"{cells[0].line} against {cells[0].baseline}: paired by seed, mean "
                 "difference with 95 % t-interval (filled: the interval excludes 0)", fontsize=11)
    return fig


def write_figures(curves: list[Curve], rows: list[Overview], out_dir: str | Path,
                  units: dict[str, str] | None = None, nees: list[NeesCurve] | None = None
                  ) -> list[tuple[str, Path, str]]:
    """Write every figure (PNG + SVG) into ``out_dir``; returns (stem, png path, caption)."""
    units = units or {}
    written = []
    by_label: dict[str, list[NeesCurve]] = {}
    for c in nees or []:
        by_label.setdefault(c.label, []).append(c)
    for label, group in by_label.items():
        stem = safe_stem(f"{label}_nees")
        png, _ = save_figure(nees_figure(label, group), out_dir, stem)
        written.append((stem, png, f"{label}: pose NEES per step averaged over the seeds "
                        "(independent simulated logs) at the easiest cell, with the two-sided "
                        "95 % bounds of chi2(3 R) / R; a consistent filter stays inside at about "
                        "95 % of the steps."))
    for c in curves:
        stem = safe_stem(f"{c.label}_{c.axis}")
        fig = curve_figure(c, units.get(c.label))
        png, _ = save_figure(fig, out_dir, stem)
        written.append((stem, png, f"{c.label}: metrics against {c.axis}; other axes at their "
                        "easiest value; mean over seeds with 95 % t-interval bands."))
    fig = diverged_figure(rows)
    if fig is not None:
        png, _ = save_figure(fig, out_dir, "diverged")
        written.append(("diverged", png, "Share of diverged runs (ATE above the log's "
                        "threshold, no finite ATE, or the estimator failed on the way) per "
                        "estimator."))
    return written


def write_paired_figures(cells: list[PairedCell], out_dir: str | Path
                         ) -> list[tuple[str, Path, str]]:
    """One figure per compared pair (PNG + SVG) into ``out_dir``; returns (stem, png path,
    caption), in the order of the pairs."""
    written = []
    for group in by_pair(cells):
        line, baseline = group[0].line, group[0].baseline
        stem = safe_stem(f"paired_{line}_vs_{baseline}")
        png, _ = save_figure(paired_figure(group), out_dir, stem)
        written.append((stem, png, f"{line} against {baseline}, seed by seed in every cell: the "
                        "mean difference with its 95 % t-interval (ATE relative to the "
                        "baseline's mean)."))
    return written
