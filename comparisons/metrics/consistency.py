"""Filter consistency: NEES of the pose and NIS of the measurement updates.

NEES_k = e_k^T P_k^-1 e_k with e_k = (x, y, theta) estimated minus true robot-centre pose (heading
wrapped), unaligned: the estimator started in the ground truth's frame. Steps whose covariance is
not positive definite (e.g. all particles identical) are left out. NIS is the estimators' own
normalised innovation squared per update. For a consistent estimator the mean NEES over K steps
lies in chi2.ppf([0.025, 0.975], 3 K) / K (and NIS likewise with 2 degrees of freedom).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from estimators.models import wrap_angle


def pose_nees(poses: np.ndarray, covs: np.ndarray, truth_xy: np.ndarray,
              truth_heading: np.ndarray) -> np.ndarray:
    """Per-step NEES (T,), NaN where the truth or a positive-definite covariance is missing."""
    err = np.concatenate([poses[:, :2] - truth_xy,
                          wrap_angle(poses[:, 2] - truth_heading)[:, None]], axis=1)
    out = np.full(len(poses), np.nan)
    ok = np.all(np.isfinite(err), axis=1)
    for k in np.flatnonzero(ok):
        try:
            L = np.linalg.cholesky(covs[k])
        except np.linalg.LinAlgError:
            continue
        y = np.linalg.solve(L, err[k])
        out[k] = float(y @ y)
    return out


def chi2_mean_bounds(dof: int, count: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the mean of ``count`` chi-square(dof) values."""
    if count == 0:
        return (float("nan"), float("nan"))
    lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], dof * count) / count
    return float(lo), float(hi)
