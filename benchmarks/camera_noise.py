"""Range-bearing noise against ground truth, by range: how a log's sensor errors grow with
distance (a measurement, not a test).

For every observation with a known landmark, the residual z - h(x_true, m_true) of the shared
measurement model (estimators/models/measurement.py; bearing wrapped) at the true robot-centre
pose and the true landmark (comparisons.logs.log.truth_residuals, the residuals the MRCLAM
reader derives its noise constants from). The bins are by
the true range h(x_true, m_true)[0], not the measured one: binning by a noisy quantity would
move residuals into the neighbouring bins by their own sign and bias the medians. Per bin the
table gives the count, and for range and bearing the median (a bias), the robust spread
1.4826 MAD about the median and the RMS about zero (bias included, the rule of the MRCLAM
reader's sensor constants).

    PYTHONPATH=. python benchmarks/camera_noise.py [--mrclam ../shared/data/mrclam_dataset6]
        [--robots 1 2 4] [--bins 0 1 1.5 2 2.5 3 3.5 4 4.5 5 6 8 inf] [--per-robot]

(from the repository root). The residuals of all the given robots are pooled; ``--per-robot``
prints one table per robot as well. The shipped estimators assume one (range, bearing) sigma
pair whatever the range (data/configs/mrclam.toml); this table is what such a constant stands
in for.

Then, per robot, the bearing residuals against the true yaw rate (the derivative of the
unwrapped true heading over the step times): the least-squares line b = tau omega + b0 over the
residuals within MAX_BEARING_RESIDUAL. A camera image taken tau before its timestamp sees a
landmark at the heading theta(t - tau) ~ theta(t) - tau omega, its bearing larger by tau omega:
tau is the camera's latency against the logged times, b0 a fixed bearing bias (the camera's
mounting), and the RMS about the line what is left once both are known.
"""

from __future__ import annotations

import argparse
import itertools
import math
from pathlib import Path

import numpy as np
from scipy.stats import median_abs_deviation

from comparisons.logs import read_log
from comparisons.logs.log import Log, true_centre_poses
from comparisons.logs.log import truth_residuals as _residuals

BINS = (0.0, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 6.0, 8.0, math.inf)
# Bearing residuals beyond this (rad) are outliers (wrong detections), left out of the yaw-rate
# line; the robust spread is 0.01-0.02 rad.
MAX_BEARING_RESIDUAL = 0.2
# A bin with fewer residuals is left out: its median and MAD would say little.
MIN_COUNT = 10


