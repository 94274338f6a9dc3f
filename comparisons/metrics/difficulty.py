"""Log difficulty: the association ceiling, the share of observations any rule can get right.

An estimator associates an observation z (range, bearing) with a landmark of its map knowing
neither its pose nor its map exactly. The ceiling gives the rules the truth instead: the true
robot-centre pose x at the observation's step and the true landmark positions m_j. With the
project's measurement model h (estimators/models/measurement.py, sensor offset included) and
the sensor's noise covariance Q = diag(sigma_r^2, sigma_b^2) as the innovation covariance
(S = Q: no pose or map uncertainty)::

    nu_j = z - h(x, m_j)   (bearing wrapped),   D_j^2 = nu_j^T Q^-1 nu_j

every true landmark being a candidate. Over the observations of a true landmark, the shares
for which the project's association rule (estimators/association.py) picks the true one:

    nearest     argmin_j D_j^2, no gate (nearest neighbour in Mahalanobis distance)
    likelihood  argmax_j N(nu_j; 0, Q), and that likelihood >= min_likelihood (a new landmark
                counts as wrong)
    gated       argmin_j D_j^2, and D^2 <= chi2.ppf(gate_probability, 2) (outside the gate
                counts as wrong)

and ``ambiguous``, the share with more than one landmark inside the gate. These are upper
bounds for an estimator using the same Q: its S = H P H^T + Q is larger and its x and m_j are
estimates. A ceiling well below 1 means the sensor noise, not the estimator, limits the
association (and every map and trajectory figure on that log).

Observations left out of the shares (counted in the result): clutter (truth id CLUTTER: no
true landmark to pick; ``clutter_gated`` is the share of them that the gate would accept as
some landmark), observations whose truth is UNKNOWN or names no landmark of the true map, and
observations at steps without a finite true pose.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from comparisons.logs.log import CLUTTER, Log, true_centre_poses
from estimators.association import chi2_gate, choose_landmark
from estimators.models import (
    RangeBearingSensor,
    expected_measurement,
    gaussian_log_likelihood,
    mahalanobis_squared,
    measurement_residual,
)
from estimators.params import EstimatorParams

_BLOCK = 4096  # observations per block: bounds the (block, L, 2) arrays on large maps


@dataclass(frozen=True)
class AssociationCeiling:
    """Shares of the scored observations associated correctly with the truth (module docstring).

    scored: observations of a true landmark with a true pose; the shares are over these
        (NaN when there are none).
    nearest, likelihood, gated: the shares each rule gets right.
    ambiguous: the share with more than one landmark inside the gate.
    clutter, clutter_gated: clutter observations, and the share of them inside the gate of
        some landmark (NaN without clutter).
    unknown: observations without a usable true landmark id; no_pose: observations at steps
        without a finite true pose.
    min_likelihood, gate: the thresholds used (gate as a squared Mahalanobis distance).
    """

    scored: int
    nearest: float
    likelihood: float
    gated: float
    ambiguous: float
    clutter: int
    clutter_gated: float
    unknown: int
    no_pose: int
    min_likelihood: float
    gate_probability: float
    gate: float

    def to_dict(self) -> dict[str, Any]:
        """The figures as a JSON-safe dict: NaN shares (nothing to score) become None."""
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v
                for k, v in asdict(self).items()}


def association_ceiling(poses: np.ndarray, landmarks: np.ndarray, landmark_ids: np.ndarray,
                        z: np.ndarray, truth_ids: np.ndarray, sensor: RangeBearingSensor,
                        min_likelihood: float, gate_probability: float = 0.99
                        ) -> AssociationCeiling:
    """The association ceiling of N observations (module docstring).

    poses (N, 3): true robot-centre pose (x, y, theta) at each observation's step (NaN rows:
        left out as ``no_pose``).
    landmarks (L, 2), landmark_ids (L,): the true map.
    z (N, 2): the observations (range, bearing in the sensor frame).
    truth_ids (N,): each observation's true landmark id, CLUTTER for a false detection; any
        other id not in ``landmark_ids`` (e.g. UNKNOWN) is left out as ``unknown``.
    sensor: offset and Q of the measurement model.
    min_likelihood: the likelihood rule's threshold (density, 1 / (length unit * rad)).
    gate_probability: the chi-square gate's probability (2 degrees of freedom).
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    landmarks = np.asarray(landmarks, dtype=float).reshape(-1, 2)
    landmark_ids = np.asarray(landmark_ids).reshape(-1)
    z = np.asarray(z, dtype=float).reshape(-1, 2)
    truth_ids = np.asarray(truth_ids).reshape(-1)
    N = len(z)
    if len(poses) != N or len(truth_ids) != N:
        raise ValueError(f"poses ({len(poses)}), z ({N}) and truth_ids ({len(truth_ids)}) must "
                         "have one row per observation")
    if len(landmark_ids) != len(landmarks):
        raise ValueError("landmark_ids must have one entry per landmark")
    if not (math.isfinite(min_likelihood) and min_likelihood > 0):
        raise ValueError(f"min_likelihood must be a finite number > 0, got {min_likelihood}")
    gate = chi2_gate(gate_probability, 2)

    has_pose = np.all(np.isfinite(poses), axis=1)
    index_of = {int(i): j for j, i in enumerate(landmark_ids)}
    true_index = np.array([index_of.get(int(i), -1) for i in truth_ids], dtype=int)
    is_clutter = truth_ids == CLUTTER
    landmark_obs = (true_index >= 0) & has_pose
    clutter_obs = is_clutter & has_pose
    unknown = int(np.sum((true_index < 0) & ~is_clutter))
    no_pose = int(np.sum(((true_index >= 0) | is_clutter) & ~has_pose))

    nearest = likelihood = gated = ambiguous = 0
    clutter_gated = 0
    Q = sensor.Q
    rows = np.flatnonzero(landmark_obs | clutter_obs)
    if len(landmarks):
        for a in range(0, len(rows), _BLOCK):
            r = rows[a:a + _BLOCK]
            z_hat = expected_measurement(poses[r, None, :], landmarks[None, :, :], sensor.offset)
            nu = measurement_residual(z[r, None, :], z_hat)
            d2 = mahalanobis_squared(nu, Q)
            log_lik = gaussian_log_likelihood(nu, Q)
            pick_nearest = choose_landmark(log_lik, d2, "mahalanobis", min_likelihood, math.inf)
            pick_lik = choose_landmark(log_lik, d2, "likelihood", min_likelihood, gate)
            pick_gated = choose_landmark(log_lik, d2, "mahalanobis", min_likelihood, gate)
            inside = np.sum(d2 <= gate, axis=1)
            lm = true_index[r] >= 0
            truth = true_index[r][lm]
            nearest += int(np.sum(pick_nearest[lm] == truth))
            likelihood += int(np.sum(pick_lik[lm] == truth))
            gated += int(np.sum(pick_gated[lm] == truth))
            ambiguous += int(np.sum(inside[lm] > 1))
            clutter_gated += int(np.sum(inside[~lm] > 0))
    scored = int(landmark_obs.sum())
    n_clutter = int(clutter_obs.sum())

    def share(count: int, total: int) -> float:
        return count / total if total else float("nan")

    return AssociationCeiling(
        scored=scored, nearest=share(nearest, scored), likelihood=share(likelihood, scored),
        gated=share(gated, scored), ambiguous=share(ambiguous, scored), clutter=n_clutter,
        clutter_gated=share(clutter_gated, n_clutter), unknown=unknown, no_pose=no_pose,
        min_likelihood=float(min_likelihood), gate_probability=float(gate_probability),
        gate=gate)


