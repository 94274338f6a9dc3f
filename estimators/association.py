"""Data association rules shared by the estimators: one pure decision per observation.

Every estimator scores an observation against its candidate landmarks (innovation dz and its
covariance S, however the method builds S) and then applies the same rule:

* ``"likelihood"`` (the IKG lecture, FastSLAM): the candidate of largest Gaussian likelihood
  N(dz; 0, S); a new landmark when that likelihood is below ``min_likelihood``.
* ``"mahalanobis"``: the candidate of smallest squared Mahalanobis distance dz^T S^-1 dz; a new
  landmark when that distance is outside the chi-square gate of probability ``gate_probability``
  (2 degrees of freedom for a range-bearing observation).
"""

from __future__ import annotations

import math

import numpy as np

CRITERIA = ("likelihood", "mahalanobis")
NEW_LANDMARK = -1


def chi2_gate(probability: float, dof: int = 2) -> float:
    """The squared Mahalanobis distance that a chi-square(dof) variable stays below with the
    given probability (scipy's chi2.ppf)."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {probability}")
    from scipy.stats import chi2  # scipy.stats takes a second or more to import: only when used

    return float(chi2.ppf(probability, dof))


def choose_landmark(log_likelihood: np.ndarray, mahalanobis2: np.ndarray, criterion: str,
                    min_likelihood: float, gate: float) -> np.ndarray:
    """Which candidate each observation is associated with, or NEW_LANDMARK (-1).

    log_likelihood (..., K): log N(dz_k; 0, S_k) of each of K candidates.
    mahalanobis2 (..., K): dz_k^T S_k^-1 dz_k of each candidate.
    criterion: "likelihood" (argmax likelihood, new below ``min_likelihood``) or "mahalanobis"
        (argmin distance, new beyond ``gate``, a squared distance as from :func:`chi2_gate`).
    Leading dimensions (for example particles) are decided independently. Returns (...) ints,
    the index of the chosen candidate along the last axis, -1 where a new landmark starts
    (always when K == 0).
    """
    log_likelihood = np.asarray(log_likelihood, dtype=float)
    mahalanobis2 = np.asarray(mahalanobis2, dtype=float)
    if criterion not in CRITERIA:
        raise ValueError(f"unknown association criterion {criterion!r}; known: {CRITERIA}")
    score = log_likelihood if criterion == "likelihood" else mahalanobis2
    if score.shape[-1] == 0:
        return np.full(score.shape[:-1], NEW_LANDMARK, dtype=int)
    likelihood = criterion == "likelihood"
    K = score.shape[-1]
    flat = score.reshape(-1, K)
    # argmax / argmin stop at the first NaN, so a NaN best flags the rows that hold one; only
    # those rows are decided again with NaN (degenerate S) as impossible
    best = np.argmax(flat, axis=-1) if likelihood else np.argmin(flat, axis=-1)
    best_score = flat.ravel().take(np.arange(0, flat.size, K) + best)
    bad = np.flatnonzero(np.isnan(best_score))
    if len(bad):
        fixed = np.where(np.isnan(flat[bad]), -np.inf if likelihood else np.inf, flat[bad])
        best[bad] = np.argmax(fixed, axis=-1) if likelihood else np.argmin(fixed, axis=-1)
        best_score[bad] = fixed[np.arange(len(bad)), best[bad]]
    if likelihood:
        accept = best_score >= math.log(min_likelihood)
    else:
        accept = best_score <= gate
    best, accept = best.reshape(score.shape[:-1]), accept.reshape(score.shape[:-1])
    return np.where(accept, best, NEW_LANDMARK)
