"""From the records of ``results.jsonl`` to robustness curves: means with 95 % t-intervals.

For each log (``label``) and each grid axis that takes more than one value there, the curve of a
metric against that axis holds the other axes at their easiest value (least clutter, least
noise, detection probability and landmark spacing highest, see EASIEST), so a one-axis-at-a-time
study reads directly and a full product still gives clean one-factor curves. Each point is the
mean over the seeds of the trials that ran (status "ok") and have the metric defined (the share
of diverged runs also counts the runs whose estimator failed), with the
95 % confidence interval of the mean: mean +- t(0.975, n - 1) s / sqrt(n) (no band for n = 1;
``comparisons.metrics.aggregate.mean_ci``, the same as a run's repeated seeds).

A run counts as diverged when its ATE exceeds the log's ``diverged_ate`` threshold, when it is
not finite although the log has ground truth positions, or when the estimator itself failed on
the way (a non-finite pose ends a run as a failure; a failure at the estimator's start, of the
metrics or of the trial's setup is not a divergence and is not scored).

The sweep's ``compare`` pairs (line, baseline) are compared seed by seed in every (log, cell)
(:func:`paired`): the mean of the per-seed differences with its t-interval.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from comparisons.metrics.aggregate import Stat, mean_ci
from comparisons.trace import FAILED, IN_THE_METRICS
from estimators import ESTIMATORS

# Which end of an axis is easy: "min" (the smallest value) or "max".
EASIEST: dict[str, str] = {"clutter_rate": "min", "noise_scale": "min",
                           "detection_probability": "max", "landmark_spacing": "max",
                           "landmark_count": "min"}
CURVE_METRICS: tuple[tuple[str, str], ...] = (
    ("association_accuracy", "association accuracy"),
    ("ate_rmse", "ATE"),
    ("spurious", "spurious landmarks"),
    ("duplicates", "duplicate landmarks"),
    ("choices_mean", "association diversity (distinct choices per observation)"),
    ("diverged", "share of diverged runs"),
)
AXIS_NAMES = {"clutter_rate": "clutter rate (false detections per step)",
              "noise_scale": "noise scale (x the sensor sigmas)",
              "detection_probability": "detection probability",
              "landmark_spacing": "landmark spacing (minimum)",
              "landmark_count": "landmark count"}


def estimator_failed(record: dict[str, Any]) -> bool:
    """Whether the trial's estimator failed while it ran (its metrics record the estimator's
    own failure status at a step or at the end), as opposed to before it ran (at the start: a
    parameter the estimator refused, a start it could not take), in the metrics, or in the
    trial around it."""
    status = str((record.get("metrics") or {}).get("status") or "")
    return (status.startswith(FAILED) and not status.startswith(f"{FAILED}: {IN_THE_METRICS}")
            and "at the start" not in status)


def metric_value(record: dict[str, Any], key: str) -> float | None:
    """One metric of a finished trial (None where not defined); ``diverged`` is 0 or 1.

    A run diverged when its ATE is above the trial's ``diverged_ate``, when it has no finite
    estimate, or when its estimator failed on the way (:func:`estimator_failed`); a trial that
    failed otherwise (before its estimator ran, in the metrics, after them) is not scored."""
    metrics = record.get("metrics") or {}
    if key == "diverged":
        threshold = record.get("diverged_ate")
        if threshold is None or not (record.get("log") or {}).get("has_truth_positions"):
            return None
        if record.get("status") != "ok":
            return 1.0 if estimator_failed(record) else None
        ate = metrics.get("ate_rmse")
        if ate is None:  # the log has truth positions: no ATE means a non-finite estimate
            return 1.0
        return float(ate > threshold)
    if record.get("status") != "ok":
        return None
    if key in metrics:
        v = metrics[key]
    else:
        v = (record.get("extras") or {}).get(key)
    return None if v is None else float(v)


def line_order(lines: list[str]) -> list[str]:
    """Estimators in the registry's order, particle-count lines by count."""
    rank = {name: i for i, name in enumerate(ESTIMATORS)}

    def key(line: str) -> tuple:
        base, _, count = line.partition("-")
        return (rank.get(base, 9), base, int(count) if count.isdigit() else 0, line)

    return sorted(set(lines), key=key)


