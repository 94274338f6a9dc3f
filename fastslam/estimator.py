"""FastSLAM 1.0 with per-particle data association, vectorised over particles.

The algorithm of ``shared/reference/fastslam_seed_notes.md`` (IKG SLAM lecture unit G; Montemerlo
et al. 2002; Probabilistic Robotics table 13.2) behind the common :class:`Estimator` interface.

Step k:
1. predict: every particle draws its own control from the motion model's noise
   (``motion.sample_controls``) and moves with ``motion.move``.
2. correct: with existence counters on, every landmark whose expected measurement lies in the
   sensor's field of view (``sensor.in_field_of_view``) first loses 1. Then the observations are
   taken in order, each associated and applied before the next one is considered. The candidate
   landmarks of an observation are the landmarks the particle had at the start of the step (as in
   the lecture, where ``number_of_landmarks`` is fixed before the step's measurements): two
   observations of one step never update a landmark that one of them just started.
   - association "likelihood" (default): correspondence likelihood against every candidate;
     below ``params.min_likelihood`` (or without candidates) a new landmark starts (mean h^-1(x, z),
     covariance Hinv Q Hinv^T, counter 1) and the particle's weight takes min_likelihood; else the
     most likely landmark gets an EKF update, +2 on its counter, and the weight its likelihood.
   - association "mahalanobis": the candidate nearest in squared Mahalanobis distance, if inside
     the chi-square gate chi2.ppf(gate_probability, 2); else a new landmark (weight
     min_likelihood). An update weighs with the landmark's likelihood.
   min_likelihood is a density (1 / (length unit * rad)); for logs without their own value
   ``SlamParams.from_log`` uses ``estimators.params.equivalent_min_likelihood`` (the density of
   N(0, Q) on a fixed probability contour), so the threshold means the same in any unit and at
   any noise level; the Lego log keeps the lecture's 0.001.
   After the observations, landmarks with a counter below 0 are removed.
3. weights are kept in log space and normalised with log-sum-exp; the particles are resampled
   (``params.resampling``) when N_eff / N < ``params.resample_threshold`` (1.0: every step).

History: per step the particles' poses before resampling, the resampling ancestor indices and the
landmark ids each particle chose, so that :meth:`FastSLAM.finish` recovers the best particle's
whole path and association sequence by walking back its ancestry (no path copying per step).

Options (``params.options``): ``record_updates`` (bool, default False) keeps every landmark EKF
update (prior, pose, z, posterior) for :mod:`fastslam.validate` (``finish().info["updates"]``);
``initial_capacity`` (int, default 8) landmark slots per particle before the first doubling.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimators.base import Estimate, Estimator, FinalEstimate, StepAssociations
from estimators.models import circular_mean, wrap_angle
from estimators.models import measurement as mm
from estimators.params import SlamParams

from .landmark_ekf import (
    ekf_update,
    expected_measurement,
    jacobian_and_measurement_covariance,
    measurement_covariance_entries,
    new_landmark,
)
from .particles import ParticleSet
from .resampling import effective_sample_size, resampler

ASSOCIATIONS = ("likelihood", "mahalanobis")
NEW = -1  # the "start a new landmark" choice in the association diversity


class FastSLAM(Estimator):
    """FastSLAM 1.0 over ``params.particles`` particles (see the module docstring)."""

    name = "fastslam"

    def __init__(self, params: SlamParams, rng: np.random.Generator) -> None:
        super().__init__(params, rng)
        P = int(params.particles)
        if P < 1:
            raise ValueError(f"FastSLAM needs at least one particle, got {P}")
        if params.association not in ASSOCIATIONS:
            raise ValueError(f"unknown association {params.association!r}; known: {ASSOCIATIONS}")
        self._resample = resampler(params.resampling)
        start = np.asarray(params.start_pose, dtype=float)
        # Particles start spread by the start covariance (the Lego log's is tiny).
        L = np.linalg.cholesky(np.asarray(params.start_cov, dtype=float))
        poses = start + rng.standard_normal((P, 3)) @ L.T
        poses[:, 2] = wrap_angle(poses[:, 2])
        capacity = int(params.options.get("initial_capacity", 8))
        self.ps = ParticleSet.create(poses, capacity=max(capacity, 1))
        self._Q = params.sensor.Q
        self._offset = float(params.sensor.offset)
        self._log_min_lik = float(np.log(params.min_likelihood))
        self._gate = np.inf
        if params.association == "mahalanobis":
            from scipy.stats import chi2  # scipy.stats takes seconds to import: only when used

            self._gate = float(chi2.ppf(params.gate_probability, df=2))
        self._record = bool(params.options.get("record_updates", False))
        self._recorded: list[dict[str, np.ndarray]] = []
        # A landmark's id is the log-wide index of the observation that started it: unique within
        # a particle, never reused, and the same in every particle that started a landmark from
        # that observation -- so ids compare association hypotheses across particles.
        self._obs_seen = 0
        self._created = 0
        # History, one entry per correction (see finish()).
        self._pose_hist: list[np.ndarray] = []
        self._parent_hist: list[np.ndarray] = []
        self._choice_hist: list[np.ndarray] = []
        self._pending_parent = np.arange(P)
        self._best = 0          # best particle in the current (resampled) set
        self._last_best = 0     # best particle of the last step before resampling
        self._resampled_steps = 0
        self._map = (np.zeros(0, dtype=int), np.zeros((0, 2)), np.zeros((0, 2, 2)))
        # Oracle: per particle, the landmark id of each true landmark (column), -1 = not yet.
        self._truth_cols: dict[int, int] = {}
        self._oracle = np.full((P, 0), -1, dtype=np.int64)

    # ------------------------------------------------------------------ predict
    def predict(self, control: np.ndarray) -> None:
        motion = self.params.motion
        u = motion.sample_controls(np.asarray(control, dtype=float), self.ps.num_particles,
                                   self.rng)
        self.ps.poses = motion.move(self.ps.poses, u)

    # ------------------------------------------------------------------ correct
    def correct(self, z: np.ndarray) -> StepAssociations:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        ps = self.ps
        P, n = ps.num_particles, len(z)
        cache = _StepCache(ps, self._Q, self._offset)
        self._decrement_visible(cache.z_hat)
        chosen = np.full((n, P), -1, dtype=np.int64)
        new = np.zeros((n, P), dtype=bool)
        nis = np.full((n, P), np.nan)
        rows = np.arange(P)
        U = cache.size
        for i in range(n):
            if U == 0:  # no landmark anywhere yet
                is_new = np.ones(P, dtype=bool)
            else:
                dr, db, d2, loglik = cache.score(z[i])
                if self.params.association == "likelihood":
                    best = np.argmax(loglik, axis=1)  # non-candidates are -inf
                    flat = rows * U + best
                    best_ll = loglik.ravel()[flat]
                    is_new = best_ll < self._log_min_lik
                else:
                    best = np.argmin(np.where(cache.candidates, d2, np.inf), axis=1)
                    flat = rows * U + best
                    best_ll = loglik.ravel()[flat]
                    # d2 of a non-candidate never passes: its log likelihood is -inf
                    is_new = ~((d2.ravel()[flat] <= self._gate) & np.isfinite(best_ll))
                keep = ~is_new
                upd = rows[keep]
                if len(upd):
                    slots, f = best[keep], flat[keep]
                    dz = np.stack([dr.ravel()[f], db.ravel()[f]], axis=-1)
                    new_mu, new_cov = self._ekf_rows(upd, slots, z[i], dz)
                    if i + 1 < n:  # the cache is not needed after the last observation
                        cache.refresh(f, ps.poses[upd], new_mu, new_cov)
                    ps.log_weights[upd] += best_ll[keep]
                    nis[i, upd] = d2.ravel()[f]
                    chosen[i, upd] = ps.ids.ravel()[upd * ps.capacity + slots]
            fresh = rows[is_new]
            chosen[i, fresh] = self._apply_new(fresh, z[i], i)
            new[i] = is_new
        return self._finish_step(z, chosen, new, nis)

    def correct_known(self, z: np.ndarray, truth_ids: np.ndarray) -> StepAssociations:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        truth_ids = np.asarray(truth_ids, dtype=int).reshape(-1)
        ps = self.ps
        P, n = ps.num_particles, len(z)
        # No existence counters here: with the true associations nothing spurious can arise, and
        # pruning a real landmark that went undetected would only cut its history (as in the
        # EKF-SLAM and the smoother, which do not prune in oracle runs either).
        chosen = np.full((n, P), -1, dtype=np.int64)
        new = np.zeros((n, P), dtype=bool)
        nis = np.full((n, P), np.nan)
        for i in range(n):
            t = int(truth_ids[i])
            if t < 0:  # clutter or unknown: the oracle ignores it
                continue
            col = self._truth_column(t)
            lid = self._oracle[:, col]
            U = ps.used
            match = (ps.ids[:, :U] == lid[:, None]) & ps.active[:, :U] & (lid[:, None] >= 0)
            has = match.any(axis=1)
            upd = np.flatnonzero(has)
            if len(upd):
                slots = np.argmax(match[upd], axis=1)
                pose, mu = ps.poses[upd], ps.means[upd, slots]
                z_hat = mm.expected_measurement(pose, mu, self._offset)
                _, Ql = jacobian_and_measurement_covariance(pose, mu, ps.covs[upd, slots],
                                                            self._Q, self._offset)
                dz = mm.measurement_residual(z[i], z_hat)
                self._ekf_rows(upd, slots, z[i], dz)
                ps.log_weights[upd] += mm.gaussian_log_likelihood(dz, Ql)
                nis[i, upd] = mm.mahalanobis_squared(dz, Ql)
            chosen[i, upd] = lid[upd]
            fresh = np.flatnonzero(~has)
            ids = self._apply_new(fresh, z[i], i)
            self._oracle[fresh, col] = ids
            chosen[i, fresh] = ids
            new[i] = ~has
        return self._finish_step(z, chosen, new, nis)

    def _truth_column(self, t: int) -> int:
        if t not in self._truth_cols:
            self._truth_cols[t] = len(self._truth_cols)
            if self._truth_cols[t] >= self._oracle.shape[1]:
                P, C = self._oracle.shape
                grown = np.full((P, max(2 * C, 8)), -1, dtype=np.int64)
                grown[:, :C] = self._oracle
                self._oracle = grown
        return self._truth_cols[t]

    def _decrement_visible(self, z_hat: np.ndarray | None = None) -> None:
        """Existence counters: -1 for every landmark expected inside the field of view.
        z_hat (P, used, 2): the expected measurements, if already computed."""
        if not self.params.existence_counters:
            return
        ps = self.ps
        U = ps.used
        if U == 0:
            return
        if z_hat is None:
            z_hat = mm.expected_measurement(ps.poses[:, None, :], ps.means[:, :U], self._offset)
        visible = self.params.sensor.in_field_of_view(z_hat) & ps.active[:, :U]
        ps.counters[:, :U] -= visible

    def _ekf_rows(self, rows: np.ndarray, slots: np.ndarray, z: np.ndarray, dz: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """EKF-update landmark ``slots`` (K,) of particles ``rows`` (K,) with z (2,) and +2 on
        their counters; dz (K, 2) = z - z_hat (bearing wrapped). Returns the posterior means
        (K, 2) and covariances (K, 2, 2)."""
        ps = self.ps
        f = rows * ps.capacity + slots  # flat (particle, slot) index: one fancy index, not two
        means, covs = ps.means.reshape(-1, 2), ps.covs.reshape(-1, 2, 2)
        mu, cov = np.take(means, f, axis=0), np.take(covs, f, axis=0)
        pose = ps.poses[rows]
        H, Ql = jacobian_and_measurement_covariance(pose, mu, cov, self._Q, self._offset)
        new_mu, new_cov = ekf_update(mu, cov, H, Ql, self._Q, dz)
        means[f] = new_mu
        covs[f] = new_cov
        ps.counters.reshape(-1)[f] += 2
        if self._record:
            self._recorded.append({"pose": pose, "prior_mean": mu, "prior_cov": cov,
                                   "z": np.broadcast_to(z, mu.shape).copy(),
                                   "mean": new_mu, "cov": new_cov})
        return new_mu, new_cov

    def _apply_new(self, rows: np.ndarray, z: np.ndarray, obs: int) -> np.ndarray:
        """Start a landmark from the step's observation ``obs``, z (2,), in each particle of
        ``rows`` (K,); weight min_likelihood. Returns the new landmark ids (K,)."""
        ps = self.ps
        if len(rows) == 0:
            return np.zeros(0, dtype=np.int64)
        slots = ps.free_slots(rows)
        f = rows * ps.capacity + slots
        mean, cov = new_landmark(ps.poses[rows], z, self._Q, self._offset)
        ids = np.full(len(rows), self._obs_seen + obs, dtype=np.int64)
        self._created += len(rows)
        ps.means.reshape(-1, 2)[f] = mean
        ps.covs.reshape(-1, 2, 2)[f] = cov
        ps.counters.reshape(-1)[f] = 1
        ps.active.reshape(-1)[f] = True
        ps.ids.reshape(-1)[f] = ids
        ps.log_weights[rows] += self._log_min_lik
        return ids

    def _finish_step(self, z: np.ndarray, chosen: np.ndarray, new: np.ndarray, nis: np.ndarray
                     ) -> StepAssociations:
        ps = self.ps
        P, n = ps.num_particles, len(z)
        self._obs_seen += n
        if self.params.existence_counters and ps.used:
            U = ps.used
            gone = ps.active[:, :U] & (ps.counters[:, :U] < 0)
            ps.active[:, :U] &= ~gone
            ps.ids[:, :U][gone] = -1
            # New landmarks take the first free slot, so the used columns stay compact.
            cols = np.flatnonzero(ps.active[:, :U].any(axis=0))
            ps.used = int(cols[-1]) + 1 if len(cols) else 0
        ps.normalise()
        lw = ps.log_weights
        # Highest weight; on a tie (e.g. a step without observations) keep the previous best.
        best = self._best if lw[self._best] >= lw.max() else int(np.argmax(lw))
        self._last_best = best
        self._map = ps.landmarks_of(best)
        w = ps.weights()

        choices = np.zeros(n)
        top_share = np.zeros(n)
        for i in range(n):
            # All "new" choices count as one; the share is of the normalised posterior weight.
            vals = np.where(new[i], NEW, chosen[i])
            _, inverse = np.unique(vals, return_inverse=True)
            share = np.bincount(inverse.reshape(-1), weights=w)
            choices[i] = len(share)
            top_share[i] = share.max()

        self._pose_hist.append(ps.poses.copy())
        self._parent_hist.append(self._pending_parent)
        self._choice_hist.append(chosen.astype(np.int32))

        threshold = self.params.resample_threshold
        if threshold >= 1.0 or effective_sample_size(w) / P < threshold:
            index = self._resample(w, self.rng)
            ps.take(index)
            if self._oracle.shape[1]:
                self._oracle = self._oracle[index]
            self._pending_parent = index
            survivors = np.flatnonzero(index == best)
            self._best = int(survivors[0]) if len(survivors) else 0
            self._resampled_steps += 1
        else:
            self._pending_parent = np.arange(P)
            self._best = best

        return StepAssociations(
            landmark_ids=chosen[:, best].copy(), is_new=new[:, best].copy(),
            nis=nis[:, best].copy(),
            extras={"choices": choices, "top_share": top_share})

    # ------------------------------------------------------------------ estimates
    def estimate(self) -> Estimate:
        """Weighted mean pose (circular mean heading) and weighted covariance of the particles;
        the map of the best particle (highest weight before the last resampling)."""
        ps = self.ps
        w = ps.weights()
        poses = ps.poses
        mean = np.empty(3)
        mean[:2] = w @ poses[:, :2]
        mean[2] = circular_mean(poses[:, 2], w)
        r = poses - mean
        r[:, 2] = wrap_angle(r[:, 2])
        cov = (r * w[:, None]).T @ r
        cov = 0.5 * (cov + cov.T)
        ids, means, covs = self._map
        return Estimate(mean, cov, ids.copy(), means.copy(), covs.copy(), samples=poses.copy())

    def finish(self) -> FinalEstimate:
        """The best particle of the last step: its whole path (T, 3) and association sequence
        (N,), recovered through the ancestor indices, and its map."""
        T = len(self._pose_hist)
        path = np.zeros((T, 3))
        assoc: list[np.ndarray] = []
        j = self._last_best
        for k in range(T - 1, -1, -1):
            path[k] = self._pose_hist[k][j]
            assoc.append(self._choice_hist[k][:, j].astype(int))
            j = int(self._parent_hist[k][j])
        associations = np.concatenate(assoc[::-1]) if assoc else np.zeros(0, dtype=int)
        ids, means, covs = self._map
        info: dict[str, Any] = {
            "particles": self.ps.num_particles,
            "resampled_steps": self._resampled_steps,
            "landmarks_created": self._created,
            "landmark_slots": self.ps.capacity,
        }
        if self._record:
            info["updates"] = self.recorded_updates()
        return FinalEstimate(path, None, ids.copy(), means.copy(), covs.copy(), associations,
                             info=info)

    def recorded_updates(self) -> dict[str, np.ndarray]:
        """Every landmark EKF update made (needs ``options={"record_updates": True}``):
        pose (U, 3), z (U, 2), prior_mean (U, 2), prior_cov (U, 2, 2), mean (U, 2), cov (U, 2, 2)."""
        if not self._record:
            raise RuntimeError("updates were not recorded: use options={'record_updates': True}")
        keys = ("pose", "z", "prior_mean", "prior_cov", "mean", "cov")
        if not self._recorded:
            shapes = {"pose": (0, 3), "z": (0, 2), "prior_mean": (0, 2), "prior_cov": (0, 2, 2),
                      "mean": (0, 2), "cov": (0, 2, 2)}
            return {k: np.zeros(shapes[k]) for k in keys}
        return {k: np.concatenate([r[k] for r in self._recorded]) for k in keys}


class _StepCache:
    """Per-step quantities of every (particle, landmark slot) that existed at the start of the
    step: the correction's poses do not change, so they are computed once per step and
    refreshed only where an update changed a landmark.

    z_hat (P, U, 2); candidates (P, U) bool; for the scores, each (P, U): the expected range and
    bearing, the entries of Ql^-1 (inv00, inv01, inv11) and log_norm = -log(2 pi) - log(det Ql)
    / 2, -inf where the slot is no candidate. The flat index of (particle p, slot s) is p U + s.
    """

    def __init__(self, ps: ParticleSet, Q: np.ndarray, offset: float) -> None:
        self.Q, self.offset = Q, offset
        U = ps.used
        self.size = U
        self.candidates = ps.active[:, :U].copy()
        pose = ps.poses[:, None, :]
        # Empty slots hold stale or initial values; one that happens to sit on the sensor would
        # give inf / NaN here, which the masking below turns into a score of -inf.
        with np.errstate(divide="ignore", invalid="ignore"):
            self.z_hat = expected_measurement(pose, ps.means[:, :U], offset)
            H = mm.jacobian_landmark(pose, ps.means[:, :U], offset)
            ql = measurement_covariance_entries(H, ps.covs[:, :U], Q)
            self.inv00, self.inv01, self.inv11, self.log_norm = self._gaussian(*ql)
        self.z_range = np.ascontiguousarray(self.z_hat[..., 0])
        self.z_bearing = np.ascontiguousarray(self.z_hat[..., 1])
        off = ~self.candidates
        for a in (self.inv00, self.inv01, self.inv11):
            a[off] = 0.0
        self.log_norm[off] = -np.inf

    @staticmethod
    def _gaussian(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        b = 0.5 * (b + c)  # Ql is symmetric; average away round-off
        det = a * d - b * b
        return d / det, -b / det, a / det, -np.log(2.0 * np.pi) - 0.5 * np.log(det)

    def score(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For one observation z (2,) against every slot, each (P, U): the residual z - z_hat
        (range, bearing wrapped as in ``measurement_residual``), the squared Mahalanobis distance
        and the log likelihood (-inf for non-candidates)."""
        dr = z[0] - self.z_range
        db = wrap_angle(z[1] - self.z_bearing)
        d2 = (self.inv00 * dr + 2.0 * self.inv01 * db) * dr + self.inv11 * db * db
        return dr, db, d2, self.log_norm - 0.5 * d2

    def refresh(self, flat: np.ndarray, pose: np.ndarray, mean: np.ndarray, cov: np.ndarray
                ) -> None:
        """Recompute the cached entries ``flat`` (K,) after their landmarks' update: robot poses
        (K, 3), landmark means (K, 2) and covariances (K, 2, 2)."""
        z_hat = expected_measurement(pose, mean, self.offset)
        H = mm.jacobian_landmark(pose, mean, self.offset)
        i00, i01, i11, log_norm = self._gaussian(*measurement_covariance_entries(H, cov, self.Q))
        self.z_range.reshape(-1)[flat] = z_hat[:, 0]
        self.z_bearing.reshape(-1)[flat] = z_hat[:, 1]
        self.inv00.reshape(-1)[flat] = i00
        self.inv01.reshape(-1)[flat] = i01
        self.inv11.reshape(-1)[flat] = i11
        self.log_norm.reshape(-1)[flat] = log_norm  # these slots are candidates