def truth_residuals(log: Log, residuals: tuple[np.ndarray, ...] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(N_k,) true ranges and (N_k, 2) residuals (range, bearing) of the observations whose
    true landmark is known and mapped (observations where the true pose is unknown left out);
    ``residuals``: comparisons.logs.log.truth_residuals(log), when already computed."""
    _, z_true, dz = _residuals(log) if residuals is None else residuals
    return z_true[:, 0], dz


def bearing_against_yaw_rate(log: Log, residuals: tuple[np.ndarray, ...] | None = None
                             ) -> dict[str, float]:
    """The line b = tau omega + b0 of the bearing residuals b against the true yaw rate omega
    (rad/s) at their steps (module docstring): tau (s), b0 (rad), the count, the RMS of the
    residuals about zero and about the line, and their correlation. ``residuals`` as for
    :func:`truth_residuals`."""
    rows, _, dz = _residuals(log) if residuals is None else residuals
    heading = true_centre_poses(log)[:, 2]
    ok = np.isfinite(heading)
    omega = np.full(len(heading), np.nan)
    if np.count_nonzero(ok) >= 2:
        t = np.asarray(log.timestamps, dtype=float)[ok]
        omega[ok] = np.gradient(np.unwrap(heading[ok]), t)
    w = omega[log.obs_step[rows]]
    b = dz[:, 1]
    use = np.isfinite(w) & (np.abs(b) <= MAX_BEARING_RESIDUAL)
    if np.count_nonzero(use) < 3:
        raise ValueError(f"log {log.name!r}: fewer than 3 bearing residuals with a yaw rate")
    A = np.column_stack([w[use], np.ones(np.count_nonzero(use))])
    (tau, b0), *_ = np.linalg.lstsq(A, b[use], rcond=None)
    left = b[use] - A @ np.array([tau, b0])
    return {"count": float(np.count_nonzero(use)), "tau": float(tau), "b0": float(b0),
            "rms": float(np.sqrt(np.mean(b[use] ** 2))),
            "rms_about_line": float(np.sqrt(np.mean(left ** 2))),
            "correlation": float(np.corrcoef(w[use], b[use])[0, 1])}


def check_bins(bins: tuple[float, ...]) -> None:
    """Raise ValueError unless ``bins`` are at least two increasing edges."""
    if len(bins) < 2 or np.any(np.diff(bins) <= 0):
        raise ValueError(f"range bins must be at least two increasing edges, got {list(bins)}")


def range_table(ranges: np.ndarray, residuals: np.ndarray, bins: tuple[float, ...] = BINS
                ) -> list[dict[str, float]]:
    """Per range bin [lo, hi) (increasing edges) with at least MIN_COUNT residuals: count, and
    for range (r_) and bearing (b_) the median, the robust spread (1.4826 MAD about the median)
    and the RMS about zero."""
    check_bins(bins)
    rows = []
    for lo, hi in itertools.pairwise(bins):
        sel = (ranges >= lo) & (ranges < hi)
        if np.count_nonzero(sel) < MIN_COUNT:
            continue
        row = {"lo": lo, "hi": hi, "count": float(np.count_nonzero(sel))}
        for key, e in (("r", residuals[sel, 0]), ("b", residuals[sel, 1])):
            med = float(np.median(e))
            row[f"{key}_median"] = med
            row[f"{key}_robust"] = float(median_abs_deviation(e, scale="normal"))
            row[f"{key}_rms"] = float(np.sqrt(np.mean(e * e)))
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, float]]) -> str:
    """The rows of :func:`range_table` as a Markdown table (lengths in the log's unit)."""
    out = ["| true range | n | range median | range robust sd | range RMS | bearing median "
           "[rad] | bearing robust sd | bearing RMS |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['lo']:g}-{r['hi']:g} | {r['count']:.0f} | {r['r_median']:+.3f} | "
                   f"{r['r_robust']:.3f} | {r['r_rms']:.3f} | {r['b_median']:+.4f} | "
                   f"{r['b_robust']:.4f} | {r['b_rms']:.4f} |")
    return "\n".join(out)


def _print_table(title: str, ranges: np.ndarray, residuals: np.ndarray,
                 bins: tuple[float, ...]) -> None:
    rows = range_table(ranges, residuals, bins)
    shown = int(sum(r["count"] for r in rows))
    print(f"\n{title}: {len(ranges)} observations, {len(ranges) - shown} in no bin shown "
          f"(outside the edges or in a bin of fewer than {MIN_COUNT})\n")
    print(markdown(rows))


def main() -> None:
    """The command line (module docstring)."""
    ap = argparse.ArgumentParser(description="MRCLAM range-bearing residuals against ground "
                                 "truth, by true range")
    ap.add_argument("--mrclam", type=Path, default=Path("../shared/data/mrclam_dataset6"),
                    help="MRCLAM dataset folder")
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--bins", type=float, nargs="+", default=list(BINS),
                    help="range bin edges (the log's length unit), increasing; inf allowed")
    ap.add_argument("--per-robot", action="store_true", help="a table per robot as well")
    args = ap.parse_args()
    bins = tuple(args.bins)
    try:
        check_bins(bins)
    except ValueError as e:
        ap.error(f"--bins: {e}")
    pooled_r, pooled_e, lines = [], [], []
    for robot in args.robots:
        log = read_log(str(args.mrclam), robot=robot)
        residuals = _residuals(log)
        r, e = truth_residuals(log, residuals)
        pooled_r.append(r)
        pooled_e.append(e)
        lines.append((robot, bearing_against_yaw_rate(log, residuals)))
        if args.per_robot:
            _print_table(f"robot {robot}", r, e, bins)
    _print_table(f"robots {', '.join(map(str, args.robots))} pooled",
                 np.concatenate(pooled_r), np.concatenate(pooled_e), bins)
    print("\nbearing residual against the true yaw rate, b = tau omega + b0\n")
    print("| robot | n | tau [s] | b0 [rad] | correlation | bearing RMS | RMS about the line |")
    print("|---|---|---|---|---|---|---|")
    for robot, f in lines:
        print(f"| {robot} | {f['count']:.0f} | {f['tau']:+.4f} | {f['b0']:+.4f} | "
              f"{f['correlation']:.2f} | {f['rms']:.4f} | {f['rms_about_line']:.4f} |")


if __name__ == "__main__":
    main()