def axes_of(records: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """Grid axes that take more than one value in ``records``, their values sorted."""
    values: dict[str, set] = defaultdict(set)
    for r in records:
        for k, v in (r.get("grid") or {}).items():
            values[k].add(v)
    return {k: sorted(v) for k, v in values.items() if len(v) > 1}


def easiest(axis: str, values: list[Any]) -> Any:
    return max(values) if EASIEST.get(axis, "min") == "max" else min(values)


@dataclass
class Curve:
    label: str
    axis: str
    xs: list[Any]
    # line -> metric -> [Stat per x]
    stats: dict[str, dict[str, list[Stat]]]


def curves(records: list[dict[str, Any]]) -> list[Curve]:
    """Every (log, axis) curve set of the records (see the module docstring)."""
    by_label: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        by_label[r["label"]].append(r)
    out: list[Curve] = []
    for label, recs in by_label.items():
        axes = axes_of(recs)
        all_values: dict[str, set] = defaultdict(set)
        for r in recs:
            for k, v in (r.get("grid") or {}).items():
                all_values[k].add(v)
        for axis, xs in axes.items():
            fixed = {k: easiest(k, sorted(v)) for k, v in all_values.items() if k != axis}
            chosen = [r for r in recs
                      if all((r.get("grid") or {}).get(k) == v for k, v in fixed.items())]
            lines = line_order([r["line"] for r in chosen])
            table: dict[str, dict[str, list[Stat]]] = {}
            for line in lines:
                table[line] = {}
                for metric, _ in CURVE_METRICS:
                    row = []
                    for x in xs:
                        vals = [metric_value(r, metric) for r in chosen
                                if r["line"] == line and r["grid"].get(axis) == x]
                        row.append(mean_ci([v for v in vals if v is not None]))
                    table[line][metric] = row
            out.append(Curve(label, axis, xs, table))
    return out


@dataclass
class Overview:
    """Per log and line over every cell: trials, failed, and the main metrics' means."""

    label: str
    line: str
    trials: int
    failed: int
    estimator_failed: int
    stats: dict[str, Stat]


def overview(records: list[dict[str, Any]]) -> list[Overview]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r["label"], r["line"])].append(r)
    labels = list(dict.fromkeys(r["label"] for r in records))
    out = []
    for label in labels:
        for line in line_order([ln for (lb, ln) in groups if lb == label]):
            recs = groups[(label, line)]
            st = {}
            for metric, _ in CURVE_METRICS:
                vals = [metric_value(r, metric) for r in recs]
                st[metric] = mean_ci([v for v in vals if v is not None])
            out.append(Overview(label, line, len(recs),
                                sum(r.get("status") != "ok" for r in recs),
                                sum(r.get("status") == "ok"
                                    and (r.get("metrics") or {}).get("status") != "ok"
                                    for r in recs), st))
    return out


def findings(curve_list: list[Curve]) -> list[str]:
    """One sentence per (log, axis): association accuracy and ATE from the easiest to the
    hardest value for each line, best line at the hardest value first."""
    out = []
    for c in curve_list:
        order = c.xs if EASIEST.get(c.axis, "min") == "min" else list(reversed(c.xs))
        i_easy, i_hard = c.xs.index(order[0]), c.xs.index(order[-1])
        parts = []
        for metric, name in (("association_accuracy", "association accuracy"), ("ate_rmse", "ATE")):
            entries = []
            for line, table in c.stats.items():
                a, b = table[metric][i_easy], table[metric][i_hard]
                if a.n and b.n:
                    entries.append((b.mean, line, a.mean))
            if not entries:
                continue
            reverse = metric == "association_accuracy"  # higher is better there
            entries.sort(reverse=reverse)
            text = ", ".join(f"{line} {a:.3g} → {b:.3g}" for b, line, a in entries)
            parts.append(f"{name}: {text}")
        if parts:
            out.append(f"{c.label}, {c.axis} {order[0]} → {order[-1]}: " + "; ".join(parts))
    return out