def log_association_ceiling(log: Log, gate_probability: float = 0.99,
                            min_likelihood: float | None = None) -> AssociationCeiling:
    """:func:`association_ceiling` of a log with true poses, landmarks and associations, with
    the log's sensor.

    min_likelihood: default the one the estimators get from this log (EstimatorParams.from_log: the
    log's own, else the density of N(0, Q) on its 99 % contour).
    """
    if log.landmarks is None or log.landmark_ids is None or log.truth_ids is None:
        raise ValueError(f"log {log.name!r} has no true landmarks or associations")
    if min_likelihood is None:
        min_likelihood = EstimatorParams.from_log(log).min_likelihood
    poses = true_centre_poses(log)[log.obs_step]
    return association_ceiling(poses, log.landmarks, log.landmark_ids, log.obs_z, log.truth_ids,
                               log.sensor, min_likelihood, gate_probability)


def has_association_truth(log: Log) -> bool:
    """Whether the log has what the ceiling needs: true poses with headings, landmarks and
    associations."""
    return (log.landmarks is not None and log.landmark_ids is not None
            and log.truth_ids is not None and log.truth_xy is not None and log.has_truth_heading)


def ceiling_summary(log: Log) -> dict[str, Any] | None:
    """``log.association_ceiling`` of metrics.json: :func:`log_association_ceiling` as a
    JSON-safe dict (NaN as None), or None for a log without the truth it needs."""
    if not has_association_truth(log):
        return None
    return log_association_ceiling(log).to_dict()
