"""The common estimator interface. The harness only ever talks to estimators through this.

A run is::

    params = params_class("fastslam").from_log(log, particles=100)   # typed, checked
    est = make_estimator("fastslam", params, rng)      # parameters given once
    for k in range(T):
        est.predict(control_k)
        result = est.correct(z_k)                      # or est.correct_known(z_k, true_ids_k)
        snapshot = est.estimate()                      # what the estimator knows at step k
    final = est.finish()                               # smoothed / best-particle trajectory and map

Landmark ids are stable integers chosen by the estimator; they never get reused for another
landmark within a run, so that associations can be scored over time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .params import EstimatorParams

NO_LANDMARK = -1


@dataclass
class StepAssociations:
    """What a correction did with each of the step's n observations.

    landmark_ids (n,): id of the landmark the observation updated or started; NO_LANDMARK (-1)
        where it was not used (dead reckoning, an oracle's clutter, a rejected observation).
    is_new (n,): True where the observation started a new landmark.
    nis (n,): normalised innovation squared of the update (NaN where there was none).
    extras: per-observation diagnostics of a particular method (for example FastSLAM's
        ``choices`` and ``top_share``), arrays of shape (n,); recorded by the harness verbatim.
    """

    landmark_ids: np.ndarray
    is_new: np.ndarray
    nis: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def none(cls, n: int) -> StepAssociations:
        return cls(np.full(n, NO_LANDMARK, dtype=int), np.zeros(n, dtype=bool), np.full(n, np.nan))


@dataclass
class Estimate:
    """The estimator's current belief.

    pose (3,), pose_cov (3, 3): robot centre and its covariance.
    landmark_ids (M,), landmarks (M, 2), landmark_covs (M, 2, 2): the current map.
    samples: optional (P, 3) poses that represent the belief (FastSLAM's particles).
    """

    pose: np.ndarray
    pose_cov: np.ndarray
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    landmark_covs: np.ndarray
    samples: np.ndarray | None = None


@dataclass
class FinalEstimate:
    """What the estimator settles on at the end of the log.

    trajectory (T, 3): the smoothed path where the method has one (GTSAM), the best particle's
        path (FastSLAM); None for a filter, whose final trajectory is its filtered history: the
        runner then fills in the online estimates it recorded (EKF-SLAM, dead reckoning).
    trajectory_cov (T, 3, 3) or None (with trajectory None: the recorded online covariances).
    landmark_ids, landmarks, landmark_covs: the final map, as in :class:`Estimate`.
    associations: the association sequence that goes with the trajectory, (N,) landmark ids for
        all observations of the log in order (FastSLAM: the best particle's own sequence); None
        when it is the sequence ``correct`` returned, which the runner recorded.
    status: "ok", or a short failure description; info: extra method-specific figures.
    """

    trajectory: np.ndarray | None
    trajectory_cov: np.ndarray | None
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    landmark_covs: np.ndarray
    associations: np.ndarray | None
    status: str = "ok"
    info: dict[str, Any] = field(default_factory=dict)


class Estimator:
    """Base class of every estimator (scikit-learn style: parameters once, in the constructor)."""

    name: ClassVar[str]

    def __init__(self, params: EstimatorParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng

    @classmethod
    def build(cls, params: EstimatorParams, rng: np.random.Generator) -> Estimator:
        """The estimator for ``params``: an instance of the class, or a composite of several
        (the multi-hypothesis smoother); what :func:`estimators.registry.make_estimator` calls."""
        return cls(params, rng)

    def predict(self, control: np.ndarray) -> None:
        """Move the belief with one control (k,)."""
        raise NotImplementedError

    def correct(self, z: np.ndarray) -> StepAssociations:
        """Correct with one step's observations (n, 2), associating them itself."""
        raise NotImplementedError

    def correct_known(self, z: np.ndarray, truth_ids: np.ndarray) -> StepAssociations:
        """Oracle correction: observation i belongs to true landmark truth_ids[i] (< 0: clutter,
        ignore). The estimator uses exactly these associations."""
        raise NotImplementedError

    def estimate(self) -> Estimate:
        raise NotImplementedError

    def finish(self) -> FinalEstimate:
        raise NotImplementedError