@dataclass
class NeesCurve:
    """The Monte Carlo NEES test of one (log, line) over the sweep's seeds at the easiest grid
    cell: the seeds of a simulated log are independent logs, so the per-step NEES averaged over
    them is tested against chi2(3 R) / R (``comparisons.metrics.monte_carlo``)."""

    label: str
    line: str
    test: Any  # comparisons.metrics.monte_carlo.ConsistencyTest


def nees_curves(records: list[dict[str, Any]]) -> list[NeesCurve]:
    """Per simulated log and line, the Monte Carlo NEES test over the seeds of the trials that
    ran at the cell where every axis takes its easiest value (the runs must have one length; a
    log read from files is left out: its seeds share the log's noise). A run whose estimator
    failed on the way takes part: its NEES is NaN from the failure on, which counts as outside
    the band (``comparisons/metrics/monte_carlo.py``)."""
    import numpy as np

    from comparisons.metrics.monte_carlo import monte_carlo_consistency

    out: list[NeesCurve] = []
    by_label: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        by_label[r["label"]].append(r)
    for label, recs in by_label.items():
        values: dict[str, set] = defaultdict(set)
        for r in recs:
            for k, v in (r.get("grid") or {}).items():
                values[k].add(v)
        cell = {k: easiest(k, sorted(v)) for k, v in values.items()}
        chosen = [r for r in recs if r.get("series")
                  and (r.get("log") or {}).get("scenario_seed") is not None
                  and all((r.get("grid") or {}).get(k) == v for k, v in cell.items())]
        for line in line_order([r["line"] for r in chosen]):
            runs = [r["series"] for r in chosen if r["line"] == line]
            lengths = {len(s["nees"]) for s in runs}
            if len(lengths) != 1:
                continue
            nees = np.array([[np.nan if v is None else v for v in s["nees"]] for s in runs])
            scored = np.array([s["nees_scored"] for s in runs], dtype=bool)
            out.append(NeesCurve(label, line, monte_carlo_consistency(nees, 3, scored=scored)))
    return out


PAIRED_METRICS: tuple[str, ...] = ("association_accuracy", "ate_rmse")
CellKey = tuple[tuple[str, float], ...]


@dataclass
class PairedCell:
    """One (log, grid cell) of a comparison of ``line`` against ``baseline``: the seeds where
    both ran and ``metric`` is defined, the two means over those seeds and the mean of the
    per-seed differences (line - baseline) with its 95 % t-interval. Pairing by seed removes the
    variation the two share (the same simulated log, the same injected clutter), which is most
    of it, so a difference can be resolved that the two lines' own intervals would hide.

    ``unpaired``: seeds where one of the two has the metric and the other has not (a failed
    run, a non-finite estimate); they are left out of the difference, so a line that breaks on
    its hardest seeds is compared on the others only, and the report says how many.
    ``repeated``: the seeds are copies of one run, so the difference counts once (n = 1, no
    interval): both estimators are deterministic and the log does not change with the seed (a
    log read from files without injected noise: the trial's ``log.varies_with_seed`` is
    false). Decided from what ran, not from the values: on simulated logs two lines can agree
    on every seed (accuracy 1.0 each) and still be independent samples. (A results file
    without ``varies_with_seed`` falls back to the values: every seed gave both the same.)"""

    label: str
    cell: dict[str, Any]
    line: str
    baseline: str
    metric: str
    line_mean: float
    baseline_mean: float
    difference: Stat
    unpaired: int = 0
    repeated: bool = False

    @property
    def verdict(self) -> str:
        """"higher" / "lower" where the interval excludes 0, "no difference resolved" where it
        holds 0, "no interval (n < 2)" for a single run."""
        iv = self.difference.interval
        if iv is None:
            return "no interval (n < 2)"
        if iv[0] > 0:
            return "higher"
        if iv[1] < 0:
            return "lower"
        return "no difference resolved"


def cell_key(cell: dict[str, Any]) -> CellKey:
    """A grid cell as a sortable key: its (axis, value) pairs by axis name."""
    return tuple(sorted((k, float(v)) for k, v in cell.items()))


