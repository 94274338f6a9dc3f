"""The one 2-D alignment of the project (Umeyama 1991): rigid, or with a scale as a diagnostic.

Every metric that compares an estimate with ground truth in a common frame uses the rigid
alignment. ``with_scale=True`` also fits a uniform scale (evo's ``--correct_scale``); the scaled
ATE it gives says how much of an error is a scale mismatch (calibration) rather than shape.

A failed estimate (NaN, infinite or astronomically large poses) never makes the alignment raise:
when fewer than two finite point pairs remain, or the sums overflow, :func:`align_rigid` returns
:meth:`RigidTransform2D.undefined` (angle, translation and scale NaN), so every metric computed
through it is NaN (null in metrics.json) and the caller records the estimator's result as it is.
The one ValueError left is the scaled alignment of source points that are all equal (finite
input with no scale to fit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RigidTransform2D:
    """p -> scale R p + t with R a rotation by ``angle`` (scale 1: a rigid transform)."""

    angle: float
    t: np.ndarray
    scale: float = 1.0

    @property
    def R(self) -> np.ndarray:
        c, s = np.cos(self.angle), np.sin(self.angle)
        return np.array([[c, -s], [s, c]])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points (..., 2)."""
        return self.scale * (np.asarray(points, dtype=float) @ self.R.T) + self.t

    def apply_covariance(self, covs: np.ndarray) -> np.ndarray:
        """Transform 2x2 covariances (..., 2, 2)."""
        R = self.R
        return self.scale**2 * (R @ np.asarray(covs, dtype=float) @ R.T)

    @classmethod
    def identity(cls) -> RigidTransform2D:
        return cls(0.0, np.zeros(2))

    @classmethod
    def undefined(cls) -> RigidTransform2D:
        """The result of an alignment that has no answer: maps every point to NaN."""
        return cls(float("nan"), np.full(2, np.nan), float("nan"))

    @property
    def is_defined(self) -> bool:
        return bool(np.isfinite(self.angle) and np.all(np.isfinite(self.t))
                    and np.isfinite(self.scale))


def align_rigid(source: np.ndarray, target: np.ndarray, with_scale: bool = False
                ) -> RigidTransform2D:
    """The rotation and translation (and with ``with_scale`` a uniform scale) that best map
    ``source`` (n, 2) onto ``target`` (n, 2) in the least-squares sense. Rows with a NaN in
    either are ignored.

    Returns :meth:`RigidTransform2D.undefined` when fewer than two valid pairs remain or the
    points are so large that the arithmetic overflows (module docstring). Raises ValueError only
    for ``with_scale`` with source points that are all equal."""
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    ok = np.all(np.isfinite(source), axis=1) & np.all(np.isfinite(target), axis=1)
    a, b = source[ok], target[ok]
    if len(a) < 2:
        return RigidTransform2D.undefined()
    with np.errstate(over="ignore", invalid="ignore"):
        ma, mb = a.mean(axis=0), b.mean(axis=0)
        cov = (b - mb).T @ (a - ma)
    if not np.all(np.isfinite(cov)):  # overflow: points near the largest double
        return RigidTransform2D.undefined()
    U, sv, Vt = np.linalg.svd(cov)
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    angle = float(np.arctan2(R[1, 0], R[0, 0]))
    scale = 1.0
    if with_scale:
        with np.errstate(over="ignore"):
            spread = float(np.sum((a - ma) ** 2))
        if not np.isfinite(spread):
            return RigidTransform2D.undefined()
        if spread == 0.0:
            raise ValueError("a scaled alignment needs source points that are not all equal")
        scale = float(np.sum(sv * np.diag(D)) / spread)
    t = mb - scale * (R @ ma)
    if not (np.isfinite(scale) and np.all(np.isfinite(t))):
        return RigidTransform2D.undefined()
    return RigidTransform2D(angle, t, scale)
