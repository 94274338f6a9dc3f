"""All metrics of one run: one estimator's Trace on one Log -> the metrics.json entry.

Keys (null where not defined; lengths in the log's unit):
    ate_rmse            ATE of the final trajectory (smoothed / best particle / filtered), aligned
    ate_rmse_online     ATE of the online estimates (what the estimator knew at each step), aligned
    ate_rmse_unaligned  ATE of the final trajectory without alignment (runs start at the log's
                        known start pose, in the ground truth's frame; null without one)
    ate_rmse_scaled, ate_scale   ATE of the final trajectory after an alignment that also fits a
                        uniform scale, and that scale: a diagnostic of scale (calibration)
                        mismatch; every other metric uses the rigid alignment
    rpe_rmse            RPE over RPE_STEPS steps of the final trajectory
    landmarks           landmarks in the final map
    spurious, duplicates, missed, map_rmse   see metrics/mapping.py (after the final alignment)
    association_accuracy, false_new, wrong_merges, clutter_merged, clutter_landmarks
                        see metrics/association.py (null without ground-truth associations)
    nees_mean (+ nees_bounds), nis_mean (+ nis_bounds)   see metrics/consistency.py
    runtime_s, ms_per_step   wall time of the step loop (predict + correct + estimate)
    finish_s            time of ``finish`` (e.g. the final batch solve)
    status              "ok" or the estimator's failure description
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from comparisons.logs.log import Log
from comparisons.trace import Trace

from .alignment import RigidTransform2D, align_rigid
from .association import association_scores
from .consistency import chi2_mean_bounds, pose_nees
from .mapping import match_map
from .trajectory import ate, rpe

RPE_STEPS = 10
MAP_GATE_SIGMAS = 1.5  # map gate = 1.5 range sigmas: 300 mm for the Lego robot's 200 mm


def map_gate(log: Log) -> float:
    """Distance within which an estimated landmark counts as a true landmark's estimate."""
    return MAP_GATE_SIGMAS * log.sensor.sigma_range


def trajectory_alignment(log: Log, poses: np.ndarray) -> RigidTransform2D | None:
    """The rigid alignment of a trajectory's truth points onto the ground truth (None without)."""
    if log.truth_xy is None or np.sum(np.all(np.isfinite(log.truth_xy), axis=1)) < 2:
        return None
    return align_rigid(log.truth_point_of(poses), log.truth_xy)


def _finite(x: float | None) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return float(x)


def evaluate(log: Log, trace: Trace, gate: float | None = None) -> dict[str, Any]:
    """The metrics of one run (see the module docstring)."""
    final = trace.final
    gate = map_gate(log) if gate is None else gate
    out: dict[str, Any] = {"status": final.status}

    tf_final = trajectory_alignment(log, final.trajectory)
    tf_online = trajectory_alignment(log, trace.poses)
    if tf_final is not None and tf_online is not None:
        pts_final = log.truth_point_of(final.trajectory)
        out["ate_rmse"] = _finite(ate(pts_final, log.truth_xy, tf_final))
        out["ate_rmse_online"] = _finite(ate(log.truth_point_of(trace.poses), log.truth_xy,
                                             tf_online))
        unaligned = None
        if log.start_pose is not None:
            unaligned = ate(pts_final, log.truth_xy, RigidTransform2D.identity())
        out["ate_rmse_unaligned"] = _finite(unaligned)
        out["ate_rmse_scaled"], out["ate_scale"] = None, None
        try:
            tf_scaled = align_rigid(pts_final, log.truth_xy, with_scale=True)
        except ValueError:  # e.g. a trajectory that never moved: no scale to fit
            pass
        else:
            out["ate_rmse_scaled"] = _finite(ate(pts_final, log.truth_xy, tf_scaled))
            out["ate_scale"] = _finite(tf_scaled.scale)
        out["rpe_rmse"] = _finite(rpe(pts_final, log.truth_xy, RPE_STEPS, tf_final))
    else:
        out.update(ate_rmse=None, ate_rmse_online=None, ate_rmse_unaligned=None,
                   ate_rmse_scaled=None, ate_scale=None, rpe_rmse=None)

    out["landmarks"] = len(final.landmarks)
    if log.landmarks is not None and tf_final is not None:
        m = match_map(final.landmarks, log.landmarks, gate, tf_final)
        out.update(spurious=m.spurious, duplicates=m.duplicates, missed=m.missed,
                   map_rmse=_finite(m.rmse))
    else:
        out.update(spurious=None, duplicates=None, missed=None, map_rmse=None)

    if log.truth_ids is not None:
        out.update(association_scores(final.associations, log.truth_ids, final.landmark_ids))
    else:
        out.update(association_accuracy=None, false_new=None, wrong_merges=None,
                   clutter_merged=None, clutter_landmarks=None)

    out["nees_mean"], out["nees_bounds"] = None, None
    if log.has_truth_heading and log.truth_point == "centre" and log.truth_xy is not None:
        nees = pose_nees(trace.poses, trace.pose_covs, log.truth_xy, log.truth_heading)
        ok = np.isfinite(nees)
        if ok.any():
            out["nees_mean"] = float(nees[ok].mean())
            out["nees_bounds"] = list(chi2_mean_bounds(3, int(ok.sum())))
    nis = trace.nis[np.isfinite(trace.nis)]
    out["nis_mean"] = float(nis.mean()) if len(nis) else None
    out["nis_bounds"] = list(chi2_mean_bounds(2, len(nis))) if len(nis) else None

    out["runtime_s"] = trace.runtime_s
    out["ms_per_step"] = trace.ms_per_step
    out["finish_s"] = trace.finish_seconds
    return out
