"""A spatial index of FastSLAM's landmark slots: which slots may hold a landmark near the sensor.

FastSLAM's compiled correction scores every (particle, slot) pair, so its cost grows with the
map. Most slots hold landmarks far outside the sensor's range, where no observation can be
associated with them and the landmark policy's "expected" event cannot fire. :class:`SlotGrid`
finds, with a query around the particles' sensors, a sorted set of slots that contains every
slot that matters in the step; the correction then runs on those slots only and gives the same
numbers as on all of them.

The grid has square cells of side ``cell`` (the log's length unit). Cell c holds the slots s
for which some particle has, or had, an active landmark in slot s inside c: a superset of the
slots whose landmark lies in c in some particle now (the invariant). What keeps it:

* a new landmark adds its slot to its cell (:meth:`add`);
* after a step the slots that were candidates are written again (:meth:`refresh`): every queried
  cell gets exactly the candidates whose landmark lies in it in some particle (by the invariant,
  no other slot can have a landmark there), and a cell outside the query that a landmark moved
  into gets its slot added;
* resampling and pruning only remove (particle, slot) landmarks, which keeps a superset.

Anything else that changes the landmarks (an oracle step, the numpy path) drops the grid; it is
built again from all slots when next needed (:meth:`build`).

The query radius (:func:`candidate_radius`) bounds how far from a particle's sensor a slot's
landmark can be and still matter: at most the sensor's ``max_range`` (the landmark policy's
visibility) or inside some observation's acceptance region. An observation z accepts a
landmark only if d^2 = dz^T Ql^-1 dz <= d2_max (the Mahalanobis gate, or for the likelihood rule
``estimators.association.likelihood_contour``, since det Ql >= det Q), and then
|z_range - r| <= sqrt(d2_max (Ql)_rr) <= sqrt(d2_max (lambda_max(Sigma) + Q_rr)), since the range
row of H is a unit vector. Landmark covariances only shrink under the EKF update, so the largest
eigenvalue of any landmark covariance ever started (:attr:`SlotGrid.max_variance`) bounds
lambda_max(Sigma).
"""

from __future__ import annotations

import math

import numpy as np

# Relative slack on the radius: the bound is exact in real numbers; round-off in the landmark
# updates must not make it exclude a slot that the full scoring would accept.
RADIUS_SLACK = 1e-6


def candidate_radius(z_range_max: float, max_range: float, d2_max: float, max_variance: float,
                     q_rr: float) -> float:
    """The query radius around each particle's sensor (module docstring): the larger of the
    sensor's ``max_range`` (when the landmark policy counts visibility, else pass 0) and the
    step's largest observed range plus its acceptance margin."""
    margin = math.sqrt(max(d2_max, 0.0) * (max_variance + q_rr))
    return (1.0 + RADIUS_SLACK) * max(max_range, z_range_max + margin)


def largest_eigenvalue(c00: np.ndarray, c01: np.ndarray, c11: np.ndarray) -> np.ndarray:
    """lambda_max of symmetric 2 x 2 matrices [[c00, c01], [c01, c11]] (elementwise)."""
    half = 0.5 * (c00 - c11)
    return 0.5 * (c00 + c11) + np.sqrt(half * half + c01 * c01)


def max_landmark_variance(lm: np.ndarray, active: np.ndarray, used: int) -> float:
    """The largest eigenvalue of any active (particle, slot < used) landmark covariance of
    lm (6, P, M); 0 without landmarks."""
    p, s = np.nonzero(active[:, :used])
    return float(largest_eigenvalue(lm[2, p, s], lm[3, p, s], lm[5, p, s]).max(initial=0.0))


