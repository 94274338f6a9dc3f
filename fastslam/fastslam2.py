"""FastSLAM 2.0: FastSLAM 1.0 with the measurement in the proposal, vectorised over particles.

Montemerlo, Thrun, Koller, Wegbreit, "FastSLAM 2.0", IJCAI 2003; Probabilistic Robotics table 13.3.
Everything but the proposal and the weight is FastSLAM 1.0's (:class:`fastslam.estimator.FastSLAM`):
the particle set, the landmark EKFs, the association rule, the existence counters, the
resampling, the ancestry and the diversity records.

Notation (per particle; shapes without the particle axis P):
    x_{t-1} (3,)  the particle's pose before the step; u (k,) the step's control
    x_hat   (3,)  the predicted pose g(x_{t-1}, u)
    R_t     (3, 3) the motion noise in pose space, V M V^T with V = dg/du (3, k) at (x_{t-1}, u)
                  and M (k, k) the control covariance (``motion.jacobian_control`` and
                  ``motion.control_covariance``; rank 2 for the differential drive, and 0 when
                  the robot stands still)
    mu_x (3,), Sigma_x (3, 3)  the proposal's mean and covariance
    H_x (2, 3) = dh/dx, H_m (2, 2) = dh/dm at (mu_x, mu_m); Sigma_m (2, 2) a landmark's covariance
    S (2, 2) = Q + H_m Sigma_m H_m^T;  L (2, 2) = H_x Sigma_x H_x^T + S

Step t:
1. predict: x_hat and R_t of every particle; each particle also draws FastSLAM 1.0's motion
   sample (its own control from N(u, M), then ``motion.move``), the pose of a particle for which
   no observation of the step finds a landmark (the book's "x_t ~ p(x_t | x_{t-1}, u_t)").
2. proposal: mu_x = x_hat, Sigma_x = R_t.
   a. associations, once per step: every observation scored against the landmarks the
      particle had at the start of the step with the pose-inclusive innovation covariance
      L = H_x R_t H_x^T + S at x_hat, i.e. the measurement's marginal likelihood
      N(z - h(x_hat, mu_m); 0, L) with the pose integrated out, (P, n, U); then the shared
      rule per particle (``estimators.association.assign_exclusive``, in the configured
      ``assignment`` mode: "exclusive" no landmark twice, "sequential" each observation
      alone). Likelihood rule: min_likelihood scaled by sqrt(det Q / det L), i.e. a pairing is
      acceptable where d^2 = dz^T L^-1 dz <= d2*, the contour on which N(0, Q) has the density
      min_likelihood (an unscaled density threshold rejects true matches the more often the
      wider the pose uncertainty makes L); among acceptable candidates the likelihood ranks.
      Mahalanobis rule: the chi-square gate on L. A displaced observation (exclusion) is
      dropped as in 1.0. The observations of a step share one pose error: where the
      predicted pose is off by more than the gate allows, every true pairing lies outside its
      own gate although all agree on one pose, and a chance pairing inside the gate wins. So
      each observation's nearest landmark also seeds a one-point hypothesis (Civera et al.,
      "1-point RANSAC for EKF filtering", 2010): the proposal conditioned on that pair, the
      other observations decided against it by the same rule. A hypothesis replaces the plain
      decision where it pairs more observations and its m pairs are jointly compatible (the
      sum of their squared distances within chi2.ppf(gate_probability, 2 m)); the most pairs
      win, then the largest total log-likelihood (``FastSLAM2._plan_step``; under clutter
      the same plan from the acceptable pairings alone, ``FastSLAM2._plan_step_gated``).
   b. the proposal over the associated pairs, each time the pair of smallest d^2 against the
      proposal as it stands (the most certain first: a doubtful pair then meets a proposal
      already narrowed by the sure ones, and pulls it less): the measurement linearised at
      mu_x (a Kalman update of the pose; for invertible Sigma_x the book's
      Sigma_x^-1 += H_x^T S^-1 H_x, mu_x += Sigma_x H_x^T S^-1 (z - z_hat), written here as
      K = Sigma_x H_x^T L^-1, mu_x += K (z - z_hat),
      Sigma_x = (I - K H_x) Sigma_x (I - K H_x)^T + K S K^T, which also holds for the
      rank-deficient R_t of the differential drive), and the weight takes the factor
      N(z - z_hat; 0, L) with L at the current Sigma_x: the factors multiply to the joint
      marginal likelihood of the step's pairs (chain rule, in any order) when they pair
      distinct landmarks (mutual exclusion, the default). Where one landmark takes two of a
      step's observations (``assignment = "sequential"``, or given associations that repeat a
      landmark), each factor uses that landmark as it was at the step's start, so its error
      counts as independent noise twice: the proposal is then a little too narrow and the
      product is not the joint likelihood (the landmark's own update is exact). With
      ``outlier_probability``, a pair whose d^2 there exceeds the chi-square(2) quantile is
      refused (dropped: no pose update, no landmark update, no new landmark). An unpaired
      observation's factor is min_likelihood (the book's p0), as in 1.0.
      Budget PROPOSAL_SEQUENTIAL_PAIRS (32): one pair at a time costs m rounds of up to m
      scorings. A particle with more pairs in the step (heavy clutter) takes them in batches
      instead: its k-th round (k = 0, 1, ...) scores the r pairs left against the proposal
      as it stands and takes the min(2^k, ceil(r / 2)) of smallest d^2 (one, two, four, ...
      pairs, so that the first pairs narrow a wide proposal before larger batches are
      linearised at it; at most half of those left, so that the less certain half is
      scored again), in that order, all linearised at the proposal of the round's start
      (``batch_chain``): pair j meets
      Sigma_{j-1} = (Sigma_x^-1 + sum_{k<j} H_k^T S_k^-1 H_k)^-1 (computed as
      C (I + C^T Lambda C)^-1 C^T with C C^T = Sigma_x, which needs no inverse of the
      rank-deficient R_t) and the mean the pairs before it moved, so its factor
      N(nu_j; 0, L_j) and its d^2 for the outlier gate are those of the one-at-a-time update
      of a measurement linear about the round's start, and the factors still multiply to the
      joint marginal likelihood. A refused pair ends its round; the pairs after it wait for
      the next. About 2 log2(m) rounds of O(m) scorings; given up: the re-linearisation
      after every pair and the most-certain-first order inside a round.
3. draw: a particle with at least one associated observation takes x_t = mu_x + Sigma_x^{1/2} e,
   e ~ N(0, I_3) (the symmetric square root: defined for the rank-deficient Sigma_x, and a
   continuous function of it); the others keep their motion sample.
4. landmarks: FastSLAM 1.0's correction at the drawn poses with the associations of step 2
   (1.0's outlier gate is not applied again: the proposal's, on L, decided):
   existence counters, EKF updates of the associated landmarks (H_m, Ql = H_m Sigma_m H_m^T + Q
   at x_t), new landmarks from x_t, pruning; the NIS recorded is the EKF update's (with Ql at x_t).
   The weights take no further factor: the proposal's are the whole weight.
5. weights normalised in log space and resampled as in 1.0.

Randomness per step, all from the estimator's generator: the motion sample's controls (as in
1.0), then e (P, 3), then the resampling's draws.

Oracle runs (``correct_known``): the same proposal with the true associations in step 2a (a
landmark started earlier in the step is no candidate of the proposal, as with unknown
associations), then 1.0's oracle correction at the drawn poses, weighted with the proposal's
factors; the outlier gate as in step 2b.

``proposal`` holds the last step's proposal (mean (P, 3), cov (P, 3, 3), choice (n, P),
dropped (n, P), log_factor (n, P), drawn (P,) bool, noise (P, 3)) for tests and diagnostics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimators.association import (
    NEW_LANDMARK,
    assign_exclusive,
    assign_pairs,
    chi2_gate,
)
from estimators.base import StepAssociations
from estimators.models import measurement as mm
from estimators.models import wrap_angle
from estimators.params import FastSLAM2Params

from . import estimator as fs1
from .estimator import NEW, FastSLAM, _StepCache

# The one-point hypotheses of a step rescore every observation against every slot, n * U
# pairings per hypothesis: with n seeds per particle, n^2 U per particle and step. Each particle
# seeds from at most HYPOTHESIS_PAIRINGS // (n U) observations (at least one), those nearest
# their landmark (the most likely true pairs), so a step costs at most about
# max(HYPOTHESIS_PAIRINGS, n U) pairings per particle however much clutter it holds (and where
# the budget holds the seeds below n, only the acceptable ones are scored:
# FastSLAM2._plan_step_gated). Logs with a few observations per step (Lego: n U <= 60,
# MRCLAM: a few hundred) stay far below it: there every observation seeds.
HYPOTHESIS_PAIRINGS = 16384

# A particle with at most this many associated pairs in a step takes them one at a time, each
# the most certain left against the proposal as it stands: m rounds of up to m pair scorings,
# O(m^2) per particle and step. With more (heavy clutter: ~200 pairs a step), its pairs go in
# batches (step 2b of the module docstring): about 2 log2(m) rounds of O(m) scorings.
# The shipped logs and scenarios stay at or below it (Lego, MRCLAM, arena: at most 7
# observations a step, dense: 30), so there every pair is re-scored.
PROPOSAL_SEQUENTIAL_PAIRS = 32


@dataclass
class Proposal:
    """The proposal of one step (P particles, n observations).

    mean (P, 3), cov (P, 3, 3): mu_x and Sigma_x after the step's observations.
    choice (n, P): the slot each observation was associated with (-1: none).
    dropped (n, P): no slot although not a new landmark (displaced under mutual exclusion, or
        refused by the outlier gate): the observation neither updates nor starts a landmark.
    log_factor (n, P): the log weight factor of each associated observation, 0 elsewhere.
    drawn (P,): the particle's pose was drawn from the proposal (else: its motion sample).
    noise (P, 3): e, the standard normal draws of the step.
    """

    mean: np.ndarray
    cov: np.ndarray
    choice: np.ndarray
    dropped: np.ndarray
    log_factor: np.ndarray
    drawn: np.ndarray
    noise: np.ndarray


class FastSLAM2(FastSLAM):
    """FastSLAM 2.0 over ``params.particles`` particles (see the module docstring)."""

    name = "fastslam2"

    def __init__(self, params: FastSLAM2Params, rng: np.random.Generator) -> None:
        super().__init__(params, rng)
        P = self.ps.num_particles
        self._predicted = self.ps.poses.copy()
        self._R = np.zeros((P, 3, 3))
        self._motion_sample = self.ps.poses.copy()
        # the particle each particle is an exact copy of (itself where none): resampling's
        # copies until the next prediction; _step_copies: those that the step's prediction
        # found, for the step's proposal
        self._copies = np.arange(P)
        self._step_copies = self._copies
        self.proposal: Proposal | None = None
        # the proposal applies the outlier gate, on L; the landmark step takes its decisions
        self._update_gate = np.inf
        self._joint_gates: list[float] = []

    # ------------------------------------------------------------------ predict
    def predict(self, control: np.ndarray) -> None:
        """x_hat = g(x_{t-1}, u) and R_t = V M V^T (P, 3, 3) per particle, and 1.0's motion
        sample, which becomes the particles' pose until the correction draws from the
        proposal."""
        motion = self.params.motion
        u = np.asarray(control, dtype=float)
        prior = self.ps.poses
        self._predicted = motion.move(prior, u)
        V = motion.jacobian_control(prior, u)  # (P, 3, k)
        M = motion.control_covariance(u)  # (k, k)
        R = V @ M @ np.swapaxes(V, -1, -2)
        self._R = 0.5 * (R + np.swapaxes(R, -1, -2))
        super().predict(control)
        self._motion_sample = self.ps.poses
        # copies predict alike (x_hat and R_t come from the prior pose); their motion samples
        # differ, so after this prediction no particle is a copy of another any more
        self._step_copies = self._copies
        self._copies = np.arange(self.ps.num_particles)

    # ------------------------------------------------------------------ correct
    def correct(self, z: np.ndarray) -> StepAssociations:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        self._propose(z)
        if self._record or self.ps.used == 0:
            return super().correct(z)
        return self._correct_planned(z)

    def _correct_planned(self, z: np.ndarray) -> StepAssociations:
        """Step 4 for the proposal's associations, every update of the step at once: the
        numbers of FastSLAM 1.0's correction (``FastSLAM.correct`` with this plan), which takes
        the observations one by one.

        An update depends only on its landmark, the drawn pose and the observation, so the
        updates of distinct landmarks commute. Only a landmark that two observations of the
        step update (the "sequential" assignment) needs the order: its k-th update of the step
        goes in round k, against the landmark as round k - 1 left it, as in observation order.
        The weight factors are added observation by observation, in 1.0's order."""
        assert self.proposal is not None
        ps = self.ps
        P, n = ps.num_particles, len(z)
        cache = _StepCache(ps, self._Q, self._offset)
        self._decrement_visible(cache)
        U = cache.size
        choice, dropped = self.proposal.choice, self.proposal.dropped
        paired = choice >= 0
        obs, rows = np.nonzero(paired)                # observation-major: 1.0's order
        slots = choice[obs, rows]
        nis = np.full((n, P), np.nan)
        if len(obs):
            flat = rows * U + slots                   # (particle, slot) in the step cache
            # the how-many-th update of its landmark in this step each pair is
            order = np.lexsort((obs, flat))
            fs = flat[order]
            first = np.r_[True, fs[1:] != fs[:-1]]
            at = np.arange(len(fs))
            rank = np.empty(len(fs), dtype=np.int64)
            rank[order] = at - np.maximum.accumulate(np.where(first, at, 0))
            rounds = int(rank.max()) + 1
            for k in range(rounds):
                sel = np.flatnonzero(rank == k)
                f, i, r, s = flat[sel], obs[sel], rows[sel], slots[sel]
                g = cache.planes_at(f)
                # the residual and NIS as _StepCache.score computes them
                dr = z[i, 0] - g[fs1.ZR]
                db = wrap_angle(z[i, 1] - g[fs1.ZB])
                d2 = (g[fs1.I00] * dr + g[fs1.I01X2] * db) * dr
                d2 += (g[fs1.I11] * db) * db
                post = self._update_slots(r, s, z[i], np.stack((dr, db)),
                                          g[fs1.H00:fs1.Q11 + 1], g[fs1.LM:fs1.LM + 6])
                cache.store(f, r, post, refresh=k + 1 < rounds)
                nis[i, r] = d2
        cache.write_back(ps)
        lid = self._obs_seen + np.arange(n)[:, None]
        chosen = np.where(paired, ps.ids[np.arange(P), np.maximum(choice, 0)],
                          np.where(dropped, NEW, lid))
        factor = np.where(paired, self.proposal.log_factor, self._log_min_lik)
        lw = ps.log_weights
        for f_i in factor:  # one observation after the other, as 1.0 adds them
            lw += f_i
        new = ~paired & ~dropped
        self._start_landmarks(z, new, cache.sensor)
        return self._finish_step(z, chosen, new, nis)

    def correct_known(self, z: np.ndarray, truth_ids: np.ndarray) -> StepAssociations:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        truth_ids = np.asarray(truth_ids, dtype=int).reshape(-1)
        ps = self.ps
        U = ps.used
        known = np.full((len(z), ps.num_particles), NEW_LANDMARK, dtype=np.int64)
        for i, t in enumerate(truth_ids):
            if t < 0 or U == 0:
                continue
            col = self._truth_column(int(t))  # may grow self._oracle
            lid = self._oracle[:, col]
            match = (ps.ids[:, :U] == lid[:, None]) & ps.active[:, :U] & (lid[:, None] >= 0)
            has = match.any(axis=1)
            known[i] = np.where(has, np.argmax(match, axis=1), NEW_LANDMARK)
        self._propose(z, known)
        return super().correct_known(z, truth_ids)

    def _accept(self, d2: np.ndarray, loglik: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The acceptance rule on the pose-inclusive scores d2, loglik (...): the acceptable
        pairings (...) bool, and log likelihoods (...) with the unacceptable ones at -inf.

        The likelihood rule's threshold is min_likelihood scaled by sqrt(det Q / det L): a
        pairing is acceptable where d2 <= d2*, the Mahalanobis contour on which N(0, Q) has the
        density min_likelihood (``self._d2_max``, FastSLAM 1.0's). The density N(dz; 0, L)
        itself falls as the pose uncertainty widens L, so an unscaled threshold would reject
        true matches more often the less certain the pose is; the scaled one keeps the
        acceptance region at the same probability of L whatever the pose uncertainty. The
        Mahalanobis rule's chi-square gate on L has that meaning already."""
        ok = d2 <= self._d2_max   # d2* or the chi-square gate
        return ok, np.where(ok, loglik, -np.inf)

    def _decide(self, d2: np.ndarray, loglik: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """The step's associations from the pose-inclusive scores d2, loglik (n, P, U) at the
        predicted pose (non-candidates: distance +inf; loglik -inf where not acceptable) and the
        acceptable pairings ok (n, P, U): the shared rule per particle
        (``estimators.association.assign_exclusive`` in the configured ``assignment`` mode,
        acceptance by :meth:`_accept`). Returns the slots (n, P), -1: none."""
        likelihood = self.params.association == "likelihood"
        # the acceptance is in the scores already: log(tiny) lies below every finite
        # log-likelihood of an acceptable pairing (|log det L| stays far below 700), above -inf
        got = assign_exclusive(np.moveaxis(loglik, 0, 1), np.moveaxis(d2, 0, 1),
                               self.params.association,
                               np.finfo(float).tiny if likelihood else 1.0,
                               np.inf if likelihood else self._gate,
                               mode=self.params.assignment)
        return got.landmark.T

    def _plan_step(self, z: np.ndarray, rows: np.ndarray, mu: np.ndarray, cov: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Step 2a: the step's associations of the particles ``rows`` (R,), from every
        observation z (n, 2) against every slot at the predicted pose mu (R, 3) with
        Sigma_x = cov (R, 3, 3) = R_t. Returns the slots (n, R) (-1: none) and the displaced
        observations (n, R).

        The plain plan decides every observation on its own L (:meth:`_decide`). The step's
        observations share one pose error, though: where the predicted pose is off by more
        than its gate allows, every true pairing lies just outside its own gate although all
        of them agree on one pose, and a chance pairing inside the gate wins. So each
        observation's nearest landmark (smallest d2, inside the gate or not) also seeds a
        hypothesis (one-point RANSAC, Civera et al. 2010): the proposal conditioned on that
        pair, the other observations decided against it. A hypothesis replaces the plain plan
        where it pairs more observations and its pairs are jointly compatible: the sum of
        their squared distances (the seed's on L, the others' on the conditioned L) within
        the chi-square(2 m) quantile of ``gate_probability`` for m pairs. Among such
        hypotheses: the most pairs, then the largest total log-likelihood. Under clutter
        only the seeds within the budget HYPOTHESIS_PAIRINGS take part.

        Where that budget holds each particle to fewer seeds than observations (n^2 U above
        HYPOTHESIS_PAIRINGS), :meth:`_plan_step_gated` finds the same plan from the
        acceptable pairings alone; else, and where the gated path cannot tell the seeds,
        every pairing is scored (:meth:`_plan_step_dense`)."""
        n, U = len(z), self.ps.used
        per = max(1, HYPOTHESIS_PAIRINGS // (n * max(U, 1)))
        if n >= 2 and U and per < n:
            got = self._plan_step_gated(z, rows, mu, cov, per)
            if got is not None:
                return got
        return self._plan_step_dense(z, rows, mu, cov)

    def _plan_step_dense(self, z: np.ndarray, rows: np.ndarray, mu: np.ndarray,
                         cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_plan_step` with every observation scored against every slot, (n, R, U)."""
        ps = self.ps
        P, n, U = len(rows), len(z), ps.used
        d2, loglik, ok = self._scores(z, mu, cov, rows)
        plan = self._decide(d2, np.where(ok, loglik, -np.inf), ok)
        displaced = (plan < 0) & ok.any(axis=-1)
        if n < 2:
            return plan, displaced
        # hypotheses h = i P + p: observation i's nearest slot seeds particle p's
        seed = np.argmin(d2, axis=-1)                                  # (n, P)
        seed_d2 = np.take_along_axis(d2, seed[..., None], axis=-1)[..., 0]
        seeding = np.isfinite(seed_d2)
        per = max(1, HYPOTHESIS_PAIRINGS // (n * max(U, 1)))
        if per < n:   # the budget (HYPOTHESIS_PAIRINGS): each particle's nearest seeds only
            seeding &= _nearest_rank(seed_d2) < per
        hyp = np.flatnonzero(seeding.ravel())
        if len(hyp) == 0:
            return plan, displaced
        obs, part = np.divmod(hyp, P)
        slot = seed.ravel()[hyp]
        seed_ll, m_h, c_h = self._seeded(z, rows, mu, cov, obs, part, slot)
        d2_h, ll_h, ok_h = self._scores(z, m_h, c_h, rows[part])       # (n, H, U)
        H = len(hyp)
        out = np.zeros((n, H, U), dtype=bool)
        out[obs, np.arange(H)] = True                                  # the seed observation
        if self.params.assignment == "exclusive":
            out[:, np.arange(H), slot] = True                          # and its landmark
        free = ok_h & ~out
        rest = self._decide(np.where(out, np.inf, d2_h), np.where(free, ll_h, -np.inf), free)
        paired = rest >= 0
        at = np.maximum(rest, 0)[..., None]
        count = paired.sum(axis=0) + 1
        nis = seed_d2.ravel()[hyp] + np.where(
            paired, np.take_along_axis(d2_h, at, axis=-1)[..., 0], 0.0).sum(axis=0)
        total = seed_ll + np.where(
            paired, np.take_along_axis(ll_h, at, axis=-1)[..., 0], 0.0).sum(axis=0)
        valid = nis <= self._joint_gate(count)
        plain = (plan >= 0).sum(axis=0)                                # (P,)
        better = valid & (count > plain[part])
        _adopt(plan, displaced, better, count, total, part, obs, slot, rest,
               ok_h.any(axis=-1))
        return plan, displaced

    def _plan_step_gated(self, z: np.ndarray, rows: np.ndarray, mu: np.ndarray,
                         cov: np.ndarray, per: int) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`_plan_step` from the acceptable pairings alone (:meth:`_gated_pairs`), for
        steps where each particle seeds at most ``per`` < n hypotheses: the same plan as
        :meth:`_plan_step_dense`, or None where it cannot be told so.

        The plain plan and every hypothesis' decisions need only the acceptable pairings
        (``estimators.association.assign_pairs``). A seed is an observation's nearest slot,
        acceptable or not; but the ``per`` seeds of a particle are its observations nearest
        their slots, and where at least ``per`` of them have an acceptable slot (d2 within
        the acceptance contour), those are the seeds and their nearest slots are acceptable
        ones (else None). A hypothesis can only replace the plain plan by pairing more
        observations: at most all n (and, exclusive, each landmark once), so particles whose
        plain plan pairs that many seed none; and at most 1 + the size of a maximum matching
        of its free pairings (``scipy.sparse.csgraph.maximum_bipartite_matching``; in
        "sequential" mode the observations with a free pairing), which the lexicographic
        assignment attains; only the hypotheses above their particle's plain count are
        assigned.
        """
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import maximum_bipartite_matching

        ps = self.ps
        R, n, U = len(rows), len(z), ps.used
        likelihood = self.params.association == "likelihood"
        exclusive = self.params.assignment == "exclusive"
        k, i, s, d2, ll = self._gated_pairs(z, mu, cov, rows)
        if len(k) == 0:   # no acceptable pairing: the seeds lie outside every contour
            return None
        got = assign_pairs(k, i, s, ll if likelihood else d2, (R, n, U),
                           self.params.association, self.params.assignment)
        plan = got.landmark.T
        has = np.zeros((R, n), dtype=bool)
        has[k, i] = True
        displaced = (plan < 0) & has.T
        # each observation's nearest acceptable slot (the first on a tie) and its d2: the
        # pairings come in order of (row, observation, slot)
        group = k * n + i
        start = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
        size = np.diff(np.r_[start, len(group)])
        at = np.flatnonzero(d2 == np.repeat(np.minimum.reduceat(d2, start), size))
        of = np.repeat(np.arange(len(start)), size)[at]
        first = at[np.r_[True, of[1:] != of[:-1]]]
        seed = np.zeros(n * R, dtype=np.int64)
        seed_d2 = np.full(n * R, np.inf)
        where = i[first] * R + k[first]
        seed[where], seed_d2[where] = s[first], d2[first]
        seed, seed_d2 = seed.reshape(n, R), seed_d2.reshape(n, R)
        # a hypothesis pairs at most every observation (and, exclusive, every slot once): a
        # particle whose plain plan does so already keeps it, whatever its seeds
        plain = (plan >= 0).sum(axis=0)                                # (R,)
        most = np.minimum(n, ps.active[rows, :U].sum(axis=1)) if exclusive else n
        open_ = plain < most
        if not open_.any():
            return plan, displaced
        if (np.isfinite(seed_d2).sum(axis=0)[open_] < per).any():
            return None
        hyp = np.flatnonzero(((_nearest_rank(seed_d2) < per) & open_).ravel())  # h = i R + p
        obs, part = np.divmod(hyp, R)
        slot = seed.ravel()[hyp]
        seed_ll, m_h, c_h = self._seeded(z, rows, mu, cov, obs, part, slot)
        H = len(hyp)
        kh, ih, sh, d2h, llh = self._gated_pairs(z, m_h, c_h, rows[part])
        has_h = np.zeros((n, H), dtype=bool)
        has_h[ih, kh] = True
        free = ih != obs[kh]
        if exclusive:
            free &= sh != slot[kh]
        kh, ih, sh, d2h, llh = kh[free], ih[free], sh[free], d2h[free], llh[free]
        # the most pairs a hypothesis can reach: bounds first, then the maximum matching
        obs_free = np.zeros((H, n), dtype=bool)
        obs_free[kh, ih] = True
        reach = 1 + obs_free.sum(axis=1)
        if exclusive:
            slot_free = np.zeros((H, U), dtype=bool)
            slot_free[kh, sh] = True
            reach = np.minimum(reach, 1 + slot_free.sum(axis=1))
            unsure = np.flatnonzero(reach > plain[part])
            if len(unsure):
                # one block per such hypothesis, its pairings in order of (row, column)
                on = np.zeros(H, dtype=bool)
                on[unsure] = True
                pick = on[kh]
                rows_m = kh[pick] * n + ih[pick]
                indptr = np.r_[0, np.cumsum(np.bincount(rows_m, minlength=H * n))]
                graph = csr_matrix((np.ones(len(rows_m), dtype=np.int8),
                                    kh[pick] * U + sh[pick], indptr), shape=(H * n, H * U))
                matched = maximum_bipartite_matching(graph, perm_type="column") >= 0
                reach[unsure] = 1 + matched.reshape(H, n)[unsure].sum(axis=1)
        cand = np.flatnonzero(reach > plain[part])
        better = np.zeros(H, dtype=bool)
        if len(cand) == 0:
            return plan, displaced
        local = np.full(H, -1, dtype=np.int64)
        local[cand] = np.arange(len(cand))
        pick = local[kh] >= 0
        rest_c = assign_pairs(local[kh[pick]], ih[pick], sh[pick],
                              (llh if likelihood else d2h)[pick], (len(cand), n, U),
                              self.params.association, self.params.assignment).landmark.T
        rest = np.full((n, H), NEW_LANDMARK, dtype=np.int64)
        rest[:, cand] = rest_c
        # the chosen pairings' d2 and log-likelihoods, laid out as the dense path sums them
        chosen = rest[ih, kh] == sh
        d2_at = np.zeros((n, H))
        ll_at = np.zeros((n, H))
        d2_at[ih[chosen], kh[chosen]] = d2h[chosen]
        ll_at[ih[chosen], kh[chosen]] = llh[chosen]
        paired = rest >= 0
        count = paired.sum(axis=0) + 1
        nis = seed_d2.ravel()[hyp] + np.where(paired, d2_at, 0.0).sum(axis=0)
        total = seed_ll + np.where(paired, ll_at, 0.0).sum(axis=0)
        valid = nis <= self._joint_gate(count)
        better[cand] = (valid & (count > plain[part]))[cand]
        _adopt(plan, displaced, better, count, total, part, obs, slot, rest, has_h)
        return plan, displaced

    def _seeded(self, z: np.ndarray, rows: np.ndarray, mu: np.ndarray, cov: np.ndarray,
                obs: np.ndarray, part: np.ndarray, slot: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The one-point hypotheses (H,): observation ``obs`` of particle row ``part`` paired
        with slot ``slot``. Returns the seed pair's log likelihood (H,) and the proposal
        conditioned on it, mean (H, 3) and covariance (H, 3, 3)."""
        e = proposal_entries(mu[part], self.ps.lm[:, rows[part], slot][:, :, None], cov[part],
                             self._Q, self._offset)[..., 0]
        dz, _, seed_ll = _score(z[obs].T, e)
        m_h, c_h = pose_update(mu[part], cov[part], e[HX], e[L_ENTRIES], e[S_ENTRIES], dz)
        return seed_ll, m_h, c_h

    def _gated_pairs(self, z: np.ndarray, mu: np.ndarray, cov: np.ndarray, part: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The acceptable pairings (:meth:`_accept`) of the observations z (n, 2) with the
        slots of particles ``part`` (K,) at the proposals mu (K, 3), cov (K, 3, 3), without
        scoring the others: row k (into part), observation i, slot s, d2 and log-likelihood,
        each (T,), in order of (k, i, s), with the numbers of :meth:`_scores`.

        A pairing within the contour d2 <= d2* has its bearing residual within
        sqrt(d2* L_11) and its range residual within sqrt(d2* L_00) (d2 >= dz_b^2 / L_11
        and d2 >= dz_r^2 / L_00 for any L). So each slot looks up the observations in its
        bearing window among the observations sorted by bearing (copied 2 pi below and
        above, for the wrap), drops those outside its range window, and scores the rest."""
        ps = self.ps
        U, n = ps.used, len(z)
        likelihood = self.params.association == "likelihood"
        contour = self._d2_max
        with np.errstate(divide="ignore", invalid="ignore"):
            e = proposal_entries(mu, ps.lm[:, part, :U], cov, self._Q, self._offset)
            half = np.sqrt(contour * e[L_ENTRIES][2]) * (1.0 + 1e-9) + 1e-9
        usable = np.flatnonzero((ps.active[part, :U] & np.isfinite(half)
                                 & np.isfinite(e[ZB])).ravel())      # flat (row, slot)
        half = half.ravel()[usable]
        zb = wrap_angle(z[:, 1])
        by_bearing = np.argsort(zb, kind="stable")
        sorted_b = zb[by_bearing]
        lifted = np.concatenate([sorted_b + np.pi, sorted_b + 3.0 * np.pi,
                                 sorted_b + 5.0 * np.pi])             # (3 n,), sorted
        centre = e[ZB].ravel()[usable] + 3.0 * np.pi
        lo = np.searchsorted(lifted, centre - half, side="left")
        hi = np.searchsorted(lifted, centre + half, side="right")
        whole = half >= np.pi - 1e-6          # a window of a whole turn: every observation once
        lo[whole], hi[whole] = n, 2 * n
        count = hi - lo
        T = int(count.sum())
        start = np.cumsum(count) - count
        pos = np.arange(T) - np.repeat(start - lo, count)
        flat = np.repeat(usable, count)                                # (row, slot) in e
        i = np.tile(by_bearing, 3)[pos]
        # the pairings found, scored as _score scores them; first the range's bound
        # (d2 >= dz_r^2 / L_00), which is cheaper
        fe = e.reshape(len(e), -1)                  # (entries, rows x slots), no copy
        l00_plane, l01_plane, l11_plane = fe[L_ENTRIES]
        l00 = l00_plane.take(flat)
        dr = z[:, 0].take(i) - fe[ZR].take(flat)
        with np.errstate(invalid="ignore"):
            near = np.flatnonzero(dr * dr <= (contour * (1.0 + 1e-6)) * l00)
        flat, i, dr, l00 = flat[near], i[near], dr[near], l00[near]
        db = wrap_angle(z[:, 1].take(i) - fe[ZB].take(flat))
        l01, l11 = l01_plane.take(flat), l11_plane.take(flat)
        with np.errstate(divide="ignore", invalid="ignore"):
            det = l00 * l11 - l01 * l01
            d2 = (l11 * dr * dr - 2.0 * l01 * dr * db + l00 * db * db) / det
            ok = d2 <= contour                       # _accept's rule
            d2, det, flat, i = d2[ok], det[ok], flat[ok], i[ok]
            loglik = -0.5 * d2 - np.log(2.0 * np.pi) - 0.5 * np.log(det)
        if likelihood:   # as _decide's rule (acceptance above log(tiny), never reached)
            keep = loglik >= math.log(np.finfo(float).tiny)
            flat, i, d2, loglik = flat[keep], i[keep], d2[keep], loglik[keep]
        k, s = np.divmod(flat, U)
        order = np.argsort((k * n + i) * U + s)       # distinct keys: any sort will do
        return k[order], i[order], s[order], d2[order], loglik[order]

    def _scores(self, z: np.ndarray, mu: np.ndarray, cov: np.ndarray, part: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """d2, loglik and the acceptable pairings (:meth:`_accept`), each (n, K, U), of the
        observations z (n, 2) against the slots of particles ``part`` (K,) at the proposals
        mu (K, 3), cov (K, 3, 3); non-candidates: +inf, -inf, False."""
        ps = self.ps
        U = ps.used
        # empty slots hold stale values: their scores are masked below
        with np.errstate(divide="ignore", invalid="ignore"):
            e = proposal_entries(mu, ps.lm[:, part, :U], cov, self._Q, self._offset)
            _, d2, loglik = _score(z.T[:, :, None, None], e[:, None])
        bad = np.isnan(d2) | ~ps.active[part, :U][None]
        d2[bad], loglik[bad] = np.inf, -np.inf
        ok, _ = self._accept(d2, loglik)
        return d2, loglik, ok

    def _joint_gate(self, m: np.ndarray) -> np.ndarray:
        """chi2.ppf(gate_probability, 2 m) for pair counts m (...)."""
        top = int(m.max()) if m.size else 0
        while len(self._joint_gates) <= top:
            self._joint_gates.append(chi2_gate(self.params.gate_probability,
                                               2 * len(self._joint_gates)) if self._joint_gates
                                     else 0.0)
        return np.asarray(self._joint_gates)[m]

    def _propose(self, z: np.ndarray, known: np.ndarray | None = None) -> None:
        """Steps 2 and 3 of the module docstring for the observations z (n, 2): the proposal
        of every particle over its associated pairs, most certain first, its associations and
        weight factors (all kept in ``proposal``) and the drawn poses (into the particle set).
        ``known`` (n, P): the slots of an oracle step (-1: none); else :meth:`_plan_step`.
        Each round scores every particle's remaining pairs at its proposal as it stands (one
        vectorised pass) and applies the pair of smallest d2, or, past the budget
        PROPOSAL_SEQUENTIAL_PAIRS, a batch of the most certain (:meth:`_batch_round`).

        Particles that resampling copied from one parent (``_step_copies``) hold the same
        predicted pose, R_t and map, hence the same plan and proposal: each group is computed
        once (for its first particle) and shared; only the draw differs."""
        ps = self.ps
        P, n, U = ps.num_particles, len(z), ps.used
        _, reps, group = np.unique(self._step_copies, return_index=True, return_inverse=True)
        R = len(reps)
        mu = self._predicted[reps]
        cov = self._R[reps]
        choice = np.full((n, R), NEW_LANDMARK, dtype=np.int64)
        dropped = np.zeros((n, R), dtype=bool)
        log_factor = np.zeros((n, R))
        if U and n:
            done = np.zeros((n, R), dtype=bool)       # paired or refused
            act = np.arange(R)                        # groups with pairs left
            plan = None
            batched = np.zeros(R, dtype=bool)
            batches = np.zeros(R, dtype=np.int64)     # batch rounds so far, per group
            while len(act):
                if plan is None:
                    if known is None:
                        plan, dropped = self._plan_step(z, reps, mu, cov)
                    else:
                        plan = known[:, reps]
                    # the budget PROPOSAL_SEQUENTIAL_PAIRS: many pairs go in batches
                    batched = (plan >= 0).sum(axis=0) > PROPOSAL_SEQUENTIAL_PAIRS
                # the remaining pairs, scored at the particles' proposal as it stands
                c = np.where(done[:, act], NEW_LANDMARK, plan[:, act]).T      # (A, n)
                lm = ps.lm[:, reps[act][:, None], np.maximum(c, 0)]            # (6, A, n)
                with np.errstate(divide="ignore", invalid="ignore"):
                    e = proposal_entries(mu[act], lm, cov[act], self._Q, self._offset)
                    dz, d2, loglik = _score(z.T[:, None, :], e)             # (A, n)
                key = np.where((c >= 0) & ~np.isnan(d2), d2, np.inf)
                in_batches = batched[act]
                if in_batches.any():
                    kb = np.flatnonzero(in_batches)
                    left = self._batch_round(act[kb], batches[act[kb]], key[kb], c[kb],
                                             e[:, kb], dz[:, kb], mu, cov, choice, dropped,
                                             done, log_factor)
                    batches[act[kb]] += 1
                    if not in_batches.all():
                        keep = np.flatnonzero(~in_batches)
                        act, key, c, e, dz, d2, loglik = (act[keep], key[keep], c[keep],
                                                          e[:, keep], dz[:, keep], d2[keep],
                                                          loglik[keep])
                    else:
                        act = left
                        continue
                else:
                    left = act[:0]
                A = len(act)
                k = np.arange(A)
                obs = np.argmin(key, axis=1)               # the most certain pair left
                has = key[k, obs] < np.inf
                act, obs, k = act[has], obs[has], k[has]
                slots = c[k, obs]
                done[obs, act] = True
                g = e[:, k, obs]                           # (N_PROPOSAL, K)
                dzk, d2k, llk = dz[:, k, obs], d2[k, obs], loglik[k, obs]
                rows = act
                refused = d2k > self._outlier_gate         # the outlier gate, on L as it stands
                if refused.any():
                    dropped[obs[refused], rows[refused]] = True
                    keep = ~refused
                    rows, obs, slots, g, dzk, llk = (rows[keep], obs[keep], slots[keep],
                                                     g[:, keep], dzk[:, keep], llk[keep])
                choice[obs, rows] = slots
                log_factor[obs, rows] = llk
                mu[rows], cov[rows] = pose_update(mu[rows], cov[rows], g[HX], g[L_ENTRIES],
                                                  g[S_ENTRIES], dzk)
                act = np.sort(np.concatenate([left, act]))
        mu, cov = mu[group], cov[group]
        choice, dropped, log_factor = choice[:, group], dropped[:, group], log_factor[:, group]
        noise = self.rng.standard_normal((P, 3))
        drawn = (choice >= 0).any(axis=0)
        poses = self._motion_sample.copy()
        rows = np.flatnonzero(drawn)
        if len(rows):
            x = mu[rows] + np.einsum("kij,kj->ki", sqrt_psd(cov[rows]), noise[rows])
            x[:, 2] = wrap_angle(x[:, 2])
            poses[rows] = x
        ps.poses = poses
        self.proposal = Proposal(mu, cov, choice, dropped, log_factor, drawn, noise)

    def _batch_round(self, act: np.ndarray, before: np.ndarray, key: np.ndarray,
                     c: np.ndarray, e: np.ndarray, dz: np.ndarray, mu: np.ndarray,
                     cov: np.ndarray, choice: np.ndarray, dropped: np.ndarray,
                     done: np.ndarray, log_factor: np.ndarray) -> np.ndarray:
        """One batch round (step 2b) of the groups ``act`` (A,), which had ``before`` (A,)
        batch rounds in this step, whose pairs left have the squared distances key (A, n)
        (+inf: none) against the proposal as it stands, the slots c (A, n), the planes
        e (N_PROPOSAL, A, n) of :func:`proposal_entries` and the residuals dz (2, A, n) there.
        The round takes the min(2^before, ceil(r / 2)) most certain of a group's r pairs, in
        order of key, with :func:`batch_chain`, and writes the proposal (mu, cov), the
        associations (choice, dropped, log_factor) and ``done`` of the groups (all indexed by
        group). Returns the groups that have pairs left."""
        A = len(act)
        left = np.isfinite(key).sum(axis=1)
        take = np.minimum((left + 1) // 2, 2 ** np.minimum(before, 62))
        width = int(take.max())
        order = np.argsort(key, axis=1, kind="stable")[:, :width]     # (A, B)
        valid = np.arange(width) < take[:, None]
        k = np.arange(A)[:, None]
        g = e[:, k, order]                                            # (N_PROPOSAL, A, B)
        _, loglik, stop, m_new, c_new = batch_chain(mu[act], sqrt_psd(cov[act]), g[HX],
                                                    g[S_ENTRIES], dz[:, k, order], valid,
                                                    self._outlier_gate)
        obs = order
        slots = c[k, order]
        applied = valid & (np.arange(width) < stop[:, None])
        refused = valid & (np.arange(width) == stop[:, None])
        rows = np.broadcast_to(act[:, None], obs.shape)
        i, r = obs[applied], rows[applied]
        choice[i, r] = slots[applied]
        log_factor[i, r] = loglik[applied]
        done[i, r] = True
        i, r = obs[refused], rows[refused]
        dropped[i, r] = True
        done[i, r] = True
        moved = stop > 0
        mu[act[moved]], cov[act[moved]] = m_new[moved], c_new[moved]
        return act[left - applied.sum(axis=1) - refused.sum(axis=1) > 0]

    def _finish_step(self, z: np.ndarray, chosen: np.ndarray, new: np.ndarray, nis: np.ndarray,
                     touched: np.ndarray | None = None) -> StepAssociations:
        out = super()._finish_step(z, chosen, new, nis, touched)
        self._copies = self._pending_parent   # resampling's ancestors (arange: no resampling)
        # x_hat and R_t are those of the particles before resampling until the next
        # prediction: no step shares a plan before it
        self._step_copies = np.arange(self.ps.num_particles)
        return out

    # ------------------------------------------------------------------ weights
    def _plan(self, z: np.ndarray, cache: _StepCache) -> tuple[np.ndarray, np.ndarray]:
        assert self.proposal is not None
        return self.proposal.choice, self.proposal.dropped

    def _weight_factor(self, i: int, unexplained: np.ndarray, best_ll: np.ndarray
                       ) -> np.ndarray:
        assert self.proposal is not None
        return np.where(unexplained, self._log_min_lik, self.proposal.log_factor[i])

    def _known_weight_factor(self, i: int, rows: np.ndarray, loglik: np.ndarray) -> np.ndarray:
        assert self.proposal is not None
        # a landmark started earlier in the step was no candidate of the proposal: 1.0's factor
        return np.where(self.proposal.choice[i, rows] >= 0, self.proposal.log_factor[i, rows],
                        loglik)

    def _refused_known(self, i: int, rows: np.ndarray, d2: np.ndarray) -> np.ndarray:
        assert self.proposal is not None
        return self.proposal.dropped[i, rows]


def _adopt(plan: np.ndarray, displaced: np.ndarray, better: np.ndarray, count: np.ndarray,
           total: np.ndarray, part: np.ndarray, obs: np.ndarray, slot: np.ndarray,
           rest: np.ndarray, acceptable: np.ndarray) -> None:
    """Per particle the best of its better hypotheses (H,) (the most pairs ``count``, then the
    largest ``total`` log-likelihood, the first on ties) replaces its plan (n, P) and
    displaced flags (n, P): hypothesis h of particle part[h] pairs observation obs[h] with
    slot[h] and the others as rest (n, H); acceptable (n, H): the observations with an
    acceptable slot at the hypothesis' pose."""
    if not better.any():
        return
    score = np.where(better, count * 1e6 + np.clip(total, -1e5, 1e5), -np.inf)
    best = np.full(plan.shape[1], -np.inf)
    np.maximum.at(best, part, score)
    win = np.flatnonzero(better & (score == best[part]))
    win = win[np.unique(part[win], return_index=True)[1]]          # first on ties
    p_w = part[win]
    plan[:, p_w] = rest[:, win]
    plan[obs[win], p_w] = slot[win]
    displaced[:, p_w] = (rest[:, win] < 0) & acceptable[:, win]
    displaced[obs[win], p_w] = False


# Planes of proposal_entries.
ZR, ZB = 0, 1
HX = slice(2, 8)          # H_x entries 00, 01, 02, 10, 11, 12
L_ENTRIES = slice(8, 11)  # L entries 00, 01 (= 10), 11
S_ENTRIES = slice(11, 14)  # S = H_m Sigma_m H_m^T + Q entries 00, 01 (= 10), 11
N_PROPOSAL = 14


def _nearest_rank(d2: np.ndarray) -> np.ndarray:
    """(n, R) each observation's rank by d2 (n, R) within its column (0: nearest; ties in
    observation order)."""
    n = len(d2)
    rank = np.empty(d2.shape, dtype=np.int64)
    np.put_along_axis(rank, np.argsort(d2, axis=0, kind="stable"), np.arange(n)[:, None],
                      axis=0)
    return rank


def proposal_entries(pose: np.ndarray, lm: np.ndarray, pose_cov: np.ndarray, Q: np.ndarray,
                     offset: float) -> np.ndarray:
    """What the proposal needs of every (particle, landmark slot) pair, entry by entry.

    pose (P, 3): mu_x; lm (6, P, U): landmark entries (mean x, mean y, Sigma00, Sigma01,
    Sigma10, Sigma11); pose_cov (P, 3, 3): Sigma_x (symmetric); Q (2, 2); offset: the sensor's
    offset ahead of the robot centre. Returns (N_PROPOSAL, P, U): z_hat = h(mu_x, mu_m) (range,
    bearing), the entries of H_x = dh/dx (2, 3) (row-major), of
    L = H_x Sigma_x H_x^T + S (00, 01, 11) and of S = H_m Sigma_m H_m^T + Q (00, 01, 11).

    H_x = [-H_m | -H_m ds/dtheta - (0, 1)^T] with the sensor at s = (x, y) + offset (cos, sin)
    theta (``measurement.jacobian_pose``).
    """
    th = pose[:, 2:3]
    c, s = np.cos(th), np.sin(th)
    sx, sy = pose[:, 0:1] + offset * c, pose[:, 1:2] + offset * s
    P, U = lm.shape[1:]
    out = np.empty((N_PROPOSAL, P, U))
    m = mm.measurement_entries(sx, sy, th, lm[0], lm[1])  # range, bearing, H_m entries
    out[ZR], out[ZB] = m[0], m[1]
    q00, q01, q11 = mm.landmark_covariance_entries(m[0], m[2], m[3], lm[2], lm[3], lm[5], Q,
                                                   out=tuple(out[S_ENTRIES]))
    dsx, dsy = -offset * s, offset * c  # ds/dtheta
    h = (-m[2], -m[3], -(m[2] * dsx + m[3] * dsy),
         -m[4], -m[5], -(m[4] * dsx + m[5] * dsy) - 1.0)
    for k in range(6):
        out[2 + k] = h[k]
    S = [[pose_cov[:, a, b][:, None] for b in range(3)] for a in range(3)]
    # A = H_x Sigma_x, row r: a_r = sum_j h_rj Sigma_j.
    a0 = [h[0] * S[0][b] + h[1] * S[1][b] + h[2] * S[2][b] for b in range(3)]
    a1 = [h[3] * S[0][b] + h[4] * S[1][b] + h[5] * S[2][b] for b in range(3)]
    out[8] = a0[0] * h[0] + a0[1] * h[1] + a0[2] * h[2] + q00
    out[9] = a0[0] * h[3] + a0[1] * h[4] + a0[2] * h[5] + q01
    out[10] = a1[0] * h[3] + a1[1] * h[4] + a1[2] * h[5] + q11
    return out


def _score(z: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For observations z (2, ...) against the planes e (N_PROPOSAL, ...) of
    :func:`proposal_entries` (broadcast against each other): the residual dz = z - z_hat
    (2, ...) (bearing wrapped), d2 = dz^T L^-1 dz and log N(dz; 0, L), (...)."""
    dz = np.stack(np.broadcast_arrays(z[0] - e[ZR], wrap_angle(z[1] - e[ZB])))
    l00, l01, l11 = e[L_ENTRIES]
    det = l00 * l11 - l01 * l01
    d2 = (l11 * dz[0] * dz[0] - 2.0 * l01 * dz[0] * dz[1] + l00 * dz[1] * dz[1]) / det
    loglik = -0.5 * d2 - np.log(2.0 * np.pi) - 0.5 * np.log(det)
    return dz, d2, loglik


def pose_update(mean: np.ndarray, cov: np.ndarray, hx: np.ndarray, L: np.ndarray,
                S: np.ndarray, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The proposal's update with one linearised measurement, for K particles.

    mean (K, 3), cov (K, 3, 3): mu_x and Sigma_x before; hx (6, K): H_x entries (row-major
    2 x 3); L (3, K), S (3, K): the entries 00, 01, 11 of L = H_x Sigma_x H_x^T + S and of
    S = H_m Sigma_m H_m^T + Q; dz (2, K) = z - z_hat (bearing wrapped). With
    K_x = Sigma_x H_x^T L^-1 (3, 2): mu_x + K_x dz (heading wrapped) and, in Joseph form,
    (I - K_x H_x) Sigma_x (I - K_x H_x)^T + K_x S K_x^T (= Sigma_x - K_x L K_x^T). The Joseph
    form keeps the heading variance, 10^6 or more below the position variances in mm, to
    round-off; the short form loses up to 7 digits of it.

    The products run on the entries (K,) one by one: numpy's batched matmul of (K, 3, 3)
    stacks is an order of magnitude slower for these sizes."""
    C = [[cov[:, a, b] for b in range(3)] for a in range(3)]
    h = (hx[0:3], hx[3:6])
    l00, l01, l11 = L
    det = l00 * l11 - l01 * l01
    i00, i01, i11 = l11 / det, -l01 / det, l00 / det
    # B = Sigma_x H_x^T (3 x 2), K_x = B L^-1
    B = [[C[a][0] * h[r][0] + C[a][1] * h[r][1] + C[a][2] * h[r][2] for r in range(2)]
         for a in range(3)]
    G = [(B[a][0] * i00 + B[a][1] * i01, B[a][0] * i01 + B[a][1] * i11) for a in range(3)]
    new_mean = np.empty_like(mean)
    for a in range(3):
        new_mean[:, a] = mean[:, a] + G[a][0] * dz[0] + G[a][1] * dz[1]
    new_mean[:, 2] = wrap_angle(new_mean[:, 2])
    # A = I - K_x H_x; (A Sigma_x A^T + K_x S K_x^T), upper triangle, mirrored
    A = [[float(a == b) - (G[a][0] * h[0][b] + G[a][1] * h[1][b]) for b in range(3)]
         for a in range(3)]
    AC = [[A[a][0] * C[0][b] + A[a][1] * C[1][b] + A[a][2] * C[2][b] for b in range(3)]
          for a in range(3)]
    s00, s01, s11 = S
    GS = [(G[a][0] * s00 + G[a][1] * s01, G[a][0] * s01 + G[a][1] * s11) for a in range(3)]
    new_cov = np.empty_like(cov)
    for a in range(3):
        for b in range(a, 3):
            v = (AC[a][0] * A[b][0] + AC[a][1] * A[b][1] + AC[a][2] * A[b][2]
                 + GS[a][0] * G[b][0] + GS[a][1] * G[b][1])
            new_cov[:, a, b] = v
            new_cov[:, b, a] = v
    return new_mean, new_cov


def batch_chain(mean: np.ndarray, root: np.ndarray, hx: np.ndarray, S: np.ndarray,
                dz: np.ndarray, valid: np.ndarray, gate: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The proposal's update with a batch of B pairs in a given order, all linearised at the
    batch's start, for A particles (step 2b's batch rounds).

    mean (A, 3): mu_0; root (A, 3, 3): C with C C^T = Sigma_0 (:func:`sqrt_psd`); hx (6, A, B):
    the pairs' H_x entries (row-major 2 x 3) at mu_0; S (3, A, B): the entries 00, 01, 11 of
    S = H_m Sigma_m H_m^T + Q; dz (2, A, B) = z - h(mu_0) (bearing wrapped); valid (A, B): the
    pairs of the batch (a particle's first ones), the rest padding; gate: the outlier gate.

    Pair j meets the proposal after pairs 1 .. j-1: with Lambda = sum_k H_k^T S_k^-1 H_k and
    eta = sum_k H_k^T S_k^-1 dz_k over them, Sigma_{j-1} = (Sigma_0^-1 + Lambda)^-1
    = C (I + C^T Lambda C)^-1 C^T (which needs no inverse of Sigma_0, so that it holds for the
    differential drive's rank-2 Sigma_0, and is symmetric positive semi-definite by
    construction), mu_{j-1} = mu_0 + Sigma_{j-1} eta; its residual there
    nu_j = dz_j - H_j (mu_{j-1} - mu_0) and L_j = H_j Sigma_{j-1} H_j^T + S_j give
    d2_j = nu_j^T L_j^-1 nu_j and the factor log N(nu_j; 0, L_j): the chain rule of the
    batch's joint marginal likelihood, as the one-at-a-time update gives it for a measurement
    linear about mu_0. The first pair beyond ``gate`` stops the batch: it is refused, the
    pairs after it are not taken.

    Returns d2, loglik (A, B), stop (A,) (the position of the refused pair, or the batch's
    length), and the proposal after the pairs before ``stop``: mean (A, 3) (heading wrapped)
    and covariance (A, 3, 3)."""
    A, B = valid.shape
    h = [[hx[3 * r + a] for a in range(3)] for r in range(2)]
    s00, s01, s11 = S
    det = s00 * s11 - s01 * s01
    with np.errstate(divide="ignore", invalid="ignore"):
        i00 = np.where(valid, s11 / det, 0.0)
        i01 = np.where(valid, -s01 / det, 0.0)
        i11 = np.where(valid, s00 / det, 0.0)
    # G = H^T S^-1 (3 x 2); each pair's information H^T S^-1 H and H^T S^-1 dz
    G = [(h[0][a] * i00 + h[1][a] * i01, h[0][a] * i01 + h[1][a] * i11) for a in range(3)]
    dz0, dz1 = np.where(valid, dz[0], 0.0), np.where(valid, dz[1], 0.0)
    UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    info = np.zeros((9, A, B + 1))   # Lambda (upper entries) and eta before each position
    for q, (a, b) in enumerate(UPPER):
        np.cumsum(G[a][0] * h[0][b] + G[a][1] * h[1][b], axis=1, out=info[q, :, 1:])
    for a in range(3):
        np.cumsum(G[a][0] * dz0 + G[a][1] * dz1, axis=1, out=info[6 + a, :, 1:])
    lam = _symmetric(info[:6])
    C = [[root[:, a, b][:, None] for b in range(3)] for a in range(3)]
    # T = C^T Lambda C, N = I + T, Sigma = C N^-1 C^T (upper entries), each (A, B + 1)
    X = [[sum(lam[a][j] * C[j][b] for j in range(3)) for b in range(3)] for a in range(3)]
    T = {(a, b): sum(C[j][a] * X[j][b] for j in range(3)) for a, b in UPPER}
    n00, n01, n02 = T[0, 0] + 1.0, T[0, 1], T[0, 2]
    n11, n12, n22 = T[1, 1] + 1.0, T[1, 2], T[2, 2] + 1.0
    c00 = n11 * n22 - n12 * n12
    c01 = n02 * n12 - n01 * n22
    c02 = n01 * n12 - n02 * n11
    c11 = n00 * n22 - n02 * n02
    c12 = n01 * n02 - n00 * n12
    c22 = n00 * n11 - n01 * n01
    dN = n00 * c00 + n01 * c01 + n02 * c02          # >= 1: N's eigenvalues are >= 1
    inv = _symmetric([c00 / dN, c01 / dN, c02 / dN, c11 / dN, c12 / dN, c22 / dN])
    Y = [[sum(C[a][j] * inv[j][b] for j in range(3)) for b in range(3)] for a in range(3)]
    sig = _symmetric([sum(Y[a][j] * C[b][j] for j in range(3)) for a, b in UPPER])
    eta = info[6:]
    delta = [sig[a][0] * eta[0] + sig[a][1] * eta[1] + sig[a][2] * eta[2] for a in range(3)]
    # pair j against the proposal before it (position j of the prefixes)
    pre = [[x[:, :B] for x in row] for row in sig]
    nu0 = dz[0] - (h[0][0] * delta[0][:, :B] + h[0][1] * delta[1][:, :B]
                   + h[0][2] * delta[2][:, :B])
    nu1 = dz[1] - (h[1][0] * delta[0][:, :B] + h[1][1] * delta[1][:, :B]
                   + h[1][2] * delta[2][:, :B])
    HS = [[h[r][0] * pre[0][b] + h[r][1] * pre[1][b] + h[r][2] * pre[2][b] for b in range(3)]
          for r in range(2)]
    l00 = HS[0][0] * h[0][0] + HS[0][1] * h[0][1] + HS[0][2] * h[0][2] + s00
    l01 = HS[0][0] * h[1][0] + HS[0][1] * h[1][1] + HS[0][2] * h[1][2] + s01
    l11 = HS[1][0] * h[1][0] + HS[1][1] * h[1][1] + HS[1][2] * h[1][2] + s11
    with np.errstate(divide="ignore", invalid="ignore"):
        detL = l00 * l11 - l01 * l01
        d2 = (l11 * nu0 * nu0 - 2.0 * l01 * nu0 * nu1 + l00 * nu1 * nu1) / detL
        loglik = -0.5 * d2 - np.log(2.0 * np.pi) - 0.5 * np.log(detL)
    refused = valid & (d2 > gate)
    stop = np.where(refused.any(axis=1), np.argmax(refused, axis=1), valid.sum(axis=1))
    k = np.arange(A)
    new_mean = mean + np.stack([d[k, stop] for d in delta], axis=1)
    new_mean[:, 2] = wrap_angle(new_mean[:, 2])
    new_cov = np.stack([np.stack([x[k, stop] for x in row], axis=1) for row in sig], axis=1)
    return d2, loglik, stop, new_mean, new_cov


def _symmetric(upper: list[np.ndarray] | np.ndarray) -> list[list[np.ndarray]]:
    """The 3 x 3 nested list of a symmetric matrix from its upper entries 00, 01, 02, 11, 12,
    22."""
    u00, u01, u02, u11, u12, u22 = upper
    return [[u00, u01, u02], [u01, u11, u12], [u02, u12, u22]]


def sqrt_psd(cov: np.ndarray) -> np.ndarray:
    """The symmetric square root A = U diag(sqrt(lambda)) U^T of positive semi-definite
    matrices (..., n, n) (A A^T = cov). Eigenvalues at round-off level (below 1e-12 of the
    largest, or negative) count as 0: the square root is not smooth at 0, and the differential
    drive's Sigma_x has rank 2, so the round-off of its third eigenvalue (about 1e-17 in mm^2)
    would otherwise move the drawn pose by its square root."""
    lam, vec = np.linalg.eigh(cov)
    floor = 1e-12 * lam[..., -1:]
    root = np.sqrt(np.where(lam > floor, lam, 0.0))
    return (vec * root[..., None, :]) @ np.swapaxes(vec, -1, -2)
