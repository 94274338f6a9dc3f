"""Loop closure by map matching: the rigid motion that lays a set of recently started landmarks
onto older ones.

When a robot returns to a place it mapped long ago, its drifted pose no longer puts the old
landmarks inside the association gates, and each re-observed landmark starts again as a new
one. One landmark alone cannot tell such a duplicate from a new landmark; several together can:
their constellation is the old one, displaced by the drift. :func:`match_maps` searches for
that displacement.

Given the young landmarks Y (n, 2) and the old ones O (m, 2) (means in the estimate's frame),
a hypothesis is a rigid motion T(y) = R(phi) y + t. Every hypothesis comes from two
correspondences (both ``allowed``): a pair of young landmarks (i, j) at least
``min_separation`` apart and an ordered pair of old ones (a, b) whose separation matches,
| |o_a - o_b| - |y_i - y_j| | <= ``tolerance``; T turns y_j - y_i onto o_b - o_a and moves the
midpoint of (y_i, y_j) onto that of (o_a, o_b). A hypothesis is refused when it moves any
young landmark further than ``max_shift``.

Score of a hypothesis: each young landmark's nearest old landmark after T among those it may
match (``allowed``, for example not seen in one step with it: two landmarks by mutual
exclusion) is its partner when it lies within ``tolerance``; an old landmark that is the
partner of several keeps the nearest of them (ties: the lower young index). The score is the
number of pairs, ties broken by the lower sum of squared pair distances, then by the earlier
hypothesis (young pairs in row-major order of i < j, old pairs in row-major order of (a, b)).
The best hypothesis is exhaustive over all two-correspondence hypotheses: O(n^2 m^2) candidate
pairs, of which only those with matching separations are scored, each at O(n m).

How many pairs a motion finds by chance grows with the hypotheses tried and with the density
of the old map, so a pair count alone means little. The best hypothesis' expected number of
false alarms (an *a contrario* test, as in Moisan and Stival 2004, "A probabilistic criterion to
detect rigid point matches between two images and estimate the fundamental matrix") says how
often so many pairs would come out of as many hypotheses on young landmarks placed at random:
with H hypotheses scored, its K pairs, and p the chance that one young landmark lands within
``tolerance`` of an old one,

    false_alarms = H * P(Binomial(n - 2, p) >= K - 2)

(the two landmarks the hypothesis is built on land within tolerance / 2 of their old ones;
when the partner rule gives one of those to a nearer young landmark, K - 2 counts one chance
pair too few, which overstates the false alarms). p is the old map's local
density around the moved young landmarks: the mean over the others of min(1, c (tolerance /
r)^2), c the old landmarks within r = LOCAL_RADIUS tolerances of T(y) (its own partner
included, which errs towards more false alarms).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import binom

# Radius, in tolerances, of the neighbourhood whose old landmarks give the local density.
LOCAL_RADIUS = 10.0


@dataclass(frozen=True)
class MapMatch:
    """The best hypothesis of :func:`match_maps`.

    pairs (K, 2) int: (young index, old index) of each pair, by young index.
    rotation: phi (rad); translation (2,): t, so that T(y) = R(phi) y + t.
    sq_distance: sum over the pairs of |T(y) - o|^2 (length unit squared).
    hypotheses: H, the hypotheses scored; false_alarms: the expected number of hypotheses with
        as many pairs by chance (module docstring).
    """

    pairs: np.ndarray
    rotation: float
    translation: np.ndarray
    sq_distance: float
    hypotheses: int
    false_alarms: float

    @property
    def R(self) -> np.ndarray:
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        return np.array([[c, -s], [s, c]])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """T applied to points (..., 2)."""
        return np.asarray(points, dtype=float) @ self.R.T + self.translation


def _motions(Y: np.ndarray, O: np.ndarray, i: int, j: int, a: np.ndarray, b: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (H,) and translations (H, 2) taking (y_i, y_j) onto each (o_a, o_b)."""
    dy = Y[j] - Y[i]
    do = O[b] - O[a]
    phi = np.arctan2(do[:, 1], do[:, 0]) - math.atan2(dy[1], dy[0])
    c, s = np.cos(phi), np.sin(phi)
    mid_y = 0.5 * (Y[i] + Y[j])
    mid_o = 0.5 * (O[a] + O[b])
    t = mid_o - np.stack([c * mid_y[0] - s * mid_y[1], s * mid_y[0] + c * mid_y[1]], axis=1)
    return phi, t


