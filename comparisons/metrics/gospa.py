"""GOSPA: the generalized optimal sub-pattern assignment metric between two landmark maps.

Rahmathullah, Garcia-Fernandez, Svensson (2017), "Generalized optimal sub-pattern assignment
metric", FUSION 2017. For an estimated map X = {x_1 .. x_M} and the true map Y = {y_1 .. y_N}
(points in the plane), a cut-off c > 0, an order p >= 1 and alpha = 2, with
d^(c)(x, y) = min(|x - y|, c)::

    d_p^(c,2)(X, Y) = ( min over assignments gamma  sum_{(i, j) in gamma} d(x_i, y_j)^p
                        + c^p / 2 * (|X| - |gamma| + |Y| - |gamma|) )^(1/p)

where gamma is a set of one-to-one pairs (i, j) with |x_i - y_j| < c. Equivalently (Prop. 1 of
the paper) the minimum over complete assignments of the smaller set on the cost min(d, c)^p plus
c^p / 2 per cardinality mismatch: a pair at distance >= c costs c^p, the same as leaving both
unassigned, so it counts as one missed and one false landmark. The minimum therefore splits into

    localisation  sum of d(x_i, y_j)^p over the pairs with d < c
    missed        number of true landmarks without such a pair
    false         number of estimated landmarks without such a pair

and d_p^(c,2) = (localisation + c^p / 2 * (missed + false))^(1/p).

The optimal assignment is scipy's linear_sum_assignment on the (M, N) cost min(d, c)^p.

Non-finite estimated landmarks (an estimator's NaN or inf row) are at infinite distance from
every true landmark: they are false landmarks (and counted apart in ``non_finite``). The true
map is ground truth: a non-finite true landmark is bad input and raises ValueError.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .alignment import RigidTransform2D


@dataclass(frozen=True)
class MapGospa:
    """GOSPA between an estimated and a true map and its decomposition (module docstring).

    total: d_p^(c,2) in the map's length unit.
    localisation: sum of d^p over the assigned pairs (length unit^p).
    missed: true landmarks left unassigned; false: estimated landmarks left unassigned
        (including the ``non_finite`` ones).
    pairs (K, 2): the assigned pairs as indices (estimated, true), all at distance < c.
    c, p: the cut-off and order the figures were computed with.
    """

    total: float
    localisation: float
    missed: int
    false: int
    pairs: np.ndarray
    non_finite: int
    c: float
    p: float


def map_gospa(estimated: np.ndarray, truth: np.ndarray, c: float, p: float = 2.0,
              alpha: float = 2.0, transform: RigidTransform2D | None = None) -> MapGospa:
    """GOSPA d_p^(c,2) between estimated landmarks (M, 2) and true landmarks (N, 2).

    estimated (M, 2): estimated landmark positions (M may be 0; non-finite rows count as false).
    truth (N, 2): true landmark positions (N may be 0; must be finite).
    c: cut-off distance (> 0, length unit): the largest localisation error a pair may have, and
        2^(1/p) times the cost of one missed or false landmark.
    p: order (>= 1); alpha: must be 2, the only value for which the metric splits into
        localisation, missed and false parts.
    transform: applied to the estimated map first (e.g. the trajectory's rigid alignment).
    """
    if not (math.isfinite(c) and c > 0):
        raise ValueError(f"GOSPA cut-off c must be a finite number > 0, got {c}")
    if not (math.isfinite(p) and p >= 1):
        raise ValueError(f"GOSPA order p must be a finite number >= 1, got {p}")
    if alpha != 2:
        raise ValueError(f"GOSPA alpha must be 2 (the decomposition into localisation, missed and "
                         f"false exists only then), got {alpha}")
    est = np.asarray(estimated, dtype=float).reshape(-1, 2)
    true = np.asarray(truth, dtype=float).reshape(-1, 2)
    if not np.all(np.isfinite(true)):
        raise ValueError("GOSPA: the true landmarks must be finite")
    if transform is not None:
        est = transform.apply(est)
    finite = np.all(np.isfinite(est), axis=1)
    non_finite = int((~finite).sum())
    est_index = np.flatnonzero(finite)
    est = est[finite]
    pairs = np.zeros((0, 2), dtype=int)
    loc = 0.0
    if len(est) and len(true):
        dist = np.linalg.norm(est[:, None, :] - true[None, :, :], axis=-1)
        cost = np.minimum(dist, c) ** p
        rows, cols = linear_sum_assignment(cost)
        keep = dist[rows, cols] < c
        rows, cols = rows[keep], cols[keep]
        loc = float(np.sum(dist[rows, cols] ** p))
        pairs = np.stack([est_index[rows], cols], axis=1)
    K = len(pairs)
    missed = len(true) - K
    false = len(est) - K + non_finite
    total = (loc + c**p / 2.0 * (missed + false)) ** (1.0 / p)
    return MapGospa(total=float(total), localisation=loc, missed=int(missed), false=int(false),
                    pairs=pairs, non_finite=non_finite, c=float(c), p=float(p))
