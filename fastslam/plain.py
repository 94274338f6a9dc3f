"""A plain per-particle FastSLAM 1.0: the benchmark's reference for what the particle arrays and
the compiled kernel gain (``slam-compare bench``).

The way the algorithm is usually first written (the IKG lecture's programs, Probabilistic
Robotics table 13.2): one Python object per particle holding its pose, its weight and a list of
landmark objects (mean (2,), covariance (2, 2), the landmark policy's state (3,)); loops over
the particles, over the observations and over each particle's landmarks, with numpy 2x2 algebra
per landmark (``np.linalg.inv``, ``@``); ``copy.deepcopy`` of every drawn particle on resampling.

It is the same filter as :class:`fastslam.estimator.FastSLAM`: the same motion and measurement
models, the same association rules (``estimators.association.choose_landmark`` and, with
``assignment = "exclusive"``, ``assign_exclusive`` per particle), the landmark policy of
``estimators/landmarks.py``, the same landmark ids, weights and resampling, and the same random
draws in the same order (the particles' start poses, each particle's control noise, the
resampler's draw), so that with one generator seed it follows the vectorised filter
(tests/test_fastslam_plain.py). It covers the estimator's default settings (likelihood or
Mahalanobis association, sequential or exclusive assignment, existence counters and track
confirmation, the outlier gate, every resampling scheme and threshold); no oracle steps and no
recording of updates.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from estimators.association import NEW_LANDMARK, assign_exclusive, chi2_gate, choose_landmark
from estimators.landmarks import policy_of
from estimators.models import circular_mean, wrap_angle
from estimators.models import measurement as mm
from estimators.params import FastSLAMParams

from .landmark_ekf import new_landmark
from .resampling import effective_sample_size, resampler


@dataclass
class PlainLandmark:
    """One landmark of one particle: id, mean mu (2,), covariance Sigma (2, 2), and the landmark
    policy's state (3,) (counter, hits, chances)."""

    id: int
    mean: np.ndarray
    cov: np.ndarray
    track: np.ndarray


@dataclass
class PlainParticle:
    """One particle: robot pose (3,), log weight, its landmarks."""

    pose: np.ndarray
    log_weight: float
    landmarks: list[PlainLandmark] = field(default_factory=list)


@dataclass
class Scored:
    """One landmark seen from a particle's pose: z_hat = h(x, mu) (2,), H = dh/dmu (2, 2) and
    Ql = H Sigma H^T + Q (2, 2) with its inverse and log(det Ql)."""

    z_hat: np.ndarray
    H: np.ndarray
    Ql: np.ndarray
    Ql_inv: np.ndarray
    log_det: float


