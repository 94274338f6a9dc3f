"""Landmark bookkeeping shared by every estimator: the landmark-management policy and the
oracle's map from true landmarks to the estimator's own.

A fair comparison needs every estimator to start, keep, confirm and drop landmarks by the same
rule, so the rule lives here once and the estimators only say where their state is.

Per landmark the policy keeps a small integer state, the last axis (3,) of an array of any
leading shape (a filter's (M, 3), FastSLAM's (P, M, 3)):

    state[..., COUNTER]  the existence counter        state[..., HITS]  associations so far
    state[..., CHANCES]  steps in view since the landmark started (its chances to be seen)

The events of a step, in order:

* ``started``: an observation creates a landmark: counter START (1), no hits, no chances;
* ``expected``: at the step's start, each landmark that existed then and whose expected
  measurement lies inside the sensor's field of view loses MISS (1) on its counter and gains a
  chance;
* ``observed``: every observation associated with it adds HIT (2) to its counter and one hit;
* ``removed``: after the step's corrections, which landmarks to drop.

Two rules decide ``removed``, each optional:

* existence counters (the IKG lecture): a counter below 0;
* M-of-N track initiation (``confirm = (k, n)``): a landmark is *tentative* until it has been
  associated in k of its first n chances, and is dropped as soon as that can no longer happen
  (more than n - k chances without a hit). Tentative landmarks take part in association but not
  in the reported map (:meth:`LandmarkPolicy.reported`): this is how clutter and single outliers
  stay out of the map. A confirmed landmark stays confirmed (hits never decrease).

Oracle runs use neither rule: with the true associations nothing spurious can arise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import EstimatorParams

COUNTER, HITS, CHANCES = 0, 1, 2
STATE_SIZE = 3


@dataclass(frozen=True)
class LandmarkPolicy:
    """Existence counters and/or M-of-N confirmation (module docstring). The methods work in
    place on the caller's int64 state arrays (..., 3)."""

    existence_counters: bool = True
    confirm: tuple[int, int] | None = None
    START: int = 1
    HIT: int = 2
    MISS: int = 1

    def __post_init__(self) -> None:
        if self.confirm is not None and not 1 <= self.confirm[0] <= self.confirm[1]:
            raise ValueError(f"track confirmation needs 1 <= k <= n, got {self.confirm}")

    @property
    def needs_visibility(self) -> bool:
        """Whether ``expected`` does anything (the caller may then skip computing it)."""
        return self.existence_counters or self.confirm is not None

    def started(self, shape: int | tuple[int, ...]) -> np.ndarray:
        """The state (..., 3) of new landmarks."""
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        state = np.zeros((*shape, STATE_SIZE), dtype=np.int64)
        state[..., COUNTER] = self.START
        return state

    @property
    def expected_delta(self) -> np.ndarray:
        """What ``expected`` adds to a landmark's state (3,): -MISS on the counter, a chance
        (compiled kernels apply the same numbers: fastslam/kernel.py)."""
        delta = np.zeros(STATE_SIZE, dtype=np.int64)
        delta[COUNTER], delta[CHANCES] = -self.MISS, 1
        return delta

    @property
    def observed_delta(self) -> np.ndarray:
        """What ``observed`` adds to a landmark's state (3,) per association: HIT on the
        counter, a hit."""
        delta = np.zeros(STATE_SIZE, dtype=np.int64)
        delta[COUNTER], delta[HITS] = self.HIT, 1
        return delta

    def expected(self, state: np.ndarray, visible: np.ndarray,
                 where: np.ndarray | slice | tuple | None = None) -> None:
        """The step's start: the landmarks at ``where`` (an index into the leading axes; all when
        None) expected inside the field of view (``visible``, booleans of their shape) lose MISS
        and gain a chance (``expected_delta``)."""
        if not self.needs_visibility:
            return
        lead = () if where is None else where if isinstance(where, tuple) else (where,)
        seen = np.asarray(visible, dtype=np.int64)
        delta = self.expected_delta
        state[(*lead, Ellipsis, COUNTER)] += delta[COUNTER] * seen
        state[(*lead, Ellipsis, CHANCES)] += delta[CHANCES] * seen

    def observed(self, state: np.ndarray, index: np.ndarray | int, *,
                 unique: bool = False) -> None:
        """An association with each landmark at ``index`` (a flat index over the leading axes;
        a repeated entry counts once per occurrence; ``unique`` promises there is none, which is
        faster): ``observed_delta`` each."""
        flat = state.reshape(-1, STATE_SIZE)
        delta = self.observed_delta
        if unique:
            flat[index, COUNTER] += delta[COUNTER]
            flat[index, HITS] += delta[HITS]
        else:
            np.add.at(flat, (index, COUNTER), delta[COUNTER])
            np.add.at(flat, (index, HITS), delta[HITS])

    def reported(self, state: np.ndarray) -> np.ndarray:
        """Booleans (leading shape): True where a landmark belongs in the reported map."""
        if self.confirm is None:
            return np.ones(state.shape[:-1], dtype=bool)
        return state[..., HITS] >= self.confirm[0]

    def removed(self, state: np.ndarray) -> np.ndarray:
        """Booleans (leading shape): True where a landmark is to be dropped (after the step's
        corrections)."""
        gone = np.zeros(state.shape[:-1], dtype=bool)
        if self.existence_counters:
            gone |= state[..., COUNTER] < 0
        if self.confirm is not None:
            k, n = self.confirm
            hits = state[..., HITS]
            # an association counts as a chance even where the landmark was not expected in view
            misses = np.maximum(state[..., CHANCES], hits) - hits
            gone |= (hits < k) & (misses > n - k)
        return gone


KEEP_ALL = LandmarkPolicy(existence_counters=False)


def policy_of(params: EstimatorParams) -> LandmarkPolicy:
    """The landmark policy an estimator's parameters ask for."""
    return LandmarkPolicy(existence_counters=params.existence_counters,
                          confirm=params.track_confirmation)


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
