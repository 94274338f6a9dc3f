"""Landmark bookkeeping shared by every estimator: the landmark-management policy and the
oracle's map from true landmarks to the estimator's own.

A fair comparison needs every estimator to start, keep and drop landmarks by the same rule, so
the rule lives here once and the estimators only say where their state is.

Existence counters (the IKG lecture's rule), per landmark, on arrays of any shape (a filter's
(M,) or FastSLAM's (P, M)):

* a landmark starts at ``START`` (1) when an observation creates it;
* every step, each landmark that existed at the step's start and whose expected measurement lies
  inside the sensor's field of view loses ``MISS`` (1);
* every observation associated with it adds ``HIT`` (2);
* after the step's corrections, a landmark whose counter is below 0 is removed.

With ``existence_counters = False`` (:data:`KEEP_ALL`) nothing is ever removed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ExistenceCounters:
    """The existence-counter policy (module docstring); ``enabled = False`` keeps every
    landmark. Methods work in place on the caller's integer arrays."""

    enabled: bool = True
    START: int = 1
    HIT: int = 2
    MISS: int = 1

    def started(self, n: int | tuple[int, ...]) -> np.ndarray:
        """Counters of ``n`` new landmarks."""
        return np.full(n, self.START, dtype=np.int64)

    def expected(self, counters: np.ndarray, visible: np.ndarray,
                 where: np.ndarray | slice | None = None) -> None:
        """The step's start: -MISS on every landmark expected inside the field of view
        (``visible``, booleans shaped like ``counters[where]``)."""
        if not self.enabled:
            return
        idx = slice(None) if where is None else where
        counters[idx] -= self.MISS * np.asarray(visible, dtype=np.int64)

    def observed(self, counters: np.ndarray, index: np.ndarray | int, *,
                 unique: bool = False) -> None:
        """+HIT on the landmarks at ``index`` (a flat index into ``counters``; a repeated entry
        counts once per occurrence; ``unique`` promises there is none, which is faster)."""
        if not self.enabled:
            return
        flat = counters.reshape(-1)
        if unique:
            flat[index] += self.HIT
        else:
            np.add.at(flat, index, self.HIT)

    def removed(self, counters: np.ndarray) -> np.ndarray:
        """Booleans, True where a landmark is to be removed (after the step's corrections)."""
        if not self.enabled:
            return np.zeros(np.shape(counters), dtype=bool)
        return counters < 0


KEEP_ALL = ExistenceCounters(enabled=False)


class OracleLandmarks:
    """An oracle run's map from true landmark ids to the estimator's landmark ids: the first
    observation of a true landmark starts a landmark, every later one updates it; clutter
    (true id < 0) is ignored."""

    def __init__(self) -> None:
        self._ids: dict[int, int] = {}

    def __len__(self) -> int:
        return len(self._ids)

    def get(self, truth: int) -> int | None:
        """The estimator's landmark for true landmark ``truth``, None while it has none."""
        return self._ids.get(int(truth))

    def add(self, truth: int, landmark: int) -> None:
        self._ids[int(truth)] = int(landmark)

    def keep_only(self, alive: set[int] | None = None, below: int | None = None) -> None:
        """Forget the true landmarks whose estimator landmark is gone (not in ``alive``, or
        with an id of ``below`` or more)."""
        self._ids = {t: j for t, j in self._ids.items()
                     if (alive is None or j in alive) and (below is None or j < below)}
