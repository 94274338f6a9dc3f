"""The penalised objective of a smoother's fixed point: how well one association sequence, with
its map and path, explains a log. The multi-hypothesis smoother (``estimators/gtsam_hypotheses.py``)
keeps the hypothesis of lowest objective, and the map search (``estimators/map_search.py``)
accepts a change of the map only when it lowers it. Nothing in it sees ground truth.

For an association sequence with its batch optimum::

    J = E + C + ln(N) * n_landmarks + F

* E: the graph's error at the optimum (GTSAM's 0.5 * sum of whitened squared errors, robust loss
  included): the negative log-likelihood of the prior, the odometry (and the calibration's
  prior) and the associated observations, each up to its Gaussian normaliser;
* C (:func:`clutter_charge`): the usable observations left without a factor (n_dropped), read as
  false detections of a Poisson process of rate lambda per step, uniform over the measurement
  space of volume V (range extent x field-of-view width, :func:`measurement_volume`), at the
  rate that explains them best, lambda = n_dropped / T over T steps:
  ``n_dropped (1 + ln(T V / n_dropped)) - n_dropped ln(2 pi sigma_r sigma_b)``. The second
  term is the Gaussian normaliser that E leaves out of each associated observation, taken out
  of every observation alike, so that a drop and an association are priced in the same units
  (the charge does not depend on the length unit). A log with few false detections makes each
  drop dear (about 10 on MRCLAM); one in heavy clutter makes it cheap;
* ln(N) per landmark, N the log's usable observations: the Bayesian information criterion's
  (k / 2) ln N for the k = 2 coordinates a landmark adds. Without it, splitting a landmark into
  two always lowers E: each copy absorbs the residuals of the viewpoints it is seen from. The
  landmarks counted are those holding an observation in the sequence;
* F (:func:`detection_charge`): the detection events of the same landmarks. Every (step,
  landmark) where the landmark lies in the sensor's field of view from the step's pose, or is
  observed there, is a chance; D of them are detections, M misses, and p = D / (D + M) the one
  detection probability that explains them best. A map that splits a landmark into duplicates,
  or keeps a landmark made of false detections, has chances it rarely takes: it pays for its
  misses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .models import RangeBearingSensor, expected_measurement


def association_counts(associations: np.ndarray, usable: np.ndarray) -> tuple[int, int]:
    """(usable observations left without a landmark, landmarks holding an observation) of an
    association sequence (N,) of landmark ids (< 0: none), ``usable`` (N,) the observations an
    association can use."""
    assoc = np.asarray(associations)
    return (int(np.count_nonzero(usable & (assoc < 0))),
            len(np.unique(assoc[assoc >= 0])))


def measurement_volume(sensor: RangeBearingSensor, z: np.ndarray) -> float:
    """V, the measurement space a false detection can fall in: the range extent (the sensor's
    ``max_range``, or the largest range in ``z`` (N, 2) when that is smaller or unknown) times
    the field of view's width (rad)."""
    largest = float(np.max(z[:, 0])) if len(z) else 0.0
    extent = min(sensor.max_range, largest) if math.isfinite(sensor.max_range) else largest
    return max(extent, 1e-12) * (sensor.fov_max - sensor.fov_min)


def clutter_charge(dropped: int, steps: int, volume: float, sensor: RangeBearingSensor) -> float:
    """C of the module docstring: -ln of the ``dropped`` observations' likelihood as false
    detections over ``steps`` steps in the measurement space of ``volume`` (Poisson rate at its
    maximum), relative to the Gaussian normaliser of an associated observation."""
    if dropped <= 0:
        return 0.0
    normaliser = math.log(2.0 * math.pi * sensor.sigma_range * sensor.sigma_bearing)
    return dropped * (1.0 + math.log(max(steps, 1) * volume / dropped) - normaliser)


