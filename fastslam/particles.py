"""FastSLAM's particle set as arrays over particles (P) and landmark slots (M).

Every particle has the same number M of landmark slots; ``active`` says which hold a landmark.
M grows by doubling when a particle needs a slot and has none free. Slots above ``used`` (the
high-water mark) are inactive in every particle, so the filter only looks at ``[:, :used]``.

    poses        (P, 3)        robot centre of each particle
    log_weights  (P,)          importance weights, log space, normalised (logsumexp = 0)
    lm           (6, P, M)     landmark entries, one contiguous (P, M) plane each:
                               mean x, mean y, Sigma00, Sigma01, Sigma10, Sigma11
    means        (P, M, 2)     landmark means (a writable view of ``lm``)
    covs         (P, M, 2, 2)  landmark covariances (a writable view of ``lm``)
    tracks       (P, M, 3) int landmark policy state (``estimators/landmarks.py``)
    active       (P, M) bool   slot holds a landmark
    ids          (P, M) int    stable landmark id (-1 for an empty slot); a landmark keeps its
                               id in every descendant of its particle; ids are never reused

The landmarks are stored entry by entry (``lm``) because the filter works on the entries of the
2x2 matrices with elementwise arithmetic; ``means`` and ``covs`` are views for everything else.
The contents of inactive slots are meaningless (they are written before a slot is used).

Deferred resampling (``take(index, defer=True)``, after a step of the compiled FastSLAM that
touched only the slots near the sensors). Resampling copies the poses and records its ancestor
indices; it does not copy the landmarks. Each slot column keeps the version (the number of
resamplings) that its stored rows are indexed by, and is brought up to date, its entries copied
through the composed ancestor indices, only when a step touches it (:meth:`gather` and
:meth:`scatter`, :meth:`prepare_starts`). A resampling then costs O(P), and a step what it
touches, whatever the size of the map. Reading ``lm``, ``active``, ``ids`` or ``tracks`` brings
every column up to date first, so every other reader sees the resampled set; :attr:`raw` gives
the arrays as stored, for a caller that has made the columns it touches current. The history is
bounded: after HISTORY resamplings every column is brought up to date and the history starts
again (a whole copy every HISTORY steps instead of every step).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from estimators.landmarks import STATE_SIZE

N_ENTRIES = 6  # mean x, mean y, Sigma00, Sigma01, Sigma10, Sigma11
# Resamplings a deferred set remembers before it brings every column up to date.
HISTORY = 128


def _empty_landmarks(P: int, M: int) -> np.ndarray:
    lm = np.zeros((N_ENTRIES, P, M))
    lm[2] = 1.0  # identity covariance in empty slots
    lm[5] = 1.0
    return lm


class ParticleSet:
    """Arrays over particles and landmark slots (see the module docstring)."""

    def __init__(self, poses: np.ndarray, log_weights: np.ndarray, lm: np.ndarray,
                 tracks: np.ndarray, active: np.ndarray, ids: np.ndarray, used: int = 0
                 ) -> None:
        self.poses = poses
        self.log_weights = log_weights
        self._lm = lm
        self._tracks = tracks
        self._active = active
        self._ids = ids
        self.used = used
        # The compiled take's second set of arrays (the set before the last take), reused as
        # the next take's output, and the high-water mark of its used slots.
        self._spare: tuple[np.ndarray, ...] | None = None
        self._spare_used = 0
        # Deferred resampling (module docstring): the version of the set (resamplings since
        # the history started), each column's version, and the ancestor indices of every
        # resampling in the history, row k for the resampling from version k to k + 1.
        self._version = 0
        self._stamp = np.zeros(active.shape[1], dtype=np.int64)
        self._history = np.empty((0, len(poses)), dtype=np.int64)

    @classmethod
    def create(cls, poses: np.ndarray, capacity: int = 8) -> ParticleSet:
        """A set of particles at ``poses`` (P, 3) with no landmarks and equal weights."""
        P = len(poses)
        return cls(
            poses=np.array(poses, dtype=float),
            log_weights=np.full(P, -np.log(P)),
            lm=_empty_landmarks(P, capacity),
            tracks=np.zeros((P, capacity, STATE_SIZE), dtype=np.int64),
            active=np.zeros((P, capacity), dtype=bool),
            ids=np.full((P, capacity), -1, dtype=np.int64),
        )

    @property
    def num_particles(self) -> int:
        return len(self.poses)

    @property
    def capacity(self) -> int:
        return self._lm.shape[2]

    # The landmark arrays, every column up to date (see the module docstring).
    @property
    def lm(self) -> np.ndarray:
        self.make_current()
        return self._lm

    @property
    def tracks(self) -> np.ndarray:
        self.make_current()
        return self._tracks

    @property
    def active(self) -> np.ndarray:
        self.make_current()
        return self._active

    @property
    def ids(self) -> np.ndarray:
        self.make_current()
        return self._ids

    @property
    def raw(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """lm, active, ids, tracks as stored: in a deferred set only the columns made current
        (:meth:`make_current`, :meth:`prepare_starts`) hold the resampled particles; write
        only to those."""
        return self._lm, self._active, self._ids, self._tracks

    @property
    def means(self) -> np.ndarray:
        """Landmark means (P, M, 2), a writable view of ``lm``."""
        return self.lm[0:2].transpose(1, 2, 0)

    @property
    def covs(self) -> np.ndarray:
        """Landmark covariances (P, M, 2, 2), a writable view of ``lm``."""
        P, M = self._active.shape
        return self.lm[2:6].transpose(1, 2, 0).reshape(P, M, 2, 2)

    def make_current(self, slots: np.ndarray | None = None) -> None:
        """Bring the columns ``slots`` (K,) int (None: every used one) up to date with the
        resamplings since they were last touched; nothing to do in a set that is not
        deferred."""
        if not self._version:
            return
        stale = self._stamp[:self.used] < self._version
        if slots is not None:
            slots = np.unique(np.asarray(slots, dtype=np.int64))  # each column copied once
            slots = slots[slots < self.used]  # the columns above are empty in every row
            cols = slots[stale[slots]]
        else:
            cols = np.flatnonzero(stale)
        if len(cols):
            self.scatter(cols, *self.gather(cols))
        if slots is None:  # every column is current: the history starts again
            self._stamp[:] = 0
            self._version = 0

    def gather(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """C-ordered copies of the columns ``slots`` (K,) sorted: lm (6, P, K), active (P, K),
        ids (P, K), tracks (P, K, 3), as the current particles hold them. Give them back with
        :meth:`scatter`: in a deferred set the stored columns are stale until then."""
        if not self._version:
            # np.take: C-ordered copies, the layout the kernels are compiled for
            return (np.take(self._lm, slots, axis=2), np.take(self._active, slots, axis=1),
                    np.take(self._ids, slots, axis=1), np.take(self._tracks, slots, axis=1))
        from .kernel import gather_columns  # numba loads only where it is used

        P, K = len(self.poses), len(slots)
        out = (np.empty((N_ENTRIES, P, K)), np.empty((P, K), dtype=bool),
               np.empty((P, K), dtype=np.int64), np.empty((P, K, STATE_SIZE), dtype=np.int64))
        slots = np.asarray(slots, dtype=np.int64)
        order = np.argsort(-self._stamp[slots], kind="stable")  # newest first
        gather_columns(self._history, self._version, slots, order, self._stamp, self._lm,
                       self._active, self._ids, self._tracks, *out)
        return out

    def scatter(self, slots: np.ndarray, lm: np.ndarray, active: np.ndarray, ids: np.ndarray,
                tracks: np.ndarray) -> None:
        """Store columns that :meth:`gather` gave (and a step changed) back at ``slots``; they
        are current."""
        if not self._version:
            self._lm[:, :, slots] = lm
            self._tracks[:, slots] = tracks
            return
        from .kernel import scatter_columns  # numba loads only where it is used

        scatter_columns(np.asarray(slots, dtype=np.int64), lm, active, ids, tracks, self._lm,
                        self._active, self._ids, self._tracks)
        self._stamp[slots] = self._version

    def shrink_used(self) -> None:
        """Lower ``used`` to one past the highest column where some particle holds a landmark,
        and empty the columns above it in every stored row (in a deferred set, rows that no
        particle descends from may still hold landmarks there)."""
        U = self.used
        if self._version:
            from .kernel import highest_used  # numba loads only where it is used

            top = highest_used(self._history, self._version, self._stamp, self._active, U)
            self._active[:, top:U] = False
            self._ids[:, top:U] = -1
        else:
            cols = np.flatnonzero(self._active[:, :U].any(axis=0))
            top = int(cols[-1]) + 1 if len(cols) else 0
        self.used = top

    def prepare_starts(self) -> None:
        """Make ``raw`` right for starting landmarks at each particle's first free slots: the
        used columns where some stored row is free are brought up to date (in the others every
        row holds a landmark, as in every resampled particle), and the columns from ``used``
        on, free in every row, are marked current."""
        if not self._version:
            return
        U = self.used
        holes = np.flatnonzero(~self._active[:, :U].all(axis=0))
        if len(holes):
            self.make_current(holes)
        self._stamp[U:] = self._version

    def _rows_of(self, p: int) -> np.ndarray:
        # the stored row that holds particle p in each used column, at the column's version
        from .kernel import ancestor_rows  # numba loads only where it is used

        return ancestor_rows(self._history, self._version, p)[self._stamp[:self.used]]

    def grow(self) -> None:
        """Double the number of landmark slots M."""
        P, M = self._active.shape
        self._lm = np.concatenate([self._lm, _empty_landmarks(P, M)], axis=2)
        self._tracks = np.concatenate([self._tracks, np.zeros((P, M, STATE_SIZE), np.int64)],
                                      axis=1)
        self._active = np.concatenate([self._active, np.zeros((P, M), bool)], axis=1)
        self._ids = np.concatenate([self._ids, np.full((P, M), -1, np.int64)], axis=1)
        # the new columns are empty in every row: current at any version
        self._stamp = np.concatenate([self._stamp, np.full(M, self._version, np.int64)])

    def free_slots(self, which: np.ndarray) -> np.ndarray:
        """One free slot index (the first) for each particle in ``which`` (K,) int; grows M if
        needed."""
        free = ~self.active[which]
        if not free.any(axis=1).all():
            self.grow()
            free = np.concatenate([free, np.ones_like(free)], axis=1)
        slots = np.argmax(free, axis=1)
        if len(slots):
            self.used = max(self.used, int(slots.max()) + 1)
        return slots

    def nth_free_slots(self, which: np.ndarray, rank: np.ndarray) -> np.ndarray:
        """For particles ``which`` (K,) (may repeat) their ``rank``-th free slot (K,), counting
        from 0 in slot order: what :meth:`free_slots` would give the particle's rank-th
        landmark if they were started one after the other. Grows M by doubling as needed."""
        free = ~self.active[which]
        while np.any(free.sum(axis=1) <= rank):
            self.grow()
            free = np.concatenate([free, np.ones_like(free)], axis=1)
        if not rank.any():  # the usual step: one new landmark per particle, the first free slot
            slots = np.argmax(free, axis=1)
        else:
            slots = np.argmax(np.cumsum(free, axis=1) > rank[:, None], axis=1)
        if len(slots):
            self.used = max(self.used, int(slots.max()) + 1)
        return slots

    def take(self, index: np.ndarray, compiled: bool = False, defer: bool = False) -> None:
        """Replace the set by the particles ``index`` (P,) (resampling); weights become equal.
        ``defer``: copy the poses and record ``index``, the landmarks' copy deferred to the
        steps that touch them (module docstring). Otherwise every column is brought up to date
        and copied; ``compiled``: gather with the numba kernel (``fastslam.kernel.take_particles``): one
        pass over the particles, only the used slots, into the arrays the set had before the
        last compiled take (allocating and first touching fresh arrays of every slot costs
        more than the copy); the same contents in every used slot, and the arrays that were
        current before this call are overwritten by the next one."""
        index = np.asarray(index, dtype=np.int64)
        if defer:
            if self._version == HISTORY:
                self.make_current()
            if not len(self._history):
                self._history = np.empty((HISTORY, len(index)), dtype=np.int64)
            self._history[self._version] = index
            self._version += 1
            self.poses = np.take(self.poses, index, axis=0)
            self.log_weights = np.full(len(index), -np.log(len(index)))
            return
        self.make_current()
        if compiled:
            from .kernel import take_particles  # numba loads only where the kernel is used

            current = (self.poses, self._lm, self._tracks, self._active, self._ids)
            out = self._spare
            if out is None or any(o.shape != c.shape for o, c in zip(out, current, strict=True)):
                out = tuple(np.empty_like(c) for c in current)
                self._spare_used = self.capacity  # fresh memory: every slot may look used
            take_particles(np.ascontiguousarray(index), self.used,
                           max(self._spare_used, self.used), *current, *out)
            self._spare, self._spare_used = current, self.used
            self.poses, self._lm, self._tracks, self._active, self._ids = out
        else:
            # np.take of whole arrays: several times faster than fancy indexing of the used slots
            self.poses = np.take(self.poses, index, axis=0)
            self._lm = np.take(self._lm, index, axis=1)
            self._tracks = np.take(self._tracks, index, axis=0)
            self._active = np.take(self._active, index, axis=0)
            self._ids = np.take(self._ids, index, axis=0)
        self.log_weights = np.full(len(index), -np.log(len(index)))

    def entries_at(self, flat: np.ndarray) -> np.ndarray:
        """The landmark entries (6, K) of the flat (particle, slot) indices p M + s (K,)."""
        return self.lm.reshape(-1).take(self._plane_index(flat))

    def set_entries(self, flat: np.ndarray, values: np.ndarray) -> None:
        """Store landmark entries (6, K) (or (6,) for all) at the flat indices p M + s (K,)."""
        self.lm.reshape(-1)[self._plane_index(flat)] = values

    def _plane_index(self, flat: np.ndarray) -> np.ndarray:
        # one flat index per entry and slot: a single fancy index is faster than lm[:, flat]
        return flat + (np.arange(N_ENTRIES) * self._active.size)[:, None]

    def normalise(self) -> None:
        """Shift log weights so that they sum to 1 in linear space (no under- or overflow)."""
        lw = self.log_weights
        top = np.max(lw)
        self.log_weights = lw - (top + np.log(np.sum(np.exp(lw - top))))

    def weights(self) -> np.ndarray:
        """Normalised linear weights (P,)."""
        return np.exp(self.log_weights)

    def landmarks_of(self, p: int,
                     shown: Callable[[np.ndarray], np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The map of particle p: ids (K,), means (K, 2), covs (K, 2, 2), in slot order; when
        ``shown`` is given, only the slots where shown(tracks) is True for the particle's
        landmark policy state (M, 3) (the confirmed landmarks)."""
        U = self.used
        rows = self._rows_of(p) if self._version else np.full(U, p)
        on = np.flatnonzero(self._active[rows, np.arange(U)])
        rows = rows[on]
        if shown is not None:
            keep = shown(self._tracks[rows, on])
            on, rows = on[keep], rows[keep]
        e = self._lm[:, rows, on]  # (6, K)
        return self._ids[rows, on], e[0:2].T.copy(), e[2:6].T.reshape(-1, 2, 2)
