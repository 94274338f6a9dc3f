"""Filter consistency by the NEES and NIS chi-square tests, over Monte Carlo runs or one run.

Bar-Shalom, Li, Kirubarajan (2001), "Estimation with Applications to Tracking and Navigation",
sec. 5.4; Bailey, Nieto, Guivant, Stevens, Nebot (2006), "Consistency of the EKF-SLAM algorithm".

One definition of the normalised squared error of a d-vector e with covariance P (d, d)
(``normalised_error_squared`` in consistency.py)::

    epsilon = e^T P^-1 e

computed by solving with the Cholesky factor (P = L L^T, epsilon = |y|^2 with L y = e), never
by forming P^-1. A P that is not symmetric positive definite (singular, indefinite or
non-finite) has no such value: epsilon is NaN, and a NaN of a scored step counts as outside the
bounds (a filter that claims certainty it does not have fails the test). The NEES is epsilon of
the pose error e = x_hat - x (x, y, theta; the heading difference wrapped to [-pi, pi)) with the
filter's pose covariance; the NIS is epsilon of an innovation nu = z - z_hat (range, bearing;
bearing wrapped) with its covariance S, 2 degrees of freedom per observation.

For a consistent filter epsilon_k ~ chi2(d) at every step k. The tests:

* Monte Carlo (R independent runs): the per-step average over runs
  eps_bar_k = 1/R sum_r epsilon_rk ~ chi2(d R) / R, so eps_bar_k lies in the two-sided bounds
  [chi2.ppf(0.025, d R), chi2.ppf(0.975, d R)] / R at 95 % of the steps.
* One run: epsilon_k lies in [chi2.ppf(0.025, d), chi2.ppf(0.975, d)] at 95 % of the steps
  (the Monte Carlo test with R = 1).

A filter's errors are correlated from step to step, so neither test averages over steps: bounds
such as chi2(d T) / T for the time average of one run assume independent steps and are too
narrow. The share of steps inside is the figure to compare with the probability (0.95).

Entries that are not scored (e.g. steps without ground truth) are left out: a step's average
is over its scored runs (R_k of them, with bounds chi2(d R_k) / R_k), and steps with no scored
run are left out of the share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from estimators.models import circular_mean, wrap_angle

from .consistency import chi2_mean_bounds, normalised_error_squared

NIS_DOF = 2  # a range-bearing observation


def pose_error(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """e = x_hat - x for poses (..., 3) = (x, y, theta), the heading difference wrapped; (..., 3)."""
    poses = np.asarray(poses, dtype=float)
    truth = np.asarray(truth, dtype=float)
    e = poses - truth
    e[..., 2] = wrap_angle(e[..., 2])
    return e


@dataclass(frozen=True)
class ConsistencyTest:
    """A chi-square consistency test, per step (module docstring).

    statistic (T,): the average of epsilon over the scored runs at each step (one run: epsilon).
    lower, upper (T,): the two-sided bounds chi2.ppf((1 -+ probability) / 2, d R_k) / R_k.
    runs (T,): R_k, the runs scored at each step (0: step left out).
    dof (T,): d, the degrees of freedom of one run's epsilon at each step.
    inside (T,): statistic within [lower, upper] (False where NaN or not scored).
    share_inside: the share of the scored steps inside (NaN when no step is scored); about
        ``probability`` for a consistent filter.
    """

    statistic: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    runs: np.ndarray
    dof: np.ndarray
    inside: np.ndarray
    share_inside: float
    probability: float

    @property
    def scored_steps(self) -> int:
        return int(np.sum(self.runs > 0))


def monte_carlo_consistency(values: np.ndarray, dof: int | np.ndarray, probability: float = 0.95,
                            scored: np.ndarray | None = None) -> ConsistencyTest:
    """The Monte Carlo chi-square test of epsilon values (R, T) of R runs over T steps.

    values (R, T): epsilon_rk (NEES or NIS), NaN where the filter gave no valid covariance.
    dof: degrees of freedom d of one epsilon, an int or (T,) per step (e.g. 2 n_k for the NIS
        summed over a step's n_k observations).
    scored (R, T) bool: which entries take part (default: all). A scored NaN makes its step's
        average NaN, counted as outside.
    One run is R = 1 (see :func:`single_run_consistency`).
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    values = np.asarray(values, dtype=float)
    if values.ndim != 2:
        raise ValueError(f"values must be (runs, steps), got shape {values.shape}")
    R, T = values.shape
    scored = np.ones((R, T), dtype=bool) if scored is None else np.asarray(scored, dtype=bool)
    if scored.shape != (R, T):
        raise ValueError(f"scored must be {(R, T)}, got {scored.shape}")
    dof = np.broadcast_to(np.asarray(dof, dtype=int), (T,))
    if np.any(dof < 1):
        raise ValueError("degrees of freedom must be >= 1")
    runs = scored.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        statistic = np.where(scored, values, 0.0).sum(axis=0) / runs
    statistic[runs == 0] = np.nan
    lower = np.full(T, np.nan)
    upper = np.full(T, np.nan)
    pairs = np.stack([dof, runs], axis=1)
    for d, r in np.unique(pairs[runs > 0], axis=0):
        at = (dof == d) & (runs == r)
        lower[at], upper[at] = chi2_mean_bounds(int(d), int(r), probability)
    inside = (runs > 0) & (statistic >= lower) & (statistic <= upper)
    n = int(np.sum(runs > 0))
    share = float(inside.sum() / n) if n else float("nan")
    return ConsistencyTest(statistic=statistic, lower=lower, upper=upper, runs=runs, dof=dof.copy(),
                           inside=inside, share_inside=share, probability=probability)


def single_run_consistency(values: np.ndarray, dof: int | np.ndarray, probability: float = 0.95,
                           scored: np.ndarray | None = None) -> ConsistencyTest:
    """The per-step chi2(d) band for one run's epsilon values (T,): the share of steps inside."""
    values = np.asarray(values, dtype=float)
    return monte_carlo_consistency(values[None, :], dof, probability,
                                   None if scored is None else np.asarray(scored)[None, :])


def nees_consistency(errors: np.ndarray, covs: np.ndarray, probability: float = 0.95,
                     scored: np.ndarray | None = None) -> ConsistencyTest:
    """The NEES test of errors (R, T, d) with covariances (R, T, d, d); d degrees of freedom.

    errors: e = x_hat - x, angles already wrapped (see :func:`pose_error`). One run: R = 1.
    scored (R, T): which entries take part (default: all; a non-finite error then counts as
    outside). :func:`pose_nees_consistency` scores only the steps with ground truth.
    """
    errors = np.asarray(errors, dtype=float)
    if errors.ndim != 3:
        raise ValueError(f"errors must be (runs, steps, d), got shape {errors.shape}")
    return monte_carlo_consistency(normalised_error_squared(errors, covs), errors.shape[-1],
                                   probability, scored)


def pose_nees_consistency(poses: np.ndarray, covs: np.ndarray, truth: np.ndarray,
                          probability: float = 0.95) -> ConsistencyTest:
    """The pose NEES test (3 degrees of freedom) of R runs.

    poses (R, T, 3): estimated robot-centre poses (x, y, theta) of each run.
    covs (R, T, 3, 3): their covariances.
    truth (T, 3) or (R, T, 3): true poses; steps where the truth is not finite are not scored.
    A non-finite estimate or a covariance that is not positive definite where the truth exists
    counts as outside.
    """
    poses = np.asarray(poses, dtype=float)
    truth = np.broadcast_to(np.asarray(truth, dtype=float), poses.shape)
    scored = np.all(np.isfinite(truth), axis=-1)
    return nees_consistency(pose_error(poses, truth), covs, probability, scored)


def nis_consistency(nis: np.ndarray, probability: float = 0.95,
                    scored: np.ndarray | None = None) -> ConsistencyTest:
    """The NIS test (2 degrees of freedom per observation) of values (R, N) or one run's (N,).

    nis: nu^T S^-1 nu of each of N observations (the same observations in every run, e.g. one
    log and R seeds), NaN where S was not positive definite (counted as outside).
    """
    nis = np.asarray(nis, dtype=float)
    if nis.ndim == 1:
        return single_run_consistency(nis, NIS_DOF, probability, scored)
    return monte_carlo_consistency(nis, NIS_DOF, probability, scored)


def step_nis(nis: np.ndarray, obs_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-step NIS sums and their degrees of freedom from per-observation NIS.

    nis (..., N): NIS of each observation; obs_start (T + 1,): each step's slice (the log's).
    Returns (sum (..., T), dof (T,) = 2 n_k). Steps without observations have dof 0: leave them
    out (``scored``) before a test.
    """
    nis = np.asarray(nis, dtype=float)
    obs_start = np.asarray(obs_start, dtype=int)
    counts = np.diff(obs_start)
    step = np.repeat(np.arange(len(counts)), counts)
    sums = np.zeros((*nis.shape[:-1], len(counts)))
    np.add.at(sums, (..., step), nis)
    return sums, NIS_DOF * counts


def particle_pose_moments(poses: np.ndarray, log_weights: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean and covariance of particle poses.

    poses (..., P, 3): the P particles' poses (x, y, theta).
    log_weights (..., P): unnormalised log weights log w_i (any offset; -inf for weight 0).
    Returns mean (..., 3) and covariance (..., 3, 3) with normalised weights
    w_i = exp(log w_i - logsumexp(log w)):

        mu_xy = sum_i w_i (x_i, y_i),  mu_theta = atan2(sum_i w_i sin theta_i, sum_i w_i cos theta_i)
        Sigma = sum_i w_i d_i d_i^T,   d_i = (x_i - mu_x, y_i - mu_y, wrap(theta_i - mu_theta))

    (the particle set's own moments, without a small-sample correction). Identical particles
    give a singular covariance (NEES NaN: outside); a set whose weights are all zero, NaN.
    """
    poses = np.asarray(poses, dtype=float)
    log_w = np.asarray(log_weights, dtype=float)
    if poses.shape[-1] != 3 or log_w.shape != poses.shape[:-1]:
        raise ValueError(f"poses must be (..., P, 3) and log_weights (..., P), got {poses.shape} "
                         f"and {log_w.shape}")
    w = np.exp(log_w - logsumexp(log_w, axis=-1, keepdims=True))
    mean = np.empty((*poses.shape[:-2], 3))
    mean[..., :2] = np.einsum("...p,...pj->...j", w, poses[..., :2])
    mean[..., 2] = circular_mean(poses[..., 2], w, axis=-1)
    dev = poses - mean[..., None, :]
    dev[..., 2] = wrap_angle(dev[..., 2])
    cov = np.einsum("...p,...pi,...pj->...ij", w, dev, dev)
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))
