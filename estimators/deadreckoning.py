"""Dead reckoning: the floor of the comparison and the smallest implementation of the interface."""

from __future__ import annotations

import numpy as np

from .base import Estimate, Estimator, FinalEstimate, StepAssociations
from .params import DeadReckoningParams


class DeadReckoning(Estimator):
    """Integrates the controls with the shared motion model; the covariance is propagated with
    the model's Jacobians (P = G P G^T + V M V^T) and no observation is used."""

    name = "deadreckoning"

    def __init__(self, params: DeadReckoningParams, rng: np.random.Generator) -> None:
        super().__init__(params, rng)
        self.pose = np.array(params.start_pose, dtype=float)
        self.cov = np.array(params.start_cov, dtype=float)

    def predict(self, control: np.ndarray) -> None:
        motion = self.params.motion
        G = motion.jacobian_state(self.pose, control)
        V = motion.jacobian_control(self.pose, control)
        M = motion.control_covariance(control)
        self.pose = motion.move(self.pose, control)
        self.cov = G @ self.cov @ G.T + V @ M @ V.T
        self.cov = 0.5 * (self.cov + self.cov.T)

    def correct(self, z: np.ndarray) -> StepAssociations:
        return StepAssociations.none(len(z))

    def correct_known(self, z: np.ndarray, truth_ids: np.ndarray) -> StepAssociations:
        return self.correct(z)

    def estimate(self) -> Estimate:
        return Estimate(self.pose.copy(), self.cov.copy(), np.zeros(0, dtype=int),
                        np.zeros((0, 2)), np.zeros((0, 2, 2)))

    def finish(self) -> FinalEstimate:
        # the integrated path and "no landmark" for every observation, as the runner recorded
        return FinalEstimate(None, None, np.zeros(0, dtype=int), np.zeros((0, 2)),
                             np.zeros((0, 2, 2)), None)
