"""Trajectory error metrics.

ATE (absolute trajectory error):  sqrt(mean_k |T(p_k) - g_k|^2), where p_k is the estimated
    position of the point the ground truth measures, g_k the ground truth and T the rigid
    alignment (:func:`align_rigid`, rotation + translation) of the p onto the g. Steps without
    ground truth are left out.
ATE unaligned: the same with T the identity (meaningful only when the run started from the log's
    known start pose, in the ground truth's frame).
RPE (relative pose error) over ``delta`` steps: sqrt(mean_k |(g_{k+d} - g_k) - R (p_{k+d} - p_k)|^2)
    -- the error of the displacement over d steps, with R the aligning rotation.
"""

from __future__ import annotations

import numpy as np

from .alignment import RigidTransform2D, align_rigid


def _rmse(err: np.ndarray) -> float:
    ok = np.all(np.isfinite(err), axis=-1)
    if not np.any(ok):
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(err[ok] ** 2, axis=-1))))


def ate(estimated: np.ndarray, truth: np.ndarray, transform: RigidTransform2D | None = None
        ) -> float:
    """ATE RMSE of positions (T, 2) against truth (T, 2); aligned unless a transform is given."""
    if transform is None:
        transform = align_rigid(estimated, truth)
    return _rmse(transform.apply(estimated) - truth)


def position_errors(estimated: np.ndarray, truth: np.ndarray,
                    transform: RigidTransform2D) -> np.ndarray:
    """Per-step position error |T(p_k) - g_k| (T,), NaN where there is no ground truth."""
    return np.linalg.norm(transform.apply(estimated) - truth, axis=-1)


def rpe(estimated: np.ndarray, truth: np.ndarray, delta: int,
        transform: RigidTransform2D | None = None) -> float:
    """RPE RMSE over ``delta`` steps of positions (T, 2) against truth (T, 2)."""
    if transform is None:
        transform = align_rigid(estimated, truth)
    if len(estimated) <= delta:
        return float("nan")
    d_est = (estimated[delta:] - estimated[:-delta]) @ transform.R.T
    d_true = truth[delta:] - truth[:-delta]
    return _rmse(d_est - d_true)
