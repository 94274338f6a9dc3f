"""FastSLAM's particle set as arrays over particles (P) and landmark slots (M).

Every particle has the same number M of landmark slots; ``active`` says which hold a landmark.
M grows by doubling when a particle needs a slot and has none free. Slots above ``used`` (the
high-water mark) have never been active in any particle, so the filter only looks at
``[:, :used]``.

    poses        (P, 3)        robot centre of each particle
    log_weights  (P,)          importance weights, log space, normalised (logsumexp = 0)
    means        (P, M, 2)     landmark means
    covs         (P, M, 2, 2)  landmark covariances
    counters     (P, M) int    existence counters
    active       (P, M) bool   slot holds a landmark
    ids          (P, M) int    stable landmark id (-1 for an empty slot); a landmark keeps its
                               id in every descendant of its particle; ids are never reused
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ParticleSet:
    poses: np.ndarray
    log_weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    counters: np.ndarray
    active: np.ndarray
    ids: np.ndarray
    used: int = 0

    @classmethod
    def create(cls, poses: np.ndarray, capacity: int = 8) -> ParticleSet:
        """A set of particles at ``poses`` (P, 3) with no landmarks and equal weights."""
        P = len(poses)
        return cls(
            poses=np.array(poses, dtype=float),
            log_weights=np.full(P, -np.log(P)),
            means=np.zeros((P, capacity, 2)),
            covs=np.broadcast_to(np.eye(2), (P, capacity, 2, 2)).copy(),
            counters=np.zeros((P, capacity), dtype=np.int64),
            active=np.zeros((P, capacity), dtype=bool),
            ids=np.full((P, capacity), -1, dtype=np.int64),
        )

    @property
    def num_particles(self) -> int:
        return len(self.poses)

    @property
    def capacity(self) -> int:
        return self.means.shape[1]

    def grow(self) -> None:
        """Double the number of landmark slots M."""
        P, M = self.active.shape
        self.means = np.concatenate([self.means, np.zeros((P, M, 2))], axis=1)
        self.covs = np.concatenate(
            [self.covs, np.broadcast_to(np.eye(2), (P, M, 2, 2))], axis=1)
        self.counters = np.concatenate([self.counters, np.zeros((P, M), np.int64)], axis=1)
        self.active = np.concatenate([self.active, np.zeros((P, M), bool)], axis=1)
        self.ids = np.concatenate([self.ids, np.full((P, M), -1, np.int64)], axis=1)

    def free_slots(self, which: np.ndarray) -> np.ndarray:
        """One free slot index for each particle in ``which`` (K,) int; grows M if needed."""
        if np.any(self.active[which].all(axis=1)):
            self.grow()
        slots = np.argmax(~self.active[which], axis=1)
        if len(slots):
            self.used = max(self.used, int(slots.max()) + 1)
        return slots

    def take(self, index: np.ndarray) -> None:
        """Replace the set by the particles ``index`` (P,) (resampling); weights become equal."""
        self.poses = self.poses[index]
        self.means = self.means[index]
        self.covs = self.covs[index]
        self.counters = self.counters[index]
        self.active = self.active[index]
        self.ids = self.ids[index]
        self.log_weights = np.full(len(index), -np.log(len(index)))

    def normalise(self) -> None:
        """Shift log weights so that they sum to 1 in linear space (no under- or overflow)."""
        lw = self.log_weights
        top = np.max(lw)
        self.log_weights = lw - (top + np.log(np.sum(np.exp(lw - top))))

    def weights(self) -> np.ndarray:
        """Normalised linear weights (P,)."""
        return np.exp(self.log_weights)

    def landmarks_of(self, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The map of particle p: ids (K,), means (K, 2), covs (K, 2, 2), in slot order."""
        on = self.active[p]
        return self.ids[p, on].copy(), self.means[p, on].copy(), self.covs[p, on].copy()
