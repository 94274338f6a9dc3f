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
    map_gospa, map_gospa_localisation, map_gospa_missed, map_gospa_false
                        GOSPA of the final map (metrics/gospa.py; order p = 2, alpha = 2, cut-off
                        c = the map gate, after the same alignment): map_gospa in the length
                        unit, its localisation part as (sum of d^2 over the assigned pairs)^(1/2)
                        in the length unit, so that map_gospa^2 = map_gospa_localisation^2
                        + c^2 / 2 (map_gospa_missed + map_gospa_false)
    association_accuracy, false_new, wrong_merges, clutter_merged, clutter_landmarks
                        see metrics/association.py (null without ground-truth associations)
    revised_associations, merged_landmarks   a smoother's revisions of its own decisions
                        (observations moved to another landmark, landmarks merged); null for an
                        estimator that does not revise
    loop_closures       the GTSAM smoother's loop closures by map matching (``loop_closure``;
                        their merges count in merged_landmarks); null for any other estimator
    hypothesis          the association hypothesis the multi-hypothesis smoother kept (0: its
                        own settings, h: the h-th of ``hypotheses``); null for any other
    born_landmarks, split_landmarks, removed_landmarks   the GTSAM smoother's map search
                        (``map_search``): the moves it kept (a birth from dropped observations,
                        a split in two, a removal); null without the search
    calibration_<p>, calibration_<p>_sigma, calibration_<p>_nominal, calibration_<p>_true
                        per calibration parameter p an estimator estimates (``calibrate``):
                        its estimate, marginal sigma and nominal value, and the true value
                        where the log knows it (a simulated log: the injected value, or the
                        nominal one where none is injected; null on a real log); absent for an
                        estimator that estimates none
    nees_mean, nees_share_in_band   the pose NEES of the online estimates per step (3 degrees
                        of freedom; robot centre, unaligned: runs start in the truth's frame) and
                        the share of the steps with a true pose whose NEES lies in the per-step
                        two-sided 95 % band [chi2.ppf(0.025, 3), chi2.ppf(0.975, 3)]
                        (metrics/monte_carlo.py: the test of one run; a step with a covariance that
                        is not positive definite counts as outside); nees_mean is the mean of the
                        finite per-step values, descriptive only (no bound: the steps are not
                        independent). Null without true poses and headings.
    nis_mean, nis_share_in_band   the NIS summed over each step's updates (2 degrees of freedom
                        per update) and the share of the steps with updates inside the per-step
                        band of chi2(2 n_k); nis_mean is the mean per update. The innovation
                        covariance includes the pose uncertainty (S = H P H^T + Q over pose and
                        landmark); null for an estimator whose NIS is conditional on a sampled
                        pose (FastSLAM's per-particle NIS: registry ``nis_includes_pose``).
    The per-step series behind these are :func:`nees_series` and :func:`nis_series`.
    runtime_s, ms_per_step   wall time of the step loop (predict + correct + estimate)
    finish_s            time of ``finish`` (e.g. the final batch solve)
    status              "ok" or the estimator's failure description
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from comparisons.logs.log import Log, true_centre_poses
from comparisons.trace import Trace

from .alignment import RigidTransform2D, align_rigid
from .association import association_scores
from .consistency import normalised_error_squared
from .gospa import map_gospa
from .mapping import match_map
from .monte_carlo import (
    NIS_DOF,
    ConsistencyTest,
    monte_carlo_consistency,
    pose_error,
    single_run_consistency,
)
from .trajectory import ate, rpe

RPE_STEPS = 10
# Counts an estimator reports in FinalEstimate.info, copied into the metrics (null elsewhere):
# the observations whose association a smoother revised, the landmarks it merged, its loop
# closures, the association hypothesis a multi-hypothesis smoother kept, and the moves its map
# search kept (births, splits, removals).
ESTIMATOR_COUNTS = ("revised_associations", "merged_landmarks", "loop_closures", "hypothesis",
                    "born_landmarks", "split_landmarks", "removed_landmarks")
MAP_GATE_SIGMAS = 1.5  # map gate = 1.5 range sigmas: 300 mm for the Lego robot's 200 mm


CALIBRATION_PREFIX = "calibration_"


def calibration_metrics(report: dict[str, dict[str, float]] | None,
                        log_info: dict[str, Any]) -> dict[str, float | None]:
    """The flat calibration keys (module docstring) of an estimator's calibration report
    {p: {"estimate", "sigma", "nominal"}}, with the true values of ``log_info``'s
    ``calibration_truth``; {} without a report. Flat numbers, so that runs over seeds average
    them with intervals like every other metric."""
    if not report:
        return {}
    truth = log_info.get("calibration_truth") or {}
    out: dict[str, float | None] = {}
    for name, r in report.items():
        key = CALIBRATION_PREFIX + name
        out[key] = _finite(r.get("estimate"))
        out[key + "_sigma"] = _finite(r.get("sigma"))
        out[key + "_nominal"] = _finite(r.get("nominal"))
        out[key + "_true"] = _finite(truth.get(name))
    return out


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


def has_true_poses(log: Log) -> bool:
    """Whether the log has true robot-centre poses (positions and headings) for the NEES."""
    return log.truth_xy is not None and log.has_truth_heading


def nees_series(log: Log, poses: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-step pose NEES (T,) of robot-centre poses (T, 3) with covariances (T, 3, 3), and
    which steps are scored (T,) bool: those with a finite true pose. NaN where the covariance is
    not positive definite or the estimate not finite (outside any band)."""
    truth = true_centre_poses(log)
    scored = np.all(np.isfinite(truth), axis=1)
    return normalised_error_squared(pose_error(poses, truth), covs), scored


def nis_series(log: Log, nis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-step NIS sums (T,) over each step's updates (observations with a finite NIS, N,) and
    their degrees of freedom (T,) = 2 n_k; steps without an update have dof 0 (not scored)."""
    nis = np.asarray(nis, dtype=float)
    ok = np.isfinite(nis)
    step = log.obs_step
    T = log.num_steps
    sums = np.bincount(step[ok], weights=nis[ok], minlength=T).astype(float)
    dof = NIS_DOF * np.bincount(step[ok], minlength=T)
    return sums, dof


def nees_test(log: Log, trace: Trace) -> ConsistencyTest | None:
    """The per-step chi2(3) test of a trace's online poses (None without true poses)."""
    if not has_true_poses(log):
        return None
    nees, scored = nees_series(log, trace.poses, trace.pose_covs)
    return single_run_consistency(nees, 3, scored=scored)


def nis_test(log: Log, trace: Trace) -> ConsistencyTest | None:
    """The per-step chi2(2 n_k) test of a trace's NIS (None without any update)."""
    sums, dof = nis_series(log, trace.nis)
    scored = dof > 0
    if not scored.any():
        return None
    return single_run_consistency(sums, np.maximum(dof, 1), scored=scored)


def monte_carlo_nees(logs: list[Log], traces: list[Trace], probability: float = 0.95
                     ) -> ConsistencyTest:
    """The Monte Carlo NEES test of R runs (metrics/monte_carlo.py): run r is ``traces[r]`` on
    ``logs[r]`` (independent logs, e.g. scenario seeds, with the same number of steps T). Per
    step the NEES averaged over the runs with a true pose, against the two-sided bounds of
    chi2(3 R_k) / R_k."""
    if len(logs) != len(traces) or not logs:
        raise ValueError("give one trace per log, at least one")
    T = logs[0].num_steps
    if any(lg.num_steps != T for lg in logs):
        raise ValueError("the Monte Carlo runs must have the same number of steps")
    values = np.full((len(logs), T), np.nan)
    scored = np.zeros((len(logs), T), dtype=bool)
    for r, (lg, tr) in enumerate(zip(logs, traces, strict=True)):
        if has_true_poses(lg):
            values[r], scored[r] = nees_series(lg, tr.poses, tr.pose_covs)
    return monte_carlo_consistency(values, 3, probability, scored)


def monte_carlo_nis(logs: list[Log], traces: list[Trace], probability: float = 0.95
                    ) -> ConsistencyTest:
    """The Monte Carlo NIS test of R runs on independent logs of T steps each. The runs update
    different numbers n_rk of landmarks per step, so the test is on the sum over the runs:
    sum_r NIS_rk ~ chi2(sum_r 2 n_rk), the same test as the average against
    chi2(d R) / R when every run has d degrees of freedom. ``statistic`` and the bounds are
    those of the sum (divide by R for the average); ``runs`` is 1 where any run updated."""
    if len(logs) != len(traces) or not logs:
        raise ValueError("give one trace per log, at least one")
    T = logs[0].num_steps
    if any(lg.num_steps != T for lg in logs):
        raise ValueError("the Monte Carlo runs must have the same number of steps")
    total, dof = np.zeros(T), np.zeros(T, dtype=int)
    for lg, tr in zip(logs, traces, strict=True):
        sums, d = nis_series(lg, tr.nis)
        total += sums
        dof += d
    return single_run_consistency(total, np.maximum(dof, 1), probability, scored=dof > 0)


def evaluate(log: Log, trace: Trace, gate: float | None = None, *,
             nis_includes_pose: bool = True) -> dict[str, Any]:
    """The metrics of one run (see the module docstring).

    nis_includes_pose: whether the estimator's NIS has the pose uncertainty in S (else the NIS
    keys are null: a per-particle NIS measures another quantity).
    """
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
        g = map_gospa(final.landmarks, log.landmarks, c=gate, p=2.0, alpha=2.0,
                      transform=tf_final)
        out.update(map_gospa=_finite(g.total), map_gospa_localisation=_finite(g.localisation**0.5),
                   map_gospa_missed=g.missed, map_gospa_false=g.false)
    else:
        out.update(spurious=None, duplicates=None, missed=None, map_rmse=None, map_gospa=None,
                   map_gospa_localisation=None, map_gospa_missed=None, map_gospa_false=None)

    if log.truth_ids is not None:
        out.update(association_scores(final.associations, log.truth_ids, final.landmark_ids))
    else:
        out.update(association_accuracy=None, false_new=None, wrong_merges=None,
                   clutter_merged=None, clutter_landmarks=None)

    out["nees_mean"], out["nees_share_in_band"] = None, None
    nees = nees_test(log, trace)
    if nees is not None and nees.scored_steps:
        values = nees.statistic[np.isfinite(nees.statistic)]
        out["nees_mean"] = float(values.mean()) if len(values) else None
        out["nees_share_in_band"] = _finite(nees.share_inside)
    out["nis_mean"], out["nis_share_in_band"] = None, None
    nis = trace.nis[np.isfinite(trace.nis)]
    if nis_includes_pose and len(nis):
        out["nis_mean"] = float(nis.mean())
        test = nis_test(log, trace)
        out["nis_share_in_band"] = None if test is None else _finite(test.share_inside)

    # What an estimator reports of its own decisions (a smoother's revisions), where it has any.
    for key in ESTIMATOR_COUNTS:
        value = final.info.get(key)
        out[key] = None if value is None else int(value)

    out.update(calibration_metrics(final.info.get("calibration"), log.info))

    out.update(trace.timings)
    return out
