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
"""

from __future__ import annotations

import numpy as np

from estimators.landmarks import STATE_SIZE

N_ENTRIES = 6  # mean x, mean y, Sigma00, Sigma01, Sigma10, Sigma11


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
        self.lm = lm
        self.tracks = tracks
        self.active = active
        self.ids = ids
        self.used = used
        # The compiled take's second set of arrays (the set before the last take), reused as
        # the next take's output, and the high-water mark of its used slots.
        self._spare: tuple[np.ndarray, ...] | None = None
        self._spare_used = 0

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
        return self.lm.shape[2]

    @property
    def means(self) -> np.ndarray:
        """Landmark means (P, M, 2), a writable view of ``lm``."""
        return self.lm[0:2].transpose(1, 2, 0)

    @property
    def covs(self) -> np.ndarray:
        """Landmark covariances (P, M, 2, 2), a writable view of ``lm``."""
        P, M = self.active.shape
        return self.lm[2:6].transpose(1, 2, 0).reshape(P, M, 2, 2)

    def grow(self) -> None:
        """Double the number of landmark slots M."""
        P, M = self.active.shape
        self.lm = np.concatenate([self.lm, _empty_landmarks(P, M)], axis=2)
        self.tracks = np.concatenate([self.tracks, np.zeros((P, M, STATE_SIZE), np.int64)],
                                     axis=1)
        self.active = np.concatenate([self.active, np.zeros((P, M), bool)], axis=1)
        self.ids = np.concatenate([self.ids, np.full((P, M), -1, np.int64)], axis=1)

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

    def take(self, index: np.ndarray, compiled: bool = False) -> None:
        """Replace the set by the particles ``index`` (P,) (resampling); weights become equal.
        ``compiled``: gather with the numba kernel (``fastslam.kernel.take_particles``): one
        pass over the particles, only the used slots, into the arrays the set had before the
        last compiled take (allocating and first touching fresh arrays of every slot costs
        more than the copy); the same contents in every used slot, and the arrays that were
        current before this call are overwritten by the next one."""
        if compiled:
            from .kernel import take_particles  # numba loads only where the kernel is used

            current = (self.poses, self.lm, self.tracks, self.active, self.ids)
            out = self._spare
            if out is None or any(o.shape != c.shape for o, c in zip(out, current, strict=True)):
                out = tuple(np.empty_like(c) for c in current)
                self._spare_used = self.capacity  # fresh memory: every slot may look used
            take_particles(np.ascontiguousarray(index, dtype=np.int64), self.used,
                           max(self._spare_used, self.used), *current, *out)
            self._spare, self._spare_used = current, self.used
            self.poses, self.lm, self.tracks, self.active, self.ids = out
        else:
            # np.take of whole arrays: several times faster than fancy indexing of the used slots
            self.poses = np.take(self.poses, index, axis=0)
            self.lm = np.take(self.lm, index, axis=1)
            self.tracks = np.take(self.tracks, index, axis=0)
            self.active = np.take(self.active, index, axis=0)
            self.ids = np.take(self.ids, index, axis=0)
        self.log_weights = np.full(len(index), -np.log(len(index)))

    def entries_at(self, flat: np.ndarray) -> np.ndarray:
        """The landmark entries (6, K) of the flat (particle, slot) indices p M + s (K,)."""
        return self.lm.reshape(-1).take(self._plane_index(flat))

    def set_entries(self, flat: np.ndarray, values: np.ndarray) -> None:
        """Store landmark entries (6, K) (or (6,) for all) at the flat indices p M + s (K,)."""
        self.lm.reshape(-1)[self._plane_index(flat)] = values

    def _plane_index(self, flat: np.ndarray) -> np.ndarray:
        # one flat index per entry and slot: a single fancy index is faster than lm[:, flat]
        return flat + (np.arange(N_ENTRIES) * self.active.size)[:, None]

    def normalise(self) -> None:
        """Shift log weights so that they sum to 1 in linear space (no under- or overflow)."""
        lw = self.log_weights
        top = np.max(lw)
        self.log_weights = lw - (top + np.log(np.sum(np.exp(lw - top))))

    def weights(self) -> np.ndarray:
        """Normalised linear weights (P,)."""
        return np.exp(self.log_weights)

    def landmarks_of(self, p: int, shown: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The map of particle p: ids (K,), means (K, 2), covs (K, 2, 2), in slot order; only
        the slots where ``shown`` (M,) is True, when given (confirmed landmarks)."""
        on = self.active[p] if shown is None else self.active[p] & shown
        on = np.flatnonzero(on)
        e = self.lm[:, p, on]  # (6, K)
        return self.ids[p, on], e[0:2].T.copy(), e[2:6].T.reshape(-1, 2, 2)