def drop_price(dropped: int, steps: int, volume: float, sensor: RangeBearingSensor) -> float:
    """What one more dropped observation adds to C: ``clutter_charge`` of ``dropped + 1`` less
    that of ``dropped``. Against it stands the loss the observation's factor has in E: dropping
    an observation lowers E + C (before the re-optimisation) where its loss exceeds this; F
    (a detection may become a miss) and the landmark charge (a landmark may lose its last
    observation) are left out."""
    return (clutter_charge(dropped + 1, steps, volume, sensor)
            - clutter_charge(dropped, steps, volume, sensor))


def loss_bound(price: float, huber: float | None) -> float:
    """The squared whitened distance d^2 at which an observation factor's loss reaches
    ``price``: 0.5 d^2 = price for a Gaussian factor; with a Huber kernel of threshold k
    (GTSAM's loss k |d| - k^2 / 2 beyond |d| = k), d = (price + k^2 / 2) / k there. A factor
    within it costs E less than its drop costs C."""
    if price <= 0.0:
        return 0.0
    if huber is None or price <= 0.5 * huber**2:
        return 2.0 * price
    return ((price + 0.5 * huber**2) / huber) ** 2


def detection_charge(trajectory: np.ndarray, landmarks: np.ndarray, landmark_ids: np.ndarray,
                     obs_step: np.ndarray, associations: np.ndarray,
                     sensor: RangeBearingSensor) -> float:
    """F of the module docstring: -ln of the detection events' likelihood at its maximum, over
    every (step, landmark) of the map that is a chance (the landmark in the field of view from
    the step's pose, or observed there): D detections and M misses with one detection
    probability p = D / (D + M), -(D ln p + M ln(1 - p)). trajectory (T, 3) robot-centre poses,
    landmarks (L, 2) with ids (L,), obs_step (N,) the step of each observation, associations
    (N,) landmark ids (< 0: none)."""
    if not len(landmark_ids):
        return 0.0
    z_hat = expected_measurement(trajectory[:, None, :], landmarks[None], sensor.offset)
    chance = sensor.in_field_of_view(z_hat) & np.all(np.isfinite(trajectory), axis=1)[:, None]
    # each observation's column in the map (an id not in it: none)
    order = np.argsort(landmark_ids)
    at = np.minimum(np.searchsorted(landmark_ids, associations, sorter=order),
                    len(landmark_ids) - 1)
    col = order[at]
    mapped = landmark_ids[col] == associations
    seen = np.zeros_like(chance)
    seen[np.asarray(obs_step)[mapped], col[mapped]] = True
    chance |= seen
    D, total = int(seen.sum()), int(chance.sum())
    M = total - D
    if D == 0 or M == 0:
        return 0.0
    p = D / total
    return -(D * math.log(p) + M * math.log(1.0 - p))


@dataclass(frozen=True)
class Objective:
    """J and its terms (module docstring)."""

    error: float            # E
    clutter: float          # C
    landmark_charge: float  # ln(N) * n_landmarks
    detection: float        # F
    dropped: int
    landmarks: int

    @property
    def total(self) -> float:
        return self.error + self.clutter + self.landmark_charge + self.detection


def penalised_objective(error: float, associations: np.ndarray, usable: np.ndarray,
                        z: np.ndarray, obs_step: np.ndarray, steps: int,
                        trajectory: np.ndarray, landmark_ids: np.ndarray,
                        landmarks: np.ndarray, sensor: RangeBearingSensor) -> Objective:
    """J of an association sequence at its optimum: ``error`` E there, associations (N,)
    landmark ids (< 0: none), usable (N,) the observations an association can use, z (N, 2) the
    observations, obs_step (N,) their steps, ``steps`` T, trajectory (T, 3) robot-centre poses
    at the optimum, landmark_ids (L,) the landmarks holding an observation with their positions
    (L, 2)."""
    dropped, n = association_counts(associations, usable)
    volume = measurement_volume(sensor, np.asarray(z)[usable])
    return Objective(
        error=float(error),
        clutter=clutter_charge(dropped, steps, volume, sensor),
        landmark_charge=math.log(max(int(np.count_nonzero(usable)), 1)) * n,
        detection=detection_charge(trajectory, landmarks, landmark_ids, obs_step,
                                   associations, sensor),
        dropped=dropped, landmarks=n)
