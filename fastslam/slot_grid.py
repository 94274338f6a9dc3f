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
* after a step on the grid's candidates with observations, each candidate slot is listed in
  exactly the cells its landmarks now lie in (:meth:`refresh`): the step holds that slot of
  every particle, so what it finds is exact, and a slot no particle holds any more leaves the
  grid;
* after a step that scored every slot in place (the query returned more than
  ``fastslam.estimator.GRID_MAX_SHARE`` of the map) only the slots whose landmarks it updated
  are refreshed: the others did not move;
* a step without observations moves no landmark; resampling and pruning only remove
  (particle, slot) landmarks, which keeps a superset.

Only the compiled correction builds a grid; an oracle step, which changes the landmarks in the
numpy path, drops it, and it is built again from all slots when next needed (:meth:`build`).
The numpy path (``kernel = "numpy"``, and so FastSLAM 2.0) never builds one.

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
    """The slot index (module docstring). cell: the side of a grid cell (> 0).

    cells: {cell (i, j): set of slots listed there}; ``where``: {slot: the cells it is listed
    in}; the same per slot in arrays for the compiled scan: ``stored`` (M, SLOT_CELLS_MAX, 2)
    its cells (the first ``listed`` (M,) rows; where it has more, they are not stored). A
    refresh compares every candidate's cells with them in one compiled pass: only the slots
    whose cells changed cost a dictionary update.
    """

    def __init__(self, cell: float) -> None:
        if not 0.0 < cell < math.inf:
            raise ValueError(f"a grid cell must be positive and finite, got {cell}")
        self.cell = float(cell)
        self.cells: dict[tuple[int, int], set[int]] = {}
        self.where: dict[int, set[tuple[int, int]]] = {}
        self._reset_arrays()
        self.max_variance = 0.0

    def _reset_arrays(self) -> None:
        from .kernel import SLOT_CELLS_MAX  # numba loads only where the grid is used

        self.stored = np.zeros((0, SLOT_CELLS_MAX, 2), dtype=np.int64)
        self.listed = np.zeros(0, dtype=np.int64)

    def _cells_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(invalid="ignore"):  # inactive entries may hold anything
            return np.floor(x / self.cell), np.floor(y / self.cell)

    def _room(self, slots: np.ndarray) -> None:
        """``stored`` and ``listed`` long enough for every slot in ``slots``."""
        need = int(slots.max()) + 1 if len(slots) else 0
        if need > len(self.listed):
            size = max(need, 2 * len(self.listed))
            stored = np.zeros((size, *self.stored.shape[1:]), dtype=np.int64)
            stored[:len(self.stored)] = self.stored
            listed = np.zeros(size, dtype=np.int64)
            listed[:len(self.listed)] = self.listed
            self.stored, self.listed = stored, listed

    def _list(self, slot: int, new: set[tuple[int, int]]) -> None:
        """Slot ``slot`` listed in exactly the cells ``new``."""
        old = self.where.get(slot, set())
        for key in old - new:
            members = self.cells[key]
            members.discard(slot)
            if not members:
                del self.cells[key]
        for key in new - old:
            self.cells.setdefault(key, set()).add(slot)
        if new:
            self.where[slot] = new
        else:
            self.where.pop(slot, None)
        self.listed[slot] = len(new)
        if len(new) <= self.stored.shape[1]:
            self.stored[slot, :len(new)] = sorted(new) if new else 0

    def add(self, x: np.ndarray, y: np.ndarray, slots: np.ndarray,
            variance: np.ndarray | None = None) -> None:
        """Landmarks at (x, y) (K,) in ``slots`` (K,) int (new landmarks; other particles may
        hold other landmarks in the same slots): each slot is also listed in its landmark's
        cell. ``variance`` (K,): their covariances' largest eigenvalues."""
        slots = np.asarray(slots, dtype=np.int64)
        self._room(slots)
        cx, cy = self._cells_of(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        # each distinct (slot, cell) once: the particles that start a landmark from one
        # observation mostly share its slot and cell (lexsort: np.unique(axis=0) is slow)
        table = np.stack([slots, cx.astype(np.int64), cy.astype(np.int64)], axis=1)
        table = table[np.lexsort(table.T[::-1])]
        first = np.ones(len(table), dtype=bool)
        first[1:] = np.any(table[1:] != table[:-1], axis=1)
        for slot, i, j in table[first].tolist():
            key = (i, j)
            listed = self.where.get(slot, set())
            if key not in listed:
                self._list(slot, listed | {key})
        if variance is not None and len(variance):
            self.max_variance = max(self.max_variance, float(np.max(variance)))

    def build(self, lm: np.ndarray, active: np.ndarray, used: int,
              max_variance: float | None = None) -> None:
        """The grid of every active (particle, slot < used) landmark of lm (6, P, M);
        max_variance: :func:`max_landmark_variance` of the same, if already known."""
        self.cells, self.where = {}, {}
        self._reset_arrays()
        self.refresh(np.ascontiguousarray(lm[:, :, :used]),
                     np.ascontiguousarray(active[:, :used]), np.arange(used, dtype=np.int64))
        self.max_variance = (max_landmark_variance(lm, active, used) if max_variance is None
                             else max_variance)

    def query(self, xmin: float, xmax: float, ymin: float, ymax: float, used: int
              ) -> np.ndarray:
        """The sorted slots (< used) listed in any cell that meets the box."""
        c = self.cell
        ix = range(math.floor(xmin / c), math.floor(xmax / c) + 1)
        iy = range(math.floor(ymin / c), math.floor(ymax / c) + 1)
        if len(ix) * len(iy) > len(self.cells):
            keys = [k for k in self.cells if k[0] in ix and k[1] in iy]
        else:
            keys = [(i, j) for i in ix for j in iy if (i, j) in self.cells]
        found = set().union(*(self.cells[k] for k in keys))
        return np.array(sorted(s for s in found if s < used), dtype=np.int64)

    def refresh(self, lm: np.ndarray, active: np.ndarray, slots: np.ndarray) -> None:
        """After a step on the candidate ``slots`` (K,), whose arrays are lm (6, P, K) and
        active (P, K) in every particle (C-ordered, as the compiled correction gathers them):
        each candidate is listed in exactly the cells its landmarks now lie in (none where no
        particle holds it)."""
        from .kernel import SLOT_CELLS_MAX, slot_cells  # numba loads only where it is used

        slots = np.ascontiguousarray(slots, dtype=np.int64)
        self._room(slots)
        K = len(slots)
        changed, ncells = np.empty(K, dtype=np.int64), np.empty(K, dtype=np.int64)
        cells = np.empty((K, SLOT_CELLS_MAX, 2), dtype=np.int64)
        count = slot_cells(lm, active, self.cell, slots, self.stored, self.listed, changed,
                           cells, ncells)
        for k in changed[:count].tolist():
            n, slot = int(ncells[k]), int(slots[k])
            if n <= SLOT_CELLS_MAX:   # the scan found these cells differ from the listed ones
                self._list(slot, {(int(i), int(j)) for i, j in cells[k, :n].tolist()})
                continue
            # landmarks spread over more cells than the scan holds: every entry's, and a
            # dictionary update only where they differ
            p = np.flatnonzero(active[:, k])
            cx, cy = self._cells_of(lm[0, p, k], lm[1, p, k])
            new = set(zip(cx.astype(np.int64).tolist(), cy.astype(np.int64).tolist(), strict=True))
            if new != self.where.get(slot, set()):
                self._list(slot, new)
