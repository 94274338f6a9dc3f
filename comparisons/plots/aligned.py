"""Estimates brought into the ground truth's frame, the same way the metrics do it.

For each trace, the point the ground truth measures (``log.truth_point_of``: sensor or robot
centre) of the trajectory is aligned to ``log.truth_xy`` with :func:`align_rigid` (rotation and
translation). Two alignments are kept: one from the final trajectory (``FinalEstimate.trajectory``,
used with the final map, like ``ate_rmse``) and one from the online estimates (``Trace.poses``,
used with the per-step maps of the step-through view, like ``ate_rmse_online``). Without ground
truth (or with fewer than two usable steps) the transform is the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators.models import wrap_angle

from ..logs.log import Log
from ..metrics.alignment import RigidTransform2D, align_rigid
from ..trace import Trace


@dataclass(frozen=True)
class AlignedTrace:
    """One trace drawn over the reference.

    final_tf, online_tf: the alignments of the final and the online trajectory.
    final_xy (T, 2), online_xy (T, 2): the aligned truth point of each trajectory.
    aligned: whether there was ground truth to align to (else both transforms are the identity).
    """

    final_tf: RigidTransform2D
    online_tf: RigidTransform2D
    final_xy: np.ndarray
    online_xy: np.ndarray
    aligned: bool


def has_truth_positions(log: Log) -> bool:
    """Whether the log has at least two steps with a ground-truth position."""
    if log.truth_xy is None:
        return False
    return int(np.sum(np.all(np.isfinite(log.truth_xy), axis=1))) >= 2


def alignment_to_truth(log: Log, poses: np.ndarray) -> RigidTransform2D:
    """The rigid transform of ``poses`` (T, 3) robot-centre poses onto the ground truth.

    Aligns ``log.truth_point_of(poses)`` to ``log.truth_xy`` over the steps both have; the
    identity when the log has no ground truth or too few usable steps.
    """
    poses = np.asarray(poses, dtype=float)
    if not has_truth_positions(log) or poses.ndim != 2 or len(poses) == 0:
        return RigidTransform2D.identity()
    n = min(len(poses), len(log.truth_xy))
    try:
        return align_rigid(log.truth_point_of(poses[:n]), log.truth_xy[:n])
    except ValueError:
        # Fewer than two steps where both are finite (e.g. a failed estimator's NaN path).
        return RigidTransform2D.identity()


def align_trace(log: Log, trace: Trace) -> AlignedTrace:
    """The final and online trajectories of ``trace`` in the ground truth's frame."""
    final_poses = np.asarray(trace.final.trajectory, dtype=float).reshape(-1, 3)
    online_poses = np.asarray(trace.poses, dtype=float).reshape(-1, 3)
    final_tf = alignment_to_truth(log, final_poses)
    online_tf = alignment_to_truth(log, online_poses)
    return AlignedTrace(
        final_tf=final_tf,
        online_tf=online_tf,
        final_xy=final_tf.apply(log.truth_point_of(final_poses)),
        online_xy=online_tf.apply(log.truth_point_of(online_poses)),
        aligned=has_truth_positions(log),
    )


def transform_poses(tf: RigidTransform2D, poses: np.ndarray) -> np.ndarray:
    """Robot-centre poses (..., 3) moved by ``tf``: position transformed, heading rotated."""
    poses = np.asarray(poses, dtype=float)
    xy = tf.apply(poses[..., :2])
    theta = wrap_angle(poses[..., 2] + tf.angle)
    return np.concatenate([xy, theta[..., None]], axis=-1)