class PlainFastSLAM:
    """FastSLAM 1.0 with one Python object per particle (see the module docstring). The step
    is ``predict(control)``, ``correct(z)`` and ``estimate()``, as the runner drives an
    estimator."""

    def __init__(self, params: FastSLAMParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self.policy = policy_of(params)
        self.Q = params.sensor.Q
        self.offset = float(params.sensor.offset)
        self.log_min = float(np.log(params.min_likelihood))
        self.gate = chi2_gate(params.gate_probability) if params.association == "mahalanobis" \
            else np.inf
        self.outlier_gate = (np.inf if params.outlier_probability is None
                             else chi2_gate(params.outlier_probability))
        self._resample = resampler(params.resampling)
        P = int(params.particles)
        start = np.asarray(params.start_pose, dtype=float)
        L = np.linalg.cholesky(np.asarray(params.start_cov, dtype=float))
        self.particles: list[PlainParticle] = []
        for _ in range(P):
            pose = start + L @ rng.standard_normal(3)
            pose[2] = wrap_angle(pose[2])
            self.particles.append(PlainParticle(pose, -math.log(P)))
        self.obs_seen = 0
        self.best = 0
        # every particle's landmark id for each observation of the last step (-1: dropped),
        # in the particle order before resampling
        self.choices: list[list[int]] = []
        # the last resampling's ancestor of each particle (None: the last step kept the set)
        self.ancestors: np.ndarray | None = None

    def predict(self, control: np.ndarray) -> None:
        """Move every particle with its own noisy control drawn from the motion model."""
        motion = self.params.motion
        for particle in self.particles:
            u = motion.sample_controls(np.asarray(control, dtype=float), 1, self.rng)[0]
            particle.pose = motion.move(particle.pose, u)

    def _score(self, pose: np.ndarray, lm: PlainLandmark) -> Scored:
        z_hat = mm.expected_measurement(pose, lm.mean, self.offset)
        H = mm.jacobian_landmark(pose, lm.mean, self.offset)
        Ql = H @ lm.cov @ H.T + self.Q
        return Scored(z_hat, H, Ql, np.linalg.inv(Ql), math.log(np.linalg.det(Ql)))

    @staticmethod
    def _likelihood(z: np.ndarray, s: Scored) -> tuple[np.ndarray, float, float]:
        """dz = z - z_hat (bearing wrapped), its squared Mahalanobis distance and log N(dz; 0, Ql)."""
        dz = mm.measurement_residual(z, s.z_hat)
        d2 = float(dz @ s.Ql_inv @ dz)
        return dz, d2, -0.5 * d2 - math.log(2.0 * math.pi) - 0.5 * s.log_det

    def correct(self, z: np.ndarray) -> None:
        """Each particle: existence counters, association of each observation with its
        landmarks, landmark EKF updates, new landmarks, weights; then resampling."""
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        params, policy = self.params, self.policy
        choices = []
        for particle in self.particles:
            candidates = list(particle.landmarks)  # the landmarks of the step's start
            scored = [self._score(particle.pose, lm) for lm in candidates]
            if policy.needs_visibility:
                for lm, s in zip(candidates, scored, strict=True):
                    policy.expected(lm.track, params.sensor.in_field_of_view(s.z_hat))
            plan = None
            if params.assignment == "exclusive" and len(z) >= 2 and candidates:
                ll = np.empty((len(z), len(candidates)))
                d2 = np.empty_like(ll)
                for i, zi in enumerate(z):
                    for k, s in enumerate(scored):
                        _, d2[i, k], ll[i, k] = self._likelihood(zi, s)
                plan = assign_exclusive(ll[None], d2[None], params.association,
                                        params.min_likelihood, self.gate)
            chosen = []
            for i, zi in enumerate(z):
                if plan is not None:
                    k, dropped = int(plan.landmark[0, i]), bool(plan.displaced[0, i])
                else:
                    ll_i, d2_i = np.empty(len(scored)), np.empty(len(scored))
                    for j, s in enumerate(scored):
                        _, d2_i[j], ll_i[j] = self._likelihood(zi, s)
                    k = int(choose_landmark(ll_i, d2_i, params.association,
                                            params.min_likelihood, self.gate))
                    dropped = False
                if k != NEW_LANDMARK:
                    lm, s = candidates[k], scored[k]
                    dz, d2, ll = self._likelihood(zi, s)
                    if d2 > self.outlier_gate:
                        k, dropped = NEW_LANDMARK, True
                if k != NEW_LANDMARK:
                    # the landmark's EKF: K = Sigma H^T Ql^-1, mu + K dz, (I - K H) Sigma
                    K = lm.cov @ s.H.T @ s.Ql_inv
                    lm.mean = lm.mean + K @ dz
                    cov = (np.eye(2) - K @ s.H) @ lm.cov
                    lm.cov = 0.5 * (cov + cov.T)
                    policy.observed(lm.track, 0, unique=True)
                    particle.log_weight += ll
                    if plan is None:  # a later observation may choose this landmark again
                        scored[k] = self._score(particle.pose, lm)
                    chosen.append(lm.id)
                    continue
                particle.log_weight += self.log_min
                if dropped:
                    chosen.append(-1)
                    continue
                mean, cov = new_landmark(particle.pose, zi, self.Q, self.offset)
                lid = self.obs_seen + i
                particle.landmarks.append(PlainLandmark(lid, mean, cov, policy.started(())))
                chosen.append(lid)
            if policy.needs_visibility:
                particle.landmarks = [lm for lm in particle.landmarks
                                      if not policy.removed(lm.track)]
            choices.append(chosen)
        self.obs_seen += len(z)
        # normalise the weights (log-sum-exp), keep the best, resample
        top = max(p.log_weight for p in self.particles)
        total = top + math.log(sum(math.exp(p.log_weight - top) for p in self.particles))
        for particle in self.particles:
            particle.log_weight -= total
        weights = np.array([math.exp(p.log_weight) for p in self.particles])
        # the highest weight; on a tie the best so far stays
        if self.particles[self.best].log_weight < top - total:
            self.best = max(range(len(self.particles)),
                            key=lambda j: self.particles[j].log_weight)
        self.choices = choices
        P = len(self.particles)
        threshold = params.resample_threshold
        self.ancestors = None
        if threshold >= 1.0 or effective_sample_size(weights) / P < threshold:
            index = self._resample(weights, self.rng)
            self.ancestors = index
            best = [j for j, i in enumerate(index) if i == self.best]
            self.particles = [copy.deepcopy(self.particles[i]) for i in index]
            for particle in self.particles:
                particle.log_weight = -math.log(P)
            self.best = best[0] if best else 0

    def estimate(self) -> tuple[np.ndarray, list[PlainLandmark]]:
        """The weighted mean pose (circular mean heading) and the best particle's landmarks."""
        w = np.array([math.exp(p.log_weight) for p in self.particles])
        poses = np.array([p.pose for p in self.particles])
        mean = np.empty(3)
        mean[:2] = w @ poses[:, :2]
        mean[2] = circular_mean(poses[:, 2], w)
        shown = [lm for lm in self.particles[self.best].landmarks
                 if self.policy.reported(lm.track)]
        return mean, shown