def cell_text(cell: dict[str, Any]) -> str:
    """A grid cell as ``key = value, ...`` (``-`` for a log with one cell)."""
    return ", ".join(f"{k} = {v:g}" for k, v in cell.items()) or "-"


def paired(records: list[dict[str, Any]], pairs: Sequence[tuple[str, str]],
           metrics: tuple[str, ...] = PAIRED_METRICS) -> list[PairedCell]:
    """Per pair, metric, log and grid cell, the seed-by-seed comparison of the pair's line
    against its baseline (:class:`PairedCell`); the cells of a log sorted by their grid values
    (axis by axis, in the order of the axes' names). Cells where the two have no seed in common
    are left out."""
    from estimators import is_stochastic

    values: dict[tuple, dict[int, float]] = defaultdict(dict)
    cells: dict[tuple[str, CellKey], dict[str, Any]] = {}
    labels: list[str] = []
    # (label, cell, line): whether every seed runs the same thing; None where a record does not
    # say (a results file without varies_with_seed)
    copies: dict[tuple, bool | None] = {}
    for r in records:
        cell = r.get("grid") or {}
        key = (r["label"], cell_key(cell))
        cells.setdefault(key, cell)
        if r.get("log") is not None:   # a trial that died before its log has no say
            varies = r["log"].get("varies_with_seed")
            same = None if varies is None else not varies and not is_stochastic(r["estimator"])
            before = copies.get((*key, r["line"]), True)
            copies[(*key, r["line"])] = None if None in (before, same) else before and same
        if r["label"] not in labels:
            labels.append(r["label"])
        for metric in metrics:
            v = metric_value(r, metric)
            if v is not None and math.isfinite(v):
                values[(*key, r["line"], metric)][r["seed"]] = v
    out: list[PairedCell] = []
    for line, baseline in pairs:
        for metric in metrics:
            for label in labels:
                for key in sorted(k for k in cells if k[0] == label):
                    a = values.get((*key, line, metric), {})
                    b = values.get((*key, baseline, metric), {})
                    seeds = sorted(set(a) & set(b))
                    if not seeds:
                        continue
                    both = [copies.get((*key, x), False) for x in (line, baseline)]
                    if None in both:   # an older results file: the values decide
                        repeated = len({(a[s], b[s]) for s in seeds}) == 1
                    else:
                        repeated = all(both)
                    repeated = repeated and len(seeds) > 1
                    diffs = [a[s] - b[s] for s in (seeds[:1] if repeated else seeds)]
                    out.append(PairedCell(
                        label, cells[key], line, baseline, metric,
                        sum(a[s] for s in seeds) / len(seeds),
                        sum(b[s] for s in seeds) / len(seeds), mean_ci(diffs),
                        unpaired=len(set(a) ^ set(b)), repeated=repeated))
    return out


def by_pair(cells: list[PairedCell]) -> list[list[PairedCell]]:
    """The cells of :func:`paired` grouped by (line, baseline), in the order of the pairs."""
    groups: dict[tuple[str, str], list[PairedCell]] = {}
    for c in cells:
        groups.setdefault((c.line, c.baseline), []).append(c)
    return list(groups.values())


def paired_findings(cells: list[PairedCell]) -> list[str]:
    """One sentence per pair, metric and log: in how many cells the line is higher or lower than
    its baseline, and in how many of those the interval of the difference excludes 0."""
    groups: dict[tuple[str, str, str, str], list[PairedCell]] = defaultdict(list)
    for c in cells:
        groups[(c.line, c.baseline, c.metric, c.label)].append(c)
    out = []
    for (line, baseline, metric, label), group in groups.items():
        up = [c for c in group if c.difference.mean > 0]
        down = [c for c in group if c.difference.mean < 0]
        name = dict(CURVE_METRICS).get(metric, metric)
        single = sum(c.difference.n < 2 for c in group)
        out.append(
            f"{line} against {baseline}, {name} on {label}: higher in {len(up)} of {len(group)} "
            f"cells ({sum(c.verdict == 'higher' for c in up)} with the interval above 0), lower "
            f"in {len(down)} ({sum(c.verdict == 'lower' for c in down)} with it below 0)"
            + (f"; {single} of one run, without an interval" if single else ""))
    return out
