"""Replay FastSLAM's landmark EKF updates through filterpy's ExtendedKalmanFilter.

Each update recorded by :class:`fastslam.estimator.FastSLAM` (``record_updates=True``)
is repeated with ``filterpy.kalman.ExtendedKalmanFilter`` (dim_x = 2: the landmark; dim_z = 2):
the same prior mean and covariance, H = dh/dlandmark and h from the shared measurement model at
the filter's state (the robot pose fixed), R = Q and a residual that wraps the bearing. The
deviations of the updated means and covariances are reported:

    absolute: max |fastslam - filterpy| over all entries of all updates
    relative: max over updates of max|fastslam - filterpy| / max|filterpy| (per array, so that a
              near-zero off-diagonal entry does not blow up the figure)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from estimators.models import measurement as mm

RELATIVE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class EkfValidation:
    """Result of a replay: number of updates compared and the largest deviations."""

    updates: int
    max_abs_mean: float
    max_rel_mean: float
    max_abs_cov: float
    max_rel_cov: float

    @property
    def max_rel(self) -> float:
        return max(self.max_rel_mean, self.max_rel_cov)

    @property
    def ok(self) -> bool:
        return self.max_rel <= RELATIVE_TOLERANCE

    def summary(self) -> str:
        return (f"landmark EKF updates compared with filterpy: {self.updates}\n"
                f"  mean:       max abs dev {self.max_abs_mean:.3e}, max rel dev "
                f"{self.max_rel_mean:.3e}\n"
                f"  covariance: max abs dev {self.max_abs_cov:.3e}, max rel dev "
                f"{self.max_rel_cov:.3e}\n"
                f"  {'OK' if self.ok else 'FAIL'} (tolerance {RELATIVE_TOLERANCE:g} relative)")


def _residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return mm.measurement_residual(a.reshape(-1), b.reshape(-1)).reshape(2, 1)


def replay_updates(updates: dict[str, np.ndarray], Q: np.ndarray, offset: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's posterior for every recorded update: means (U, 2), covs (U, 2, 2)."""
    U = len(updates["mean"])
    means = np.zeros((U, 2))
    covs = np.zeros((U, 2, 2))
    for u in range(U):
        pose = updates["pose"][u]
        ekf = ExtendedKalmanFilter(dim_x=2, dim_z=2)
        ekf.x = updates["prior_mean"][u].reshape(2, 1).copy()
        ekf.P = updates["prior_cov"][u].copy()
        ekf.R = np.asarray(Q, dtype=float).copy()
        ekf.update(updates["z"][u].reshape(2, 1),
                   HJacobian=lambda x, pose=pose: mm.jacobian_landmark(pose, x.reshape(-1), offset),
                   Hx=lambda x, pose=pose: mm.expected_measurement(
                       pose, x.reshape(-1), offset).reshape(2, 1),
                   residual=_residual)
        means[u] = ekf.x.reshape(-1)
        covs[u] = ekf.P
    return means, covs


def _deviation(ours: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    if len(ref) == 0:
        return 0.0, 0.0
    axes = tuple(range(1, ref.ndim))
    diff = np.abs(ours - ref).max(axis=axes)
    scale = np.abs(ref).max(axis=axes)
    return float(diff.max()), float((diff / np.maximum(scale, np.finfo(float).tiny)).max())


def compare_updates(updates: dict[str, np.ndarray], Q: np.ndarray, offset: float
                    ) -> EkfValidation:
    """Replay ``updates`` (from ``FastSLAM.recorded_updates``) and measure the deviations."""
    means, covs = replay_updates(updates, Q, offset)
    am, rm = _deviation(updates["mean"], means)
    ac, rc = _deviation(updates["cov"], covs)
    return EkfValidation(len(means), am, rm, ac, rc)
