"""The data of the report's step-through view: per shown step and per estimator, the online pose
(with its 2-sigma ellipse), the belief's samples and the map (landmarks with 2-sigma ellipses), all
in the ground truth's frame (the online trajectory's alignment, :mod:`comparisons.plots.aligned`).

The result is a plain JSON-ready dict, kept compact: at most ``max_frames`` evenly spaced steps,
at most ``max_particles`` samples per step, coordinates rounded to about 4 significant digits of
the scene's extent, angles to 1 mrad, NaN as null. Layout (all lists)::

    {"unit": str, "num_steps": T, "steps": [k...], "time": [s...], "observations": [n_k...],
     "truth": {"xy": [[x, y] | null per frame] | null, "landmarks": [[x, y]...]},
     "estimators": [{"name": str, "aligned": bool, "has_maps": bool, "has_samples": bool,
         "pose": [[x, y, theta, a, b, phi] per frame],        # pose + 2-sigma ellipse (a, b, phi)
         "samples": [[x0, y0, x1, y1, ...] | null per frame],  # flattened sample positions
         "landmarks": [[x, y, a, b, phi, ...] | null per frame]}]}  # flattened, 5 per landmark
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..logs.log import Log
from ..plots.aligned import align_trace, transform_poses
from ..plots.style import ellipse_axes
from ..trace import Trace

MAX_FRAMES = 300
MAX_PARTICLES = 50
ANGLE_DECIMALS = 3


def frame_steps(num_steps: int, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """The steps the view shows: all of them, or ``max_frames`` evenly spaced ones incl. the last."""
    if num_steps <= 0:
        return np.zeros(0, dtype=int)
    if num_steps <= max_frames:
        return np.arange(num_steps)
    return np.unique(np.round(np.linspace(0, num_steps - 1, max_frames)).astype(int))


def _decimals(extent: float) -> int:
    """Decimals that keep about 4 significant digits of a scene of this extent."""
    if not math.isfinite(extent) or extent <= 0:
        return 4
    return int(3 - math.floor(math.log10(extent)))


def compact(values: np.ndarray, decimals: int) -> list:
    """Nested lists of ``values`` rounded to ``decimals`` (ints when decimals <= 0), NaN -> None."""
    a = np.asarray(values, dtype=float)
    ok = np.isfinite(a)
    out = np.empty(a.shape, dtype=object)
    rounded = np.round(a[ok], decimals)
    out[ok] = rounded.astype(int) if decimals <= 0 else rounded
    return out.tolist()


def _scene_extent(log: Log, traces: Mapping[str, Trace]) -> float:
    pts = []
    if log.truth_xy is not None:
        pts.append(log.truth_xy)
    if log.landmarks is not None:
        pts.append(log.landmarks)
    for trace in traces.values():
        pts.append(np.asarray(trace.poses, dtype=float)[:, :2])
    allp = np.vstack([p.reshape(-1, 2) for p in pts]) if pts else np.zeros((0, 2))
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if len(allp) == 0:
        return float("nan")
    return float(np.max(np.ptp(allp, axis=0)))


def _with_ellipse(centres: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """(M, 5): x, y and the 2-sigma ellipse's semi-axes and angle."""
    a, b, phi = ellipse_axes(covs, 2.0)
    return np.column_stack([centres, a, b, phi])


def _round_cols(rows: np.ndarray, dec: int, angle_cols: tuple[int, ...]) -> np.ndarray:
    rows = np.array(rows, dtype=float)
    other = [i for i in range(rows.shape[-1]) if i not in angle_cols]
    rows[..., other] = np.round(rows[..., other], dec)
    rows[..., list(angle_cols)] = np.round(rows[..., list(angle_cols)], ANGLE_DECIMALS)
    return rows


def _flat(rows: np.ndarray, dec: int) -> list:
    """A flat list of already rounded values (decimals ``dec`` for ints), NaN -> None."""
    flat = rows.ravel()
    ok = np.isfinite(flat)
    out = np.empty(flat.shape, dtype=object)
    out[ok] = flat[ok]
    if dec <= 0:
        # Positions become ints; angles (rounded to mrad) stay floats where they are fractional.
        vals = flat[ok]
        out[ok] = [int(v) if v == int(v) else float(v) for v in vals]
    return out.tolist()


def step_view_data(log: Log, traces: Mapping[str, Trace], *, max_frames: int = MAX_FRAMES,
                   max_particles: int = MAX_PARTICLES) -> dict[str, Any]:
    """The step-through view's data for ``traces`` on ``log`` (layout in the module docstring).

    Maps and samples come from ``Trace.maps`` / ``Trace.samples`` (a run with record_maps=True);
    without them only poses are shown.
    """
    steps = frame_steps(log.num_steps, max_frames)
    dec = _decimals(_scene_extent(log, traces))
    t = np.asarray(log.timestamps, dtype=float)
    time = t[steps] - t[0] if len(t) else np.zeros(0)
    counts = np.diff(log.obs_start)[steps]
    truth: dict[str, Any] = {"xy": None, "landmarks": []}
    if log.truth_xy is not None:
        truth["xy"] = compact(log.truth_xy[steps], dec)
    if log.landmarks is not None:
        truth["landmarks"] = compact(log.landmarks, dec)

    estimators = []
    for name, trace in traces.items():
        view = align_trace(log, trace)
        tf = view.online_tf
        poses = transform_poses(tf, np.asarray(trace.poses, dtype=float)[steps])
        pcov = tf.apply_covariance(np.asarray(trace.pose_covs, dtype=float)[steps][:, :2, :2])
        pose_rows = _round_cols(np.column_stack([poses, *ellipse_axes(pcov, 2.0)]), dec, (2, 5))
        has_maps = trace.maps is not None and len(trace.maps) == log.num_steps
        has_samples = (trace.samples is not None and len(trace.samples) == log.num_steps
                       and any(s is not None for s in trace.samples))
        samples: list = []
        landmarks: list = []
        for k in steps:
            if has_samples and trace.samples[k] is not None and len(trace.samples[k]):
                s = np.asarray(trace.samples[k], dtype=float)
                if len(s) > max_particles:
                    s = s[np.round(np.linspace(0, len(s) - 1, max_particles)).astype(int)]
                samples.append(_flat(np.round(tf.apply(s[:, :2]), dec), dec))
            else:
                samples.append(None)
            if has_maps:
                m = trace.maps[k]
                lm = tf.apply(np.asarray(m.landmarks, dtype=float).reshape(-1, 2))
                cov = tf.apply_covariance(np.asarray(m.landmark_covs, dtype=float).reshape(-1, 2, 2))
                landmarks.append(_flat(_round_cols(_with_ellipse(lm, cov), dec, (4,)), dec))
            else:
                landmarks.append(None)
        estimators.append({
            "name": name,
            "aligned": view.aligned,
            "has_maps": has_maps,
            "has_samples": has_samples,
            "pose": [_flat(row, dec) for row in pose_rows],
            "samples": samples,
            "landmarks": landmarks,
        })
    return {
        "unit": log.length_unit,
        "num_steps": log.num_steps,
        "steps": steps.tolist(),
        "time": compact(time, 3),
        "observations": counts.tolist(),
        "truth": truth,
        "estimators": estimators,
    }