def _pairs(D: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """For distances D (H, n, m) (inf where not allowed): per hypothesis the young landmarks'
    partners (H, n) (-1: none) under the module docstring's rule, and the pairs' sum of squared
    distances (H,)."""
    H, n, _ = D.shape
    near = np.argmin(D, axis=2)                                     # (H, n)
    dn = np.take_along_axis(D, near[..., None], axis=2)[..., 0]     # (H, n)
    partner = np.where(dn <= tolerance, near, -1)
    # an old landmark keeps the nearest of the young landmarks that chose it (then the lower
    # young index): sort each row by (partner, distance, index) and keep the first of a run
    order = np.lexsort((np.broadcast_to(np.arange(n), (H, n)), dn, partner), axis=1)
    sp = np.take_along_axis(partner, order, axis=1)
    first = np.ones((H, n), dtype=bool)
    first[:, 1:] = sp[:, 1:] != sp[:, :-1]
    keep = np.zeros((H, n), dtype=bool)
    np.put_along_axis(keep, order, first & (sp >= 0), axis=1)
    partner = np.where(keep, partner, -1)
    sq = np.where(partner >= 0, dn, 0.0) ** 2
    return partner, sq.sum(axis=1)


def match_maps(young: np.ndarray, old: np.ndarray, tolerance: float, min_separation: float,
               max_shift: float = math.inf, allowed: np.ndarray | None = None
               ) -> MapMatch | None:
    """The best rigid motion of ``young`` (n, 2) onto ``old`` (m, 2) (module docstring), or None
    when no hypothesis pairs a single landmark.

    tolerance: largest distance of a pair after the motion, and of two separations that match
        (length unit, > 0).
    min_separation: smallest separation of the two young landmarks a hypothesis is built on.
    max_shift: largest distance any young landmark may move.
    allowed (n, m) bool: which (young, old) pairs may match (default: all).
    """
    Y = np.asarray(young, dtype=float).reshape(-1, 2)
    O = np.asarray(old, dtype=float).reshape(-1, 2)
    if not (tolerance > 0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be a finite number > 0, got {tolerance}")
    n, m = len(Y), len(O)
    ok = np.ones((n, m), dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)
    if ok.shape != (n, m):
        raise ValueError(f"allowed must be ({n}, {m}), got {ok.shape}")
    if n < 2 or m < 2:
        return None
    dY = np.linalg.norm(Y[:, None] - Y[None], axis=2)
    dO = np.linalg.norm(O[:, None] - O[None], axis=2)
    np.fill_diagonal(dO, -math.inf)        # an old pair is two landmarks
    best: tuple[int, float] = (0, math.inf)
    best_motion: tuple[float, np.ndarray, np.ndarray, tuple[int, int]] | None = None
    tried = 0
    for i, j in zip(*np.triu_indices(n, 1), strict=True):
        if dY[i, j] < min_separation:
            continue
        a, b = np.nonzero((np.abs(dO - dY[i, j]) <= tolerance) & ok[i][:, None] & ok[j][None])
        if not len(a):
            continue
        phi, t = _motions(Y, O, int(i), int(j), a, b)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        TY = np.stack([c * Y[None, :, 0] - s * Y[None, :, 1] + t[:, :1],
                       s * Y[None, :, 0] + c * Y[None, :, 1] + t[:, 1:]], axis=2)   # (H, n, 2)
        within = np.linalg.norm(TY - Y[None], axis=2).max(axis=1) <= max_shift
        if not within.any():
            continue
        TY, phi, t = TY[within], phi[within], t[within]
        tried += len(phi)
        D = np.linalg.norm(TY[:, :, None] - O[None, None], axis=3)
        D = np.where(ok[None], D, math.inf)
        partner, sq = _pairs(D, tolerance)
        count = np.count_nonzero(partner >= 0, axis=1)
        # the best of this young pair: most pairs, then the least squared distance, then the
        # first (lexsort is stable)
        h = int(np.lexsort((sq, -count))[0])
        if (count[h], -sq[h]) > (best[0], -best[1]):
            best = (int(count[h]), float(sq[h]))
            best_motion = (float(phi[h]), t[h].copy(), partner[h].copy(), (int(i), int(j)))
    if best_motion is None or best[0] == 0:
        return None
    phi, t, partner, base = best_motion
    rows = np.flatnonzero(partner >= 0)
    match = MapMatch(np.column_stack([rows, partner[rows]]).astype(int),
                     float(math.atan2(math.sin(phi), math.cos(phi))), t, best[1], tried, 0.0)
    return dataclasses.replace(match, false_alarms=_false_alarms(match, Y, O, tolerance, base))


def _false_alarms(match: MapMatch, Y: np.ndarray, O: np.ndarray, tolerance: float,
                  base: tuple[int, int]) -> float:
    """H * P(Binomial(n - 2, p) >= K - 2) of the module docstring."""
    others = np.setdiff1d(np.arange(len(Y)), base)
    extra = len(match.pairs) - 2
    if not len(others) or extra <= 0:
        return float(match.hypotheses)
    r = LOCAL_RADIUS * tolerance
    moved = match.apply(Y[others])
    count = np.sum(np.linalg.norm(moved[:, None] - O[None], axis=2) <= r, axis=1)
    p = float(np.mean(np.minimum(1.0, count * (tolerance / r) ** 2)))
    return float(match.hypotheses * binom.sf(extra - 1, len(others), p))
