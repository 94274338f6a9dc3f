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
   ``EstimatorParams.from_log`` uses ``estimators.params.equivalent_min_likelihood`` (the density of
   N(0, Q) on a fixed probability contour), so the threshold means the same in any unit and at
   any noise level; the Lego log keeps the lecture's 0.001.
   ``params.assignment`` says how the step's observations share the landmarks:
   - "sequential" (the lecture's order, above): each observation decided alone, so two
     observations of one step may update the same landmark.
   - "exclusive" (default): every observation scored against the particle's map at the step's
     start, (P, n, U), and the step assigned per particle under mutual exclusion
     (``estimators.association.assign_exclusive``: the most accepted pairings with no landmark
     taken twice, then the best total score; vectorised over the particles). A displaced
     observation (its acceptable landmarks all went to other observations) is dropped: no
     update and no new landmark (it would duplicate a mapped one), and the weight factor
     min_likelihood, the density of an observation no landmark explains -- as for a new
     landmark, so that every particle weighs each observation once with a density, whatever
     it does with it (a factor of 1 would depend on the units and favour particles that
     displace observations). The updates then follow in observation order.
   ``params.outlier_probability`` (None: off): an update whose NIS dz^T Ql^-1 dz exceeds the
   chi-square(2) quantile of this probability is refused (no update, no new landmark, weight
   min_likelihood), in oracle steps too.
   After the observations, landmarks with a counter below 0 are removed (and, with
   ``track_confirmation``, tentative landmarks that can no longer be confirmed: the shared
   policy of ``estimators/landmarks.py``; tentative landmarks are candidates of the
   association but not in the reported map).
3. weights are kept in log space and normalised with log-sum-exp; the particles are resampled
   (``params.resampling``) when N_eff / N < ``params.resample_threshold`` (1.0: every step).

History: per step the particles' poses before resampling, the resampling ancestor indices and the
landmark ids each particle chose, so that :meth:`FastSLAM.finish` recovers the best particle's
whole path and association sequence by walking back its ancestry (no path copying per step).

``params.kernel``: "numba" (default) runs the correction and resampling's gather in the compiled
kernels of ``fastslam/kernel.py`` (:meth:`FastSLAM._correct_compiled`), "numpy" the vectorised
path of this module, the kernels' reference: the same numbers to round-off, the same decisions.
On a large map the compiled step works on the slots near the sensors only (the slot grid,
``fastslam/slot_grid.py``), and the resampling after it defers the landmarks' copy to the steps
that touch them (``fastslam/particles.py``).

``params.record_updates`` (default False) keeps every landmark EKF
update (prior, pose, z, posterior) for :mod:`fastslam.validate` (``finish().info["updates"]``);
``initial_capacity`` (int, default 8) landmark slots per particle before the first doubling.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from estimators.association import (
    NEW_LANDMARK,
    assign_exclusive,
    chi2_gate,
    choose_landmark,
    likelihood_contour,
)
from estimators.base import Estimate, Estimator, FinalEstimate, StepAssociations
from estimators.landmarks import KEEP_ALL, STATE_SIZE, policy_of
from estimators.models import circular_mean, wrap_angle
from estimators.models import measurement as mm
from estimators.params import FastSLAMParams

from .landmark_ekf import (
    ekf_update_stacked,
    jacobian_and_measurement_covariance,
    new_landmark_entries,
)
from .particles import ParticleSet
from .resampling import effective_sample_size, resampler
from .slot_grid import (
    SlotGrid,
    candidate_radius,
    largest_eigenvalue,
    max_landmark_variance,
)

ASSOCIATIONS = ("likelihood", "mahalanobis")
# The compiled correction queries the slot grid (fastslam/slot_grid.py) once the map has this
# many used slots; below it, scoring every slot costs less than the query.
GRID_MIN_SLOTS = 64
# ... and works on the slots the query returns when they are at most this share of the used
# ones; above it, gathering them and storing them back costs more than scoring every slot in
# place (Victoria Park, whose sensor sees about half of a map of 60-100 slots: at 1 000
# particles the whole log takes twice as long on the grid's candidates).
GRID_MAX_SHARE = 0.5
# ... and builds it again, with cells of the step's radius, when the radius exceeds its cells
# this many times.
GRID_REBUILD_RATIO = 4.0
NEW = -1  # the "start a new landmark" choice in the association diversity


class FastSLAM(Estimator):
    """FastSLAM 1.0 over ``params.particles`` particles (see the module docstring)."""

    name = "fastslam"

    def __init__(self, params: FastSLAMParams, rng: np.random.Generator) -> None:
        super().__init__(params, rng)
        P = int(params.particles)
        if P < 1:
            raise ValueError(f"FastSLAM needs at least one particle, got {P}")
        if params.association not in ASSOCIATIONS:
            raise ValueError(f"unknown association {params.association!r}; known: {ASSOCIATIONS}")
        self._resample = resampler(params.resampling)
        self.policy = policy_of(params)
        start = np.asarray(params.start_pose, dtype=float)
        # Particles start spread by the start covariance (the Lego log's is tiny).
        L = np.linalg.cholesky(np.asarray(params.start_cov, dtype=float))
        poses = start + rng.standard_normal((P, 3)) @ L.T
        poses[:, 2] = wrap_angle(poses[:, 2])
        capacity = params.initial_capacity
        self.ps = ParticleSet.create(poses, capacity=max(capacity, 1))
        self._Q = params.sensor.Q
        self._offset = float(params.sensor.offset)
        self._rows = np.arange(P)
        self._log_min_lik = float(np.log(params.min_likelihood))
        self._gate = np.inf
        if params.association == "mahalanobis":
            self._gate = chi2_gate(params.gate_probability)
        self._exclusive = params.assignment == "exclusive"
        self._outlier_gate = (np.inf if params.outlier_probability is None
                              else chi2_gate(params.outlier_probability))
        # the gate the landmark step applies to the NIS of each update (FastSLAM 2.0 gates in its
        # proposal instead, on the pose-inclusive covariance)
        self._update_gate = self._outlier_gate
        self._record = params.record_updates
        self._recorded: list[dict[str, np.ndarray]] = []
        # The compiled kernel (fastslam/kernel.py) in place of the numpy correction; the buffer
        # of its score planes is kept between steps (a fresh one costs page faults).
        self._compiled = params.kernel == "numba"
        if self._compiled:
            from . import kernel  # numba loads only where the kernel is used

            kernel.warm_up()  # here, not in a step that the runner times
        self._q = np.ascontiguousarray(self._Q, dtype=float).reshape(4)
        # choose_landmark's threshold, computed as it computes it (math.log, not np.log)
        self._accept_log = math.log(params.min_likelihood)
        self._scratch = np.empty(0)
        # The slot grid of the compiled correction (None until the map is large enough, after
        # a step whose radius is 0 or unbounded, and after an oracle step changed the
        # landmarks), and the squared distance beyond which no observation accepts a landmark
        # (fastslam/slot_grid.py; FastSLAM 2.0's acceptance on its pose-inclusive scores): the
        # Mahalanobis gate, or the likelihood rule's contour (Ql >= Q).
        self._grid: SlotGrid | None = None
        self._d2_max = (likelihood_contour(params.min_likelihood, self._Q)
                        if params.association == "likelihood" else float(self._gate))
        # particle-steps whose observations contested a landmark (the kernel's exclusive
        # assignment solved them)
        self._contested = 0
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
        if self._compiled:
            return self._correct_compiled(z)
        ps = self.ps
        P, n = ps.num_particles, len(z)
        cache = _StepCache(ps, self._Q, self._offset)
        self._decrement_visible(cache)
        chosen = np.full((n, P), -1, dtype=np.int64)
        new = np.zeros((n, P), dtype=bool)
        nis = np.full((n, P), np.nan)
        U = cache.size
        row_start = self._rows * U  # flat index of (particle, slot 0) in the cache
        id_start = self._rows * ps.capacity  # and in the particle set
        plan = self._plan(z, cache) if U else None
        for i in range(n):
            lid = self._obs_seen + i  # the id of a landmark started from this observation
            if U == 0:  # no landmark anywhere yet
                is_new = np.ones(P, dtype=bool)
                factor = self._log_min_lik
                ids = lid
            else:
                _, _, d2, loglik = cache.score(z[i])
                if plan is None:
                    choice, dropped = self._choose(i, d2, loglik, cache), None
                else:
                    choice, dropped = plan[0][i], plan[1][i]
                paired = choice != NEW_LANDMARK
                best = np.maximum(choice, 0)  # any slot for a new one: its values go unused
                flat = row_start + best
                if np.isfinite(self._update_gate):  # the outlier gate on the update's NIS
                    refused = paired & (d2.ravel()[flat] > self._update_gate)
                    paired &= ~refused
                    dropped = refused if dropped is None else dropped | refused
                is_new = ~paired if dropped is None else ~paired & ~dropped
                factor = self._weight_factor(i, ~paired, loglik.ravel()[flat])
                ids = np.where(paired, ps.ids.reshape(-1)[id_start + best],
                               lid if dropped is None else np.where(dropped, NEW, lid))
                upd = np.flatnonzero(paired)
                if len(upd):
                    f = flat[upd]
                    g = cache.update_inputs(f)
                    post = self._update_slots(upd, best[upd], z[i], g[U_DZ], g[U_HQ], g[U_LM])
                    # the cache is not scored again after the last observation
                    cache.store(f, upd, post, refresh=i + 1 < n)
                    nis[i, upd] = g[U_D2]
            ps.log_weights += factor
            chosen[i] = ids
            new[i] = is_new
        cache.write_back(ps)
        self._start_landmarks(z, new, cache.sensor)
        return self._finish_step(z, chosen, new, nis)

    def _correct_compiled(self, z: np.ndarray) -> StepAssociations:
        """:meth:`correct` through the numba kernels (``fastslam/kernel.py``): the score
        planes, the association (the exclusive assignment included), the landmark EKF updates,
        the landmark policy's events, the weights and the new landmarks in loops over the
        particles; the step's end (:meth:`_finish_step`) is shared with the numpy path."""
        from . import kernel as kn  # numba loads only where the kernel is used

        z = np.ascontiguousarray(z)
        ps = self.ps
        P, n = ps.num_particles, len(z)
        sensor = _sensor_planes(ps.poses, self._offset)
        # The slots the step can touch (fastslam/slot_grid.py), gathered into compact arrays
        # that the kernels work on in place of the whole set; None: all used slots.
        slots = self._candidate_slots(z, sensor)
        if slots is None:
            lm, active, ids, tracks, U = ps.lm, ps.active, ps.ids, ps.tracks, ps.used
        else:
            lm, active, ids, tracks = ps.gather(slots)
            U = len(slots)
        if self._scratch.size < P * U * kn.NS:
            self._scratch = np.empty(P * max(U, ps.capacity) * kn.NS)
        planes = self._scratch[:P * U * kn.NS].reshape(kn.NS, P, U)
        policy, sensor_model = self.policy, self.params.sensor
        if U:
            kn.score_planes(sensor, lm, active, kn.landmark_directions(sensor, lm, U),
                            self._q, float(sensor_model.fov_min), float(sensor_model.fov_max),
                            float(sensor_model.max_range), policy.needs_visibility,
                            policy.expected_delta, tracks, planes)
            kn.finish_log_norm(planes)

        chosen = np.empty((n, P), dtype=np.int64)
        new = np.empty((n, P), dtype=bool)
        nis = np.full((n, P), np.nan)
        updated = np.empty((n, P), dtype=np.int64)
        shape = (n, 6, P) if self._record else (0, 6, 0)
        prior, post = np.empty(shape), np.empty(shape)
        self._contested += kn.correct_particles(
            planes, sensor, lm, active, ids, tracks, ps.log_weights, z,
            self._obs_seen, self._exclusive and n >= 2 and U > 0,
            self.params.association == "likelihood", self._accept_log, self._gate,
            float(self._update_gate), self._log_min_lik, self._q, policy.observed_delta, chosen,
            new, nis, updated, self._record, prior, post)
        if self._record:
            for i in range(n):
                rows = np.flatnonzero(updated[i] >= 0)
                if len(rows):
                    self._recorded.append({
                        "pose": ps.poses[rows], "prior_mean": prior[i, 0:2, rows].copy(),
                        "prior_cov": prior[i, 2:6, rows].reshape(-1, 2, 2).copy(),
                        "z": np.broadcast_to(z[i], (len(rows), 2)).copy(),
                        "mean": post[i, 0:2, rows].copy(),
                        "cov": post[i, 2:6, rows].reshape(-1, 2, 2).copy()})

        if slots is not None:  # the kernels wrote the landmarks and their policy state
            ps.scatter(slots, lm, active, ids, tracks)
        if slots is not None and n:
            # the candidates listed in exactly the cells they now lie in (a step without
            # observations moves no landmark)
            self._grid.refresh(lm, active, slots)
        elif self._grid is not None and n:
            # every slot scored, the grid kept: the landmarks the step moved listed in their
            # new cells (elsewhere the listings stand: a slot still listed in a cell its
            # landmarks left is one candidate more, until a step refreshes it)
            moved = np.unique(updated[updated >= 0] % lm.shape[2])
            if len(moved):
                self._grid.refresh(np.ascontiguousarray(lm[:, :, moved]),
                                   np.ascontiguousarray(active[:, moved]), moved)

        started = np.empty(n * P, dtype=np.int64)
        if new.any():
            ps.prepare_starts()  # the first free slots are those of the resampled particles
        while (count := kn.start_landmarks(sensor, *ps.raw[:3], z, new, self._obs_seen,
                                           self._q, started)) < 0:
            short = -count
            while short > 0:  # doubling, as ParticleSet.nth_free_slots grows
                short -= ps.capacity
                ps.grow()
        if count:
            f = started[:count]
            M = ps.capacity
            rows, new_slots = f // M, f % M
            all_lm, _, _, all_tracks = ps.raw
            all_tracks[rows, new_slots] = self.policy.started(count)
            ps.used = max(ps.used, int(new_slots.max()) + 1)
            self._created += count
            if self._grid is not None:
                e = all_lm[:, rows, new_slots]
                self._grid.add(e[0], e[1], new_slots, largest_eigenvalue(e[2], e[3], e[5]))
                if slots is not None:
                    slots = np.union1d(slots, new_slots)
        return self._finish_step(z, chosen, new, nis, touched=slots)

    def _candidate_slots(self, z: np.ndarray, sensor: np.ndarray) -> np.ndarray | None:
        """The sorted slots whose landmarks this step can associate or count as expected, from
        the slot grid (``fastslam/slot_grid.py``); None for all used slots: a map of fewer
        than GRID_MIN_SLOTS slots, no finite positive radius (the grid is dropped), or more
        candidates than GRID_MAX_SHARE of the used slots (the grid is kept)."""
        ps = self.ps
        grid = self._grid
        radius = math.nan
        if ps.used >= GRID_MIN_SLOTS:
            max_var = (grid.max_variance if grid is not None
                       else max_landmark_variance(ps.lm, ps.active, ps.used))
            radius = candidate_radius(
                float(z[:, 0].max()) if len(z) else 0.0,
                float(self.params.sensor.max_range) if self.policy.needs_visibility else 0.0,
                self._d2_max, max_var, float(self._Q[0, 0]))
        if not (0.0 < radius < math.inf):
            # a small map, an unbounded radius, or one of 0 (nothing acceptable, nothing
            # counted as expected): every used slot, and no grid, which would miss the moves
            self._grid = None
            return None
        if grid is None or radius > GRID_REBUILD_RATIO * grid.cell:
            # cells of about the radius: a query meets a few cells, not hundreds
            grid = self._grid = SlotGrid(radius)
            grid.build(ps.lm, ps.active, ps.used, max_var)
        slots = grid.query(float(sensor[0].min()) - radius, float(sensor[0].max()) + radius,
                           float(sensor[1].min()) - radius, float(sensor[1].max()) + radius,
                           ps.used)
        # many candidates: every slot, with the grid kept (the step lists what it moves)
        return None if len(slots) > GRID_MAX_SHARE * ps.used else slots

    def _plan(self, z: np.ndarray, cache: _StepCache) -> tuple[np.ndarray, np.ndarray] | None:
        """The step's associations decided before any update, or None to decide each
        observation in turn with :meth:`_choose` ("sequential": the lecture's order).

        "exclusive": every observation of z (n, 2) scored against every slot of the step cache
        (the particle's map at the step's start, Ql = H Sigma H^T + Q), (P, n, U), and the step
        assigned per particle under mutual exclusion (``estimators.association.assign_exclusive``
        with the association rule and threshold of :meth:`_choose`). Returns choice (n, P), the
        slot of each observation (NEW_LANDMARK: none), and dropped (n, P): displaced
        observations, whose acceptable landmarks all went to others; they neither update nor
        start a landmark."""
        if not self._exclusive or len(z) < 2:
            return None
        likelihood = self.params.association == "likelihood"
        d2s, lls = [], []
        for zi in z:
            _, _, d2, loglik = cache.score(zi)
            d2s.append(d2 if likelihood else np.where(cache.candidates, d2, np.inf))
            lls.append(loglik.copy())
        got = assign_exclusive(np.stack(lls, axis=1), np.stack(d2s, axis=1),
                               self.params.association, self.params.min_likelihood, self._gate)
        return got.landmark.T, got.displaced.T

    def _choose(self, i: int, d2: np.ndarray, loglik: np.ndarray, cache: _StepCache
                ) -> np.ndarray:
        """The landmark slot (P,) each particle associates observation i with, NEW_LANDMARK (-1)
        for a new one. d2, loglik (P, U): the squared Mahalanobis distance and log likelihood of
        the observation against every slot of the step cache (with Ql = H Sigma H^T + Q)."""
        # the shared rule (estimators/association.py); non-candidates have a log likelihood of
        # -inf, and their distance is masked to +inf
        likelihood = self.params.association == "likelihood"
        return choose_landmark(
            loglik, d2 if likelihood else np.where(cache.candidates, d2, np.inf),
            self.params.association, self.params.min_likelihood, self._gate)

    def _weight_factor(self, i: int, unexplained: np.ndarray, best_ll: np.ndarray
                       ) -> np.ndarray:
        """The log weight factor (P,) of observation i: log min_likelihood where no landmark
        explains it (``unexplained`` (P,): a new landmark, a displaced observation or an update
        the outlier gate refused), else best_ll (P,), the chosen landmark's log likelihood
        N(z - h; 0, Ql)."""
        # Every particle weighs the observation once, with a density: min_likelihood is the
        # density the filter gives an observation that no mapped landmark explains, whatever
        # then happens to it. A factor of 1 for a dropped observation would depend on the units
        # and would favour particles whose maps crowd landmarks together (more displacements).
        return np.where(unexplained, self._log_min_lik, best_ll)

    def _known_weight_factor(self, i: int, rows: np.ndarray, loglik: np.ndarray) -> np.ndarray:
        """The log weight factor of observation i in an oracle step for the particles ``rows``
        (K,) that update its landmark: loglik (K,), the landmark's log N(z - h; 0, Ql)."""
        return loglik

    def _refused_known(self, i: int, rows: np.ndarray, d2: np.ndarray) -> np.ndarray:
        """Which of the oracle updates of observation i in particles ``rows`` (K,) the outlier
        gate refuses: d2 (K,), the NIS dz^T Ql^-1 dz, beyond the gate."""
        return d2 > self._outlier_gate

    def _start_landmarks(self, z: np.ndarray, new: np.ndarray, sensor: np.ndarray) -> None:
        """Start the step's new landmarks all at once: observation i (of z (n, 2)) starts one in
        particle p where new[i, p] (n, P). A landmark started in a step is no candidate for the
        step's other observations, so this equals starting each one as its observation is
        taken: a particle's new landmarks take its first free slots in observation order.
        sensor (3, P): sensor x, y and heading of each particle. The weights are not touched."""
        obs, rows = np.nonzero(new)  # observation-major, as taken in the loop
        if len(rows) == 0:
            return
        ps = self.ps
        rank = (np.cumsum(new, axis=0) - 1)[obs, rows]  # the particle's how-many-th this step
        slots = ps.nth_free_slots(rows, rank)
        f = rows * ps.capacity + slots
        e = np.empty((6, len(rows)))
        zs = z[obs]
        for row, value in zip(e, new_landmark_entries(*sensor[:, rows], zs[:, 0], zs[:, 1],
                                                      self._Q), strict=True):
            row[...] = value
        ps.set_entries(f, e)
        self._created += len(rows)
        ps.tracks.reshape(-1, STATE_SIZE)[f] = self.policy.started(len(f))
        ps.active.reshape(-1)[f] = True
        ps.ids.reshape(-1)[f] = self._obs_seen + obs

    def correct_known(self, z: np.ndarray, truth_ids: np.ndarray) -> StepAssociations:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        truth_ids = np.asarray(truth_ids, dtype=int).reshape(-1)
        ps = self.ps
        P, n = ps.num_particles, len(z)
        self.policy = KEEP_ALL   # oracle runs confirm and prune nothing (estimators/landmarks.py)
        self._grid = None        # the slot grid follows the compiled correction only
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
                d2 = mm.mahalanobis_squared(dz, Ql)
                refused = self._refused_known(i, upd, d2)
                if refused.any():  # a gross outlier: no update, the weight of "unexplained"
                    ps.log_weights[upd[refused]] += self._log_min_lik
                    keep = ~refused
                    upd, slots, dz, Ql, d2 = upd[keep], slots[keep], dz[keep], Ql[keep], d2[keep]
                if len(upd):
                    self._ekf_rows(upd, slots, z[i], dz)
                    ps.log_weights[upd] += self._known_weight_factor(
                        i, upd, mm.gaussian_log_likelihood(dz, Ql))
                    nis[i, upd] = d2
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

    def _decrement_visible(self, cache: _StepCache) -> None:
        """Existence counters: -1 for every landmark expected inside the field of view (the
        expected measurements come from the step cache)."""
        U = cache.size
        if not self.policy.needs_visibility or U == 0:
            return
        visible = self.params.sensor.sees(cache.e[ZR], cache.e[ZB]) & cache.candidates
        self.policy.expected(self.ps.tracks, visible, where=(slice(None), slice(0, U)))

    def _ekf_rows(self, rows: np.ndarray, slots: np.ndarray, z: np.ndarray, dz: np.ndarray
                  ) -> None:
        """EKF-update (and store) landmark ``slots`` (K,) of particles ``rows`` (K,) with z (2,)
        and +2 on their counters; dz (K, 2) = z - z_hat (bearing wrapped). H and Ql are
        evaluated here."""
        ps = self.ps
        f = rows * ps.capacity + slots
        prior = ps.entries_at(f)
        sensor = _sensor_planes(ps.poses[rows], self._offset)
        e = _score_entries(sensor, prior, self._Q)
        ps.set_entries(f, self._update_slots(rows, slots, z, dz.T, e[H00:Q11 + 1], prior))

    def _update_slots(self, rows: np.ndarray, slots: np.ndarray, z: np.ndarray,
                      dz: np.ndarray, hq: np.ndarray, prior: np.ndarray) -> np.ndarray:
        """EKF-update landmark ``slots`` (K,) of particles ``rows`` (K,) with z (2,), residual
        dz (2, K) (range, bearing), and +2 on their counters. hq (8, K): the entries of H (4) and
        of Ql = H Sigma H^T + Q (4) at the prior; prior (6, K): the landmark entries (mean x,
        mean y, Sigma00, Sigma01, Sigma10, Sigma11). Returns the posterior entries (6, K); the
        caller stores them."""
        ps = self.ps
        f = rows * ps.capacity + slots  # flat (particle, slot) index: one fancy index, not two
        post = np.empty_like(prior)
        K = len(rows)
        ekf_update_stacked(prior[0:2], prior[2:6].reshape(2, 2, K), hq[0:4].reshape(2, 2, K),
                           hq[4:8].reshape(2, 2, K), dz, out=post)
        self.policy.observed(ps.tracks, f, unique=True)
        if self._record:
            self._recorded.append({"pose": ps.poses[rows], "prior_mean": prior[0:2].T.copy(),
                                   "prior_cov": prior[2:6].T.reshape(-1, 2, 2).copy(),
                                   "z": np.broadcast_to(z, (len(rows), 2)).copy(),
                                   "mean": post[0:2].T.copy(),
                                   "cov": post[2:6].T.reshape(-1, 2, 2).copy()})
        return post

    def _apply_new(self, rows: np.ndarray, z: np.ndarray, obs: int,
                   sensor: np.ndarray | None = None) -> np.ndarray:
        """Start a landmark from the step's observation ``obs``, z (2,), in each particle of
        ``rows`` (K,); weight min_likelihood. ``sensor`` (3, P): sensor x, y and robot heading
        of every particle, if already computed. Returns the new landmark ids (K,)."""
        ps = self.ps
        if len(rows) == 0:
            return np.zeros(0, dtype=np.int64)
        slots = ps.free_slots(rows)
        f = rows * ps.capacity + slots
        s = sensor[:, rows] if sensor is not None else _sensor_planes(ps.poses[rows],
                                                                      self._offset)
        e = np.empty((6, len(rows)))
        for row, value in zip(e, new_landmark_entries(*s, z[0], z[1], self._Q), strict=True):
            row[...] = value
        ps.set_entries(f, e)
        lid = self._obs_seen + obs
        self._created += len(rows)
        ps.tracks.reshape(-1, STATE_SIZE)[f] = self.policy.started(len(f))
        ps.active.reshape(-1)[f] = True
        ps.ids.reshape(-1)[f] = lid
        ps.log_weights[rows] += self._log_min_lik
        return np.full(len(rows), lid, dtype=np.int64)

    def _finish_step(self, z: np.ndarray, chosen: np.ndarray, new: np.ndarray, nis: np.ndarray,
                     touched: np.ndarray | None = None) -> StepAssociations:
        """The step's end: pruning, normalisation, the best particle, resampling. touched: the
        only slots whose landmark policy state the step changed (None: any), the only ones a
        prune can then remove."""
        ps = self.ps
        P, n = ps.num_particles, len(z)
        self._obs_seen += n
        if self.policy.needs_visibility and ps.used:
            U = ps.used
            if touched is None:
                active, ids, tracks = ps.active, ps.ids, ps.tracks
                gone = active[:, :U] & self.policy.removed(tracks[:, :U])
                if gone.any():  # most steps remove nothing
                    active[:, :U] &= ~gone
                    ids[:, :U][gone] = -1
            else:  # only the touched columns are current in a deferred set
                _, active, ids, tracks = ps.raw
                gone = active[:, touched] & self.policy.removed(tracks[:, touched])
                if gone.any():
                    active[:, touched] &= ~gone
                    ids[:, touched] = np.where(gone, -1, ids[:, touched])
            # New landmarks take the first free slot, so the used columns stay compact.
            ps.shrink_used()
        ps.normalise()
        lw = ps.log_weights
        # Highest weight; on a tie (e.g. a step without observations) keep the previous best.
        best = self._best if lw[self._best] >= lw.max() else int(np.argmax(lw))
        self._last_best = best
        self._map = ps.landmarks_of(best, self.policy.reported)
        w = ps.weights()
        choices, top_share = _diversity(np.where(new, NEW, chosen), w)

        self._pose_hist.append(ps.poses.copy())
        self._parent_hist.append(self._pending_parent)
        self._choice_hist.append(chosen.astype(np.int32))

        threshold = self.params.resample_threshold
        if threshold >= 1.0 or effective_sample_size(w) / P < threshold:
            index = self._resample(w, self.rng)
            # After a step that touched only the slots near the sensors, the landmarks' copy
            # waits for the steps that touch them (fastslam/particles.py).
            ps.take(index, compiled=self._compiled, defer=touched is not None)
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
        """Every landmark EKF update made (needs ``record_updates=True``):
        pose (U, 3), z (U, 2), prior_mean (U, 2), prior_cov (U, 2, 2), mean (U, 2), cov (U, 2, 2)."""
        if not self._record:
            raise RuntimeError("updates were not recorded: use record_updates=True")
        keys = ("pose", "z", "prior_mean", "prior_cov", "mean", "cov")
        if not self._recorded:
            shapes = {"pose": (0, 3), "z": (0, 2), "prior_mean": (0, 2), "prior_cov": (0, 2, 2),
                      "mean": (0, 2), "cov": (0, 2, 2)}
            return {k: np.zeros(shapes[k]) for k in keys}
        return {k: np.concatenate([r[k] for r in self._recorded]) for k in keys}


def _sensor_planes(poses: np.ndarray, offset: float) -> np.ndarray:
    """Sensor x, y (``measurement.sensor_position``) and robot heading of poses (K, 3): (3, K)."""
    out = np.empty((3, len(poses)))
    out[0:2] = mm.sensor_position(poses, offset).T
    out[2] = poses[:, 2]
    return out


# Planes of the step cache (see _StepCache): first those of _score_entries ...
ZR, ZB, H00, H01, H10, H11, Q00, Q01, Q10, Q11, I00, I01X2, I11, LOG_NORM = range(14)
N_PLANES = 14
# ... then the landmark entries (mean x, mean y, Sigma00, Sigma01, Sigma10, Sigma11) ...
LM = 14
# ... and the last score: residual (range, bearing), squared distance, log likelihood.
DR, DB, D2, LL = 20, 21, 22, 23
N_CACHE = 24
# What an update reads (_StepCache.update_inputs), and where in the result.
_UPDATE_PLANES = np.r_[H00:Q11 + 1, LM:LM + 6, DR:D2 + 1]
U_HQ, U_LM, U_DZ, U_D2 = slice(0, 8), slice(8, 14), slice(14, 16), 16


def _score_entries(sensor: np.ndarray, lm: np.ndarray, Q: np.ndarray,
                   out: np.ndarray | None = None) -> np.ndarray:
    """Everything the correction needs of (pose, landmark) pairs, as the N_PLANES planes of
    _StepCache: expected range and bearing, the entries of H = dh/dlandmark, of Ql = H Sigma H^T
    + Q (symmetric: Q10 = Q01) and of Ql^-1 (00, 2 x 01, 11), and log_norm = -log(2 pi)
    - log(det Ql) / 2. sensor (3, ...): sensor x, y and robot heading; lm (6, ...): landmark entries (mean x,
    mean y, Sigma00, Sigma01, Sigma10, Sigma11); Q (2, 2). Returns (N_PLANES, ...), written
    into ``out`` if given."""
    if out is None:
        out = np.empty((N_PLANES, *np.broadcast_shapes(sensor.shape[1:], lm.shape[1:])))
    mm.measurement_entries(*sensor, lm[0], lm[1], out=out[ZR:H11 + 1])
    q00, q01, q10, q11 = out[Q00:Q11 + 1]
    # Sigma is symmetric (every update and every new landmark symmetrises it)
    mm.landmark_covariance_entries(out[ZR], out[H00], out[H01], lm[2], lm[3], lm[5], Q,
                                   out=(q00, q01, q11))
    q10[...] = q01
    b = q01
    det = q00 * q11 - b * b
    np.divide(q11, det, out=out[I00])
    np.multiply(-b / det, 2.0, out=out[I01X2])
    np.divide(q00, det, out=out[I11])
    ln = out[LOG_NORM]
    np.log(det, out=ln)
    ln *= 0.5
    np.subtract(-np.log(2.0 * np.pi), ln, out=ln)
    return out


class _StepCache:
    """Per-step quantities of every (particle, landmark slot) that existed at the start of the
    step: the correction's poses do not change, so they are computed once per step and
    refreshed only where an update changed a landmark.

    e (N_CACHE, P, U): for each (particle, slot) the planes listed in ``_score_entries`` (ZR,
    ZB, H00..H11, Q00..Q11, I00, I01X2, I11, LOG_NORM), the landmark's entries (LM..LM+5; the
    step's updates land here and ``write_back`` stores them in the particle set) and the last
    score (DR, DB, D2, LL). For a slot that is no candidate LOG_NORM is -inf. The flat index of
    (particle p, slot s) is p U + s. candidates (P, U) bool; sensor (3, P): sensor x, y and
    heading of each particle.
    """

    def __init__(self, ps: ParticleSet, Q: np.ndarray, offset: float) -> None:
        self.Q = np.asarray(Q, dtype=float)
        P, U = ps.num_particles, ps.used
        self.size = U
        self.candidates = ps.active[:, :U].copy()
        self.sensor = _sensor_planes(ps.poses, offset)
        self.e = np.empty((N_CACHE, P, U))
        if U:
            # Contiguous (P, U) inputs: numpy's elementwise loops then run over all P U entries
            # at once instead of P rows of U (several times faster for few slots).
            sensor = np.repeat(self.sensor, U, axis=1).reshape(3, P, U)
            lm = self.e[LM:LM + 6]
            lm[...] = ps.lm[:, :, :U]
            # Empty slots hold stale or initial values; one that happens to sit on the sensor
            # would give inf / NaN here. Their log norm of -inf makes every score -inf (or NaN,
            # which the association treats as impossible).
            with np.errstate(divide="ignore", invalid="ignore"):
                _score_entries(sensor, lm, self.Q, out=self.e[:N_PLANES])
            off = np.flatnonzero(~self.candidates)  # flat indices: faster than boolean masks
            self.e[LOG_NORM].reshape(-1)[off] = -np.inf
        self._plane = (np.arange(N_CACHE) * (P * U))[:, None]

    def score(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For one observation z (2,) against every slot, each (P, U): the residual z - z_hat
        (range, bearing wrapped as in ``measurement_residual``), the squared Mahalanobis distance
        and the log likelihood (-inf for non-candidates). The arrays are the planes DR, DB, D2,
        LL, overwritten by the next call."""
        e = self.e
        dr, db, d2, ll = e[DR], e[DB], e[D2], e[LL]
        np.subtract(z[0], e[ZR], out=dr)
        wrap_angle(np.subtract(z[1], e[ZB], out=db), out=db)
        # d2 = (inv00 dr + 2 inv01 db) dr + inv11 db db, in this order
        np.multiply(e[I00], dr, out=d2)
        np.multiply(e[I01X2], db, out=ll)
        d2 += ll
        d2 *= dr
        np.multiply(e[I11], db, out=ll)
        ll *= db
        d2 += ll
        np.multiply(d2, 0.5, out=ll)
        np.subtract(e[LOG_NORM], ll, out=ll)
        return dr, db, d2, ll

    def planes_at(self, flat: np.ndarray) -> np.ndarray:
        """The score planes and landmark entries (planes ZR .. LM + 5, (LM + 6, K)) of the slots
        at the flat indices (K,), in one gather."""
        return self.e.reshape(-1).take(flat + self._plane[:LM + 6])

    def update_inputs(self, flat: np.ndarray) -> np.ndarray:
        """What an update of the slots at the flat indices (K,) needs, in one gather: (17, K),
        rows U_HQ (H and Ql entries), U_LM (landmark entries), U_DZ (the last score's residual)
        and U_D2 (its squared distance)."""
        return self.e.reshape(-1).take(flat + self._plane[_UPDATE_PLANES])

    def store(self, flat: np.ndarray, rows: np.ndarray, post: np.ndarray, refresh: bool = True
              ) -> None:
        """Store the updated landmark entries post (6, K) (mean x, mean y, Sigma00, Sigma01,
        Sigma10, Sigma11) of the slots ``flat`` (K,) of particles ``rows`` (K,) and, with
        ``refresh``, recompute their score planes. These slots are candidates: no masking."""
        if not refresh:
            self.e.reshape(-1)[flat + self._plane[LM:LM + 6]] = post
            return
        new = np.empty((LM + 6, len(flat)))
        _score_entries(self.sensor[:, rows], post, self.Q, out=new[:N_PLANES])
        new[LM:] = post
        self.e.reshape(-1)[flat + self._plane[:LM + 6]] = new

    def write_back(self, ps: ParticleSet) -> None:
        """Store the step's updated landmarks in the particle set."""
        if self.size:
            ps.lm[:, :, :self.size] = self.e[LM:LM + 6]


def _diversity(values: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Association diversity of a step: values (n, P) the choice of every particle for each
    observation (NEW for "new"), w (P,) the normalised weights. Returns, each (n,), the number
    of distinct choices and the weight share of the most common one (summed per choice in
    particle order, as np.bincount does)."""
    n, P = values.shape
    if n == 0:
        return np.zeros(0), np.zeros(0)
    lo = values.min(axis=1)
    R = int((values.max(axis=1) - lo).max()) + 1
    if R > 4 * P:
        # choices spread over a wide id range (clutter's landmarks): each observation's ids
        # ranked among its own (at most P distinct), then binned as below
        order = np.argsort(values, axis=1, kind="stable")
        ranked = np.take_along_axis(values, order, axis=1)
        step = np.ones((n, P), dtype=np.int64)
        step[:, 0] = 0
        step[:, 1:] = ranked[:, 1:] != ranked[:, :-1]
        rank = np.empty((n, P), dtype=np.int64)
        np.put_along_axis(rank, order, np.cumsum(step, axis=1), axis=1)
        values, lo, R = rank, np.zeros(n, dtype=np.int64), P
    # ids are small ints: one bin per id in a window of R per observation, all in one bincount
    label = (values - (lo - np.arange(n) * R)[:, None]).ravel()
    share = np.bincount(label, weights=np.tile(w, n), minlength=n * R).reshape(n, R)
    count = np.bincount(label, minlength=n * R).reshape(n, R)
    return np.count_nonzero(count, axis=1).astype(float), share.max(axis=1)
