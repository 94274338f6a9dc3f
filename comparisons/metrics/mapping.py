"""Map error: estimated landmarks matched one-to-one to the true landmarks.

The estimated map is first moved by the trajectory's rigid alignment, then matched to the true
landmarks by the Hungarian assignment (scipy's linear_sum_assignment) on Euclidean distance, with
pairs farther apart than ``gate`` forbidden. Of the estimated landmarks:
    found      matched to a true landmark
    duplicate  unmatched, but within ``gate`` of some true landmark (a second copy)
    spurious   no true landmark within ``gate``
and ``missed`` true landmarks have no match. map_rmse = sqrt(mean |T(m_i) - l_j|^2) over matches.

A failed estimate never makes the matching raise: an estimated landmark with a NaN, infinite or
overflowing distance to every true landmark (or a NaN transform, see
:meth:`RigidTransform2D.undefined`) is matched to none and counts as spurious; with no match at
all ``rmse`` is NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .alignment import RigidTransform2D


@dataclass(frozen=True)
class MapMatch:
    pairs: np.ndarray  # (K, 2) indices (estimated, true)
    spurious: int
    duplicates: int
    missed: int
    rmse: float


def match_map(estimated: np.ndarray, truth: np.ndarray, gate: float,
              transform: RigidTransform2D | None = None) -> MapMatch:
    """Match estimated landmarks (M, 2) to true landmarks (L, 2); see the module docstring."""
    est = np.asarray(estimated, dtype=float).reshape(-1, 2)
    truth = np.asarray(truth, dtype=float).reshape(-1, 2)
    if transform is not None:
        est = transform.apply(est)
    if len(est) == 0 or len(truth) == 0:
        return MapMatch(np.zeros((0, 2), dtype=int), len(est), 0, len(truth), float("nan"))
    with np.errstate(over="ignore", invalid="ignore"):
        dist = np.linalg.norm(est[:, None, :] - truth[None, :, :], axis=-1)
    allowed = np.isfinite(dist) & (dist <= gate)
    finite = np.isfinite(dist)
    # a forbidden pair costs more than any assignment of allowed pairs
    big = 1e6 * ((dist[finite].max() if finite.any() else 0.0) + gate + 1.0)
    if not np.isfinite(big):
        big = 1e6 * (min(gate, 1e300) + 1.0) * min(dist.shape)
    rows, cols = linear_sum_assignment(np.where(allowed, dist, big))
    ok = allowed[rows, cols]
    rows, cols = rows[ok], cols[ok]
    near_any = allowed.any(axis=1)
    matched = np.zeros(len(est), dtype=bool)
    matched[rows] = True
    rmse = float(np.sqrt(np.mean(dist[rows, cols] ** 2))) if len(rows) else float("nan")
    return MapMatch(np.stack([rows, cols], axis=1), int((~near_any).sum()),
                    int((near_any & ~matched).sum()), int(len(truth) - len(rows)), rmse)