class SlotGrid:
    """The slot index (module docstring). cell: the side of a grid cell (> 0)."""

    def __init__(self, cell: float) -> None:
        if not 0.0 < cell < math.inf:
            raise ValueError(f"a grid cell must be positive and finite, got {cell}")
        self.cell = float(cell)
        self.cells: dict[tuple[int, int], np.ndarray] = {}
        self.max_variance = 0.0

    def _keys(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(K, 2) int64 cell coordinates of the points (x, y)."""
        return np.stack([np.floor(x / self.cell), np.floor(y / self.cell)], axis=-1).astype(
            np.int64)

    def _insert(self, keys: np.ndarray, slots: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
        """The slots grouped by cell: {cell: sorted unique slots}."""
        out: dict[tuple[int, int], np.ndarray] = {}
        if not len(slots):
            return out
        # sorted by cell, then slot (lexsort: np.unique(axis=0) sorts rows as bytes, slowly)
        order = np.lexsort((slots, keys[:, 1], keys[:, 0]))
        ix, iy, s = keys[order, 0], keys[order, 1], slots[order]
        new_cell = np.ones(len(s), dtype=bool)
        new_cell[1:] = (ix[1:] != ix[:-1]) | (iy[1:] != iy[:-1])
        keep = new_cell.copy()
        keep[1:] |= s[1:] != s[:-1]
        starts = np.flatnonzero(new_cell)
        ends = np.append(starts[1:], len(s))
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            out[(int(ix[a]), int(iy[a]))] = s[a:b][keep[a:b]]
        return out

    def add(self, x: np.ndarray, y: np.ndarray, slots: np.ndarray,
            variance: np.ndarray | None = None) -> None:
        """Landmarks at (x, y) (K,) in ``slots`` (K,) int: their slots join their cells;
        ``variance`` (K,): their covariances' largest eigenvalues (new landmarks)."""
        for key, s in self._insert(self._keys(x, y), np.asarray(slots, dtype=np.int64)).items():
            old = self.cells.get(key)
            self.cells[key] = s if old is None else np.union1d(old, s)
        if variance is not None and len(variance):
            self.max_variance = max(self.max_variance, float(np.max(variance)))

    def build(self, lm: np.ndarray, active: np.ndarray, used: int,
              max_variance: float | None = None) -> None:
        """The grid of every active (particle, slot < used) landmark of lm (6, P, M);
        max_variance: :func:`max_landmark_variance` of the same, if already known."""
        self.cells = {}
        p, s = np.nonzero(active[:, :used])
        self.add(lm[0, p, s], lm[1, p, s], s)
        self.max_variance = (max_landmark_variance(lm, active, used) if max_variance is None
                             else max_variance)

    def query(self, xmin: float, xmax: float, ymin: float, ymax: float, used: int
              ) -> tuple[np.ndarray, list[tuple[int, int]]]:
        """The sorted slots (< used) of every cell that meets the box, and those cells."""
        c = self.cell
        ix = range(math.floor(xmin / c), math.floor(xmax / c) + 1)
        iy = range(math.floor(ymin / c), math.floor(ymax / c) + 1)
        if len(ix) * len(iy) > len(self.cells):
            keys = [k for k in self.cells if k[0] in ix and k[1] in iy]
        else:
            keys = [(i, j) for i in ix for j in iy if (i, j) in self.cells]
        if not keys:
            return np.zeros(0, dtype=np.int64), keys
        slots = np.unique(np.concatenate([self.cells[k] for k in keys]))
        return slots[slots < used], keys

    def refresh(self, lm: np.ndarray, active: np.ndarray, slots: np.ndarray,
                queried: list[tuple[int, int]]) -> None:
        """After a step on the candidate ``slots`` (K,), whose compact arrays are lm (6, P, K)
        and active (P, K): the queried cells hold exactly the candidates now inside them, and a
        candidate that moved outside the query joins its new cell."""
        p, k = np.nonzero(active)
        grouped = self._insert(self._keys(lm[0, p, k], lm[1, p, k]), slots[k])
        for key in queried:
            fresh = grouped.pop(key, None)
            if fresh is None:
                del self.cells[key]
            else:
                self.cells[key] = fresh
        for key, s in grouped.items():
            old = self.cells.get(key)
            self.cells[key] = s if old is None else np.union1d(old, s)
