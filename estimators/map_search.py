"""The moves of the smoother's map search (``map_search = true``; ``estimators/gtsam_smoother.py``,
"Map search"): which landmark to remove, which to split in two, which new landmark to start.
Pure geometry on the observations' points in the world (each observation's h^-1 from its step's
smoothed pose); the smoother re-associates, re-optimises and scores each move with the penalised
objective (``estimators/map_objective.py``), and keeps the best one that lowers it.

* removal: a landmark with another within ``radius`` (:func:`removal_candidates`, the nearest
  first); its observations go to the landmarks left, or are dropped. Two estimates of one
  landmark (duplicates) are near each other; an isolated landmark has nowhere to send them.
* split (:func:`split_in_two`): a landmark's observation points in two groups, by two-means
  started across the points' principal axis; both groups of at least ``min_size``. One estimate
  holding two landmarks that stand close together (a cluster's members merged) has points
  spread along the line between them; :func:`split_gain` ranks the splits.
* birth (:func:`densest_cluster`): the largest group of dropped observations within ``radius``
  of one of them, at most one per step (one landmark is seen once per step), of at least
  ``min_size``: a landmark the map lacks leaves its observations without a factor.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def removal_candidates(positions: np.ndarray, radius: float) -> np.ndarray:
    """Indices (k,) of the landmarks at ``positions`` (L, 2) with another within ``radius``,
    the nearest pairs' first (by the distance to the nearest other)."""
    if len(positions) < 2:
        return np.zeros(0, dtype=int)
    dist = cKDTree(positions).query(positions, k=2)[0][:, 1]
    near = np.flatnonzero(dist <= radius)
    return near[np.argsort(dist[near], kind="stable")]


def split_gain(points: np.ndarray, label: np.ndarray) -> float:
    """How much a split ``label`` (n,) explains of ``points`` (n, 2): the sum of squared
    distances to one mean less those to the two groups' means (the splits a round scores are
    those of largest gain)."""
    one = float(np.sum((points - points.mean(axis=0)) ** 2))
    two = sum(float(np.sum((points[g] - points[g].mean(axis=0)) ** 2)) for g in (label, ~label))
    return one - two


def split_in_two(points: np.ndarray, min_size: int, iterations: int = 20) -> np.ndarray | None:
    """Booleans (n,) for ``points`` (n, 2): True for the group that becomes a new landmark,
    from two-means started on the sign of the projection on the principal axis; None when a
    group would hold fewer than ``min_size`` points."""
    if len(points) < 2 * min_size:
        return None
    centre = points.mean(axis=0)
    axis = np.linalg.svd(points - centre, full_matrices=False)[2][0]
    label = (points - centre) @ axis > 0
    for _ in range(iterations):
        if label.all() or not label.any():
            return None
        a, b = points[~label].mean(axis=0), points[label].mean(axis=0)
        new = np.linalg.norm(points - b, axis=1) < np.linalg.norm(points - a, axis=1)
        if np.array_equal(new, label):
            break
        label = new
    if min(int(label.sum()), int((~label).sum())) < min_size:
        return None
    return label


def densest_cluster(points: np.ndarray, steps: np.ndarray, radius: float,
                    min_size: int) -> np.ndarray:
    """Indices into ``points`` (n, 2) (with their steps (n,)) of the largest group within
    ``radius`` of one of them, keeping per step the point nearest that one; empty when it has
    fewer than ``min_size`` points."""
    if len(points) < min_size:
        return np.zeros(0, dtype=int)
    tree = cKDTree(points)
    counts = np.asarray(tree.query_ball_point(points, radius, return_length=True))
    centre = int(np.argmax(counts))
    near = np.asarray(tree.query_ball_point(points[centre], radius), dtype=int)
    dist = np.linalg.norm(points[near] - points[centre], axis=1)
    order = np.lexsort((dist, steps[near]))            # by step, nearest first
    near = near[order]
    first = np.concatenate([[True], steps[near][1:] != steps[near][:-1]])
    chosen = np.sort(near[first])
    return chosen if len(chosen) >= min_size else np.zeros(0, dtype=int)
