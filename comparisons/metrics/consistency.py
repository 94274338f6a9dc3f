"""Filter consistency: NEES of the pose and NIS of the measurement updates.

NEES_k = e_k^T P_k^-1 e_k with e_k = (x, y, theta) estimated minus true robot-centre pose (heading
wrapped), unaligned: the estimator started in the ground truth's frame; NaN where the covariance
is not positive definite (e.g. all particles identical). NIS is the normalised innovation squared
of an update. The tests on these values are in :mod:`.monte_carlo`: per step, one run against
chi2(d), R independent runs' average against chi2(d R) / R. A filter's errors are correlated
from step to step, so the mean over the K steps of one run is not tested against
chi2(d K) / K; :func:`chi2_mean_bounds` is for a mean of independent values (e.g. of runs).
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
    return normalised_error_squared(err, covs)


def normalised_error_squared(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """epsilon = e^T P^-1 e for errors e (..., d) and covariances P (..., d, d); (...).

    The one definition of NEES (e a state error) and NIS (e an innovation, P its covariance S).
    Solved with the Cholesky factor, P = L L^T and epsilon = |y|^2 with L y = e, never by forming
    P^-1. NaN where e is not finite or P is not symmetric positive definite (singular,
    indefinite or non-finite): such a covariance claims a certainty no error can be measured
    against. P is symmetrised, (P + P^T) / 2, against round-off. Inputs broadcast.
    """
    e = np.asarray(errors, dtype=float)
    P = np.asarray(covs, dtype=float)
    d = e.shape[-1]
    if P.shape[-2:] != (d, d):
        raise ValueError(f"covariances must be (..., {d}, {d}) for errors (..., {d}), got {P.shape}")
    shape = np.broadcast_shapes(e.shape[:-1], P.shape[:-2])
    e = np.broadcast_to(e, (*shape, d)).reshape(-1, d)
    P = np.broadcast_to(P, (*shape, d, d)).reshape(-1, d, d)
    P = 0.5 * (P + np.swapaxes(P, -1, -2))
    out = np.full(len(e), np.nan)
    ok = np.flatnonzero(np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(P), axis=(1, 2)))
    try:
        L = np.linalg.cholesky(P[ok])
        good = ok
    except np.linalg.LinAlgError:
        # numpy refuses the whole batch when one matrix is not positive definite: find which
        good = []
        for i in ok:
            try:
                np.linalg.cholesky(P[i])
            except np.linalg.LinAlgError:
                continue
            good.append(i)
        good = np.asarray(good, dtype=int)
        L = np.linalg.cholesky(P[good]) if len(good) else np.zeros((0, d, d))
    if len(good):
        y = np.linalg.solve(L, e[good][..., None])[..., 0]
        out[good] = np.sum(y * y, axis=-1)
    return out.reshape(shape)


def chi2_mean_bounds(dof: int, count: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the mean of ``count`` independent chi-square(dof) values."""
    if count == 0:
        return (float("nan"), float("nan"))
    lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], dof * count) / count
    return float(lo), float(hi)
