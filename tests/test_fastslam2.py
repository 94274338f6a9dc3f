"""FastSLAM 2.0 (fastslam/fastslam2.py): Jacobians, and a plain per-particle reference of
Probabilistic Robotics table 13.3 that the vectorised estimator must match."""

from __future__ import annotations

from copy import deepcopy
from dataclasses import replace

import numpy as np
import pytest
from conftest import LEGO, require
from finite_differences import numeric_jacobian
from scipy.special import logsumexp
from test_fastslam_estimator import synthetic_log

import fastslam.fastslam2 as fs2
from comparisons.logs.log import Log
from comparisons.runner import run_estimator
from comparisons.simulator import load_scenario
from comparisons.simulator.simulate import simulate_seeded
from estimators import FastSLAM2Params, make_estimator
from estimators.association import chi2_gate
from estimators.models import DifferentialDrive, OdometryIncrement, wrap_angle
from estimators.models import measurement as mm
from fastslam.fastslam2 import (
    HX,
    L_ENTRIES,
    PROPOSAL_SEQUENTIAL_PAIRS,
    FastSLAM2,
    batch_chain,
    pose_update,
    proposal_entries,
    sqrt_psd,
)
from fastslam.landmark_ekf import ekf_update, jacobian_and_measurement_covariance, new_landmark
from fastslam.resampling import resampler

OFFSET = 30.0
Q = np.diag([30.0**2, 0.03**2])


def odometry_log(steps: int, seed: int) -> Log:
    """The arena scenario driven with pose-increment odometry (full-rank R_t)."""
    scenario = replace(load_scenario("arena"), motion=OdometryIncrement(), steps=steps)
    return simulate_seeded(scenario, seed)


def close_clutter_log(steps: int, seed: int) -> Log:
    """The synthetic circle log with a second detection beside most true ones (30-60 mm off in
    range): under mutual exclusion one of the two is displaced."""
    log = synthetic_log(steps=steps + 1, seed=seed).head(steps)
    rng = np.random.default_rng(seed)
    obs, ids, starts = [], [], [0]
    for k in range(steps):
        z = log.observations(k)
        t = log.truth_ids[log.obs_start[k]:log.obs_start[k + 1]]
        near = z[rng.random(len(z)) < 0.7] + [rng.uniform(30.0, 60.0), 0.0]
        obs.append(np.vstack([z, near]))
        ids.append(np.concatenate([t, np.full(len(near), -1)]))
        starts.append(starts[-1] + len(z) + len(near))
    return replace(log, obs_start=np.array(starts), obs_z=np.vstack(obs),
                   truth_ids=np.concatenate(ids))


@pytest.fixture(scope="module")
def lego() -> Log:
    from comparisons.logs import read_log

    require(LEGO)
    return read_log(LEGO, format="lego")


# ---------------------------------------------------------------- Jacobians
@pytest.mark.parametrize("seed", range(5))
def test_proposal_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pose = np.array([*rng.uniform(-500, 500, 2), rng.uniform(-np.pi, np.pi)])
    lm = pose[:2] + rng.uniform(300, 1500) * np.array([np.cos(a := rng.uniform(-3, 3)),
                                                       np.sin(a)])
    A = rng.normal(size=(3, 3)) * [30.0, 30.0, 0.05]
    pose_cov = A @ A.T
    B = rng.normal(size=(2, 2)) * 50.0
    lm_cov = B @ B.T
    entries = np.array([*lm, lm_cov[0, 0], lm_cov[0, 1], lm_cov[1, 0], lm_cov[1, 1]])
    e = proposal_entries(pose[None], entries[:, None, None], pose_cov[None], Q, OFFSET)[:, 0, 0]
    Hx = e[HX].reshape(2, 3)
    num = numeric_jacobian(lambda x: mm.expected_measurement(x, lm, OFFSET), pose, eps=1e-5,
                           wrap_rows=(1,))
    np.testing.assert_allclose(Hx, num, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(e[0:2], mm.expected_measurement(pose, lm, OFFSET), rtol=1e-12)
    Hm = mm.jacobian_landmark(pose, lm, OFFSET)
    L = num @ pose_cov @ num.T + Hm @ lm_cov @ Hm.T + Q
    np.testing.assert_allclose(e[L_ENTRIES], [L[0, 0], L[0, 1], L[1, 1]], rtol=1e-6)


@pytest.mark.parametrize("motion, control", [
    (DifferentialDrive(155.0, 0.35, 0.6), np.array([40.0, 55.0])),
    (OdometryIncrement(), np.array([40.0, 3.0, 0.1])),
])
def test_motion_noise_in_pose_space(motion, control) -> None:
    """R_t = V M V^T with V = dg/du (by finite differences here) at the particle's pose."""
    log = synthetic_log(steps=5)
    params = FastSLAM2Params.from_log(log, particles=4, motion=motion,
                                 start_cov=np.diag([100.0, 100.0, 0.01]))
    est = FastSLAM2(params, np.random.default_rng(0))
    prior = est.ps.poses.copy()
    est.predict(control)
    M = motion.control_covariance(control)
    for p in range(4):
        V = numeric_jacobian(lambda u, x=prior[p]: motion.move(x, u), control, wrap_rows=(2,))
        R = V @ M @ V.T
        np.testing.assert_allclose(est._R[p], R, rtol=1e-6, atol=1e-6 * np.abs(R).max())
        np.testing.assert_allclose(est._predicted[p], motion.move(prior[p], control))


def test_pose_update_is_the_information_form() -> None:
    """Sigma_x^-1 += H_x^T S^-1 H_x, mu_x += Sigma_x H_x^T S^-1 dz (the book's form)."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(3, 3)) * [20.0, 20.0, 0.05]
    cov = A @ A.T + np.diag([400.0, 400.0, 0.0025])
    H = rng.normal(size=(2, 3)) * [[1.0, 1.0, 100.0], [0.001, 0.001, 1.0]]
    S = np.diag([900.0, 1e-3])
    dz = np.array([15.0, 0.02])
    mean = np.array([10.0, 20.0, 0.3])
    L = H @ cov @ H.T + S
    m, c = pose_update(mean[None], cov[None], H.reshape(6, 1),
                       np.array([[L[0, 0]], [L[0, 1]], [L[1, 1]]]),
                       np.array([[S[0, 0]], [S[0, 1]], [S[1, 1]]]), dz[:, None])
    info = np.linalg.inv(np.linalg.inv(cov) + H.T @ np.linalg.inv(S) @ H)
    # each entry to round-off relative to its own scale (heading vs position variances)
    scale = np.sqrt(np.outer(np.diag(info), np.diag(info)))
    np.testing.assert_allclose(c[0] / scale, info / scale, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m[0], mean + info @ H.T @ np.linalg.inv(S) @ dz, rtol=1e-9)


# ---------------------------------------------------------------- the per-particle reference
def _sqrt_psd(C: np.ndarray) -> np.ndarray:
    lam, U = np.linalg.eigh(C)
    lam[lam <= 1e-12 * lam.max()] = 0.0  # round-off of a rank-deficient covariance
    return U @ np.diag(np.sqrt(lam)) @ U.T


def _best_assignment(acceptable: np.ndarray, score: np.ndarray, larger_is_better: bool
                     ) -> list[int]:
    """Mutual exclusion by exhaustive search over the acceptable pairings of one particle:
    the most pairings, then the best total score. acceptable, score (n, U); returns the slot
    of each observation (-1: none)."""
    n = len(acceptable)
    best: tuple[tuple[int, float], list[int]] | None = None

    def walk(i: int, taken: frozenset, pick: list[int], total: float) -> None:
        nonlocal best
        if i == n:
            pairs = sum(c >= 0 for c in pick)
            key = (pairs, total if larger_is_better else -total)
            if best is None or key > best[0]:
                best = (key, list(pick))
            return
        walk(i + 1, taken, [*pick, -1], total)
        for j in np.flatnonzero(acceptable[i]):
            if int(j) not in taken:
                walk(i + 1, taken | {int(j)}, [*pick, int(j)], total + float(score[i, j]))

    walk(0, frozenset(), [], 0.0)
    assert best is not None
    return best[1]


class ReferenceFastSLAM2:
    """Probabilistic Robotics table 13.3, one particle at a time. Per step and particle: every
    observation scored against the landmarks of the step's start at the predicted pose with
    Sigma_x = R_t (L = H_x R_t H_x^T + S); the step's associations decided from those scores
    (each alone, or under mutual exclusion by exhaustive search); the proposal then updated
    pair after pair, each time with the pair of smallest squared Mahalanobis distance against
    the proposal as it stands (linearised there, refused beyond the outlier gate). The likelihood rule accepts
    N(dz; 0, L) >= min_likelihood sqrt(det Q / det L). ``information_form``: the book's
    Sigma_x = (H_x^T S^-1 H_x + Sigma_x^-1)^-1 (needs an invertible R_t); else the equivalent
    Kalman form (Joseph's), which holds for the differential drive's rank-2 R_t. The random
    draws are the estimator's: per step the motion sample's controls for the whole set, then
    the proposal's standard normals (P, 3), then the resampling."""

    def __init__(self, params: FastSLAM2Params, rng: np.random.Generator,
                 information_form: bool) -> None:
        self.p, self.rng, self.info = params, rng, information_form
        P = params.particles
        poses = params.start_pose + rng.standard_normal((P, 3)) @ np.linalg.cholesky(
            params.start_cov).T
        self.particles = [{"pose": np.array([x, y, wrap_angle(t)]), "lw": -np.log(P), "lms": {}}
                          for x, y, t in poses]
        self.seen = 0
        self.gate = chi2_gate(params.gate_probability)
        self.outlier_gate = (np.inf if params.outlier_probability is None
                             else chi2_gate(params.outlier_probability))
        self.hypotheses_won = 0  # particle steps where a one-point hypothesis won

    def _decide(self, lls: np.ndarray, d2s: np.ndarray, allowed: np.ndarray
                ) -> tuple[list[int], np.ndarray]:
        """The slots (-1: none) from the scores (n, U) over the ``allowed`` pairings, and the
        acceptable pairings (n, U) (allowed or not)."""
        p = self.p
        if p.association == "likelihood":
            # the likelihood rule: N(dz; 0, L) >= min_likelihood sqrt(det Q / det L)
            ok = d2s <= -2.0 * np.log(2 * np.pi * np.sqrt(np.linalg.det(p.sensor.Q))
                                      * p.min_likelihood)
            score, larger = lls, True
        else:
            ok = d2s <= self.gate
            score, larger = d2s, False
        use = ok & allowed
        if p.assignment == "sequential":
            pick = [int(np.flatnonzero(use[i])[np.argmax(score[i, use[i]]) if larger
                                               else np.argmin(score[i, use[i]])])
                    if use[i].any() else -1 for i in range(len(use))]
        else:
            pick = _best_assignment(use, score, larger)
        return pick, ok

    def _scores(self, part: dict, ids: list, z: np.ndarray, mu: np.ndarray, cov: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, list]:
        """log N(dz; 0, L), dz^T L^-1 dz (n, U) and the linearisations of every pairing."""
        p, Q, d = self.p, self.p.sensor.Q, self.p.sensor.offset
        n, U = len(z), len(ids)
        lls, d2s = np.zeros((n, U)), np.zeros((n, U))
        parts: list = [[None] * U for _ in range(n)]
        for i, zi in enumerate(z):
            for c, j in enumerate(ids):
                m, C = part["lms"][j]["mean"], part["lms"][j]["cov"]
                Hx = mm.jacobian_pose(mu, m, d)
                Hm = mm.jacobian_landmark(mu, m, d)
                S = Q + Hm @ C @ Hm.T
                L = Hx @ cov @ Hx.T + S
                dz = mm.measurement_residual(zi, mm.expected_measurement(mu, m, d))
                lls[i, c] = mm.gaussian_log_likelihood(dz, L)
                d2s[i, c] = mm.mahalanobis_squared(dz, L)
                parts[i][c] = (Hx, S, L, dz)
        del p
        return lls, d2s, parts

    def _condition(self, mu: np.ndarray, cov: np.ndarray, Hx: np.ndarray, S: np.ndarray,
                   L: np.ndarray, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.info:
            cov = np.linalg.inv(Hx.T @ np.linalg.inv(S) @ Hx + np.linalg.inv(cov))
            mu = mu + cov @ Hx.T @ np.linalg.inv(S) @ dz
        else:
            K = cov @ Hx.T @ np.linalg.inv(L)
            A = np.eye(3) - K @ Hx
            mu, cov = mu + K @ dz, A @ cov @ A.T + K @ S @ K.T
        mu[2] = wrap_angle(mu[2])
        return mu, 0.5 * (cov + cov.T)

    def _plan(self, part: dict, ids: list, z: np.ndarray, mu: np.ndarray, cov: np.ndarray
              ) -> tuple[list[int], list[bool], np.ndarray]:
        """The plain plan, replaced by the best jointly compatible one-point hypothesis that
        pairs more observations. Returns slots, displaced flags and the d2s at (mu, cov)."""
        n, U = len(z), len(ids)
        lls, d2s, parts = self._scores(part, ids, z, mu, cov)
        pick, ok = self._decide(lls, d2s, np.ones((n, U), dtype=bool))
        displaced = [pick[i] < 0 and bool(ok[i].any()) for i in range(n)]
        best = None
        for i in range(n if n >= 2 else 0):
            s = int(np.argmin(d2s[i]))
            mu_s, cov_s = self._condition(mu.copy(), cov, *parts[i][s])
            lls2, d2s2, _ = self._scores(part, ids, z, mu_s, cov_s)
            allowed = np.ones((n, U), dtype=bool)
            allowed[i] = False
            if self.p.assignment == "exclusive":
                allowed[:, s] = False
            rest, ok2 = self._decide(lls2, d2s2, allowed)
            pairs = [(r, c) for r, c in enumerate(rest) if c >= 0]
            count = 1 + len(pairs)
            nis = d2s[i, s] + sum(d2s2[r, c] for r, c in pairs)
            total = lls[i, s] + sum(lls2[r, c] for r, c in pairs)
            if count <= sum(c >= 0 for c in pick) or nis > chi2_gate(self.p.gate_probability,
                                                                      2 * count):
                continue
            if best is None or (count, total) > best[0]:
                plan = list(rest)
                plan[i] = s
                flags = [rest[r] < 0 and bool(ok2[r].any()) and r != i for r in range(n)]
                best = ((count, total), plan, flags)
        if best is not None:
            pick, displaced = best[1], best[2]
            self.hypotheses_won += 1
        return pick, displaced, d2s

    def step(self, u: np.ndarray, z: np.ndarray) -> list[dict]:
        p, Q, d = self.p, self.p.sensor.Q, self.p.sensor.offset
        P = len(self.particles)
        controls = p.motion.sample_controls(u, P, self.rng)
        noise = self.rng.standard_normal((P, 3))
        out = []
        for k, part in enumerate(self.particles):
            x_prev = part["pose"]
            mu = p.motion.move(x_prev, u)
            V = p.motion.jacobian_control(x_prev, u)
            cov = V @ p.motion.control_covariance(u) @ V.T
            ids = sorted(part["lms"])  # the landmarks at the start of the step
            n, U = len(z), len(ids)
            if U:
                pick, displaced, _ = self._plan(part, ids, z, mu, cov)
            else:
                pick, displaced = [-1] * n, [False] * n
            chosen = [ids[c] if c >= 0 else -1 for c in pick]
            factors = [0.0] * n
            left = [i for i in range(n) if pick[i] >= 0]
            while left:  # the pair of smallest d2 against the proposal as it stands, first
                now = []
                for i in left:
                    m, C = part["lms"][chosen[i]]["mean"], part["lms"][chosen[i]]["cov"]
                    Hx = mm.jacobian_pose(mu, m, d)
                    Hm = mm.jacobian_landmark(mu, m, d)
                    S = Q + Hm @ C @ Hm.T
                    L = Hx @ cov @ Hx.T + S
                    dz = mm.measurement_residual(z[i], mm.expected_measurement(mu, m, d))
                    now.append((mm.mahalanobis_squared(dz, L), i, Hx, S, L, dz))
                d2_now, i, Hx, S, L, dz = min(now, key=lambda t: (t[0], t[1]))
                left.remove(i)
                if d2_now > self.outlier_gate:
                    chosen[i], displaced[i] = -1, True
                    continue
                mu, cov = self._condition(mu, cov, Hx, S, L, dz)
                factors[i] = mm.gaussian_log_likelihood(dz, L)
                part["lw"] += factors[i]
            if any(c >= 0 for c in chosen):
                x = mu + _sqrt_psd(cov) @ noise[k]
                x[2] = wrap_angle(x[2])
            else:
                x = p.motion.move(x_prev, controls[k])
            part["pose"] = x
            out.append({"mean": mu, "cov": cov, "chosen": chosen, "factors": factors,
                        "dropped": displaced})
            # the landmark EKFs at the drawn pose, existence counters as in FastSLAM 1.0
            for j in ids:
                lm = part["lms"][j]
                if p.sensor.in_field_of_view(mm.expected_measurement(x, lm["mean"], d)):
                    lm["counter"] -= 1
            for i, (zi, j) in enumerate(zip(z, chosen, strict=True)):
                if j >= 0:
                    lm = part["lms"][j]
                    H, Ql = jacobian_and_measurement_covariance(x, lm["mean"], lm["cov"], Q, d)
                    dz = mm.measurement_residual(zi, mm.expected_measurement(x, lm["mean"], d))
                    lm["mean"], lm["cov"] = ekf_update(lm["mean"], lm["cov"], H, Ql, dz)
                    lm["counter"] += 2
                    continue
                if not displaced[i]:
                    mean, C = new_landmark(x, zi, Q, d)
                    part["lms"][self.seen + i] = {"mean": mean, "cov": C, "counter": 1}
                part["lw"] += np.log(p.min_likelihood)
            part["lms"] = {j: lm for j, lm in part["lms"].items() if lm["counter"] >= 0}
        self.seen += len(z)
        lw = np.array([q["lw"] for q in self.particles])
        w = np.exp(lw - logsumexp(lw))
        for q, v in zip(self.particles, np.log(w), strict=True):
            q["lw"] = v
        for q, o in zip(self.particles, out, strict=True):
            o["log_weight"] = q["lw"]
        index = resampler(p.resampling)(w, self.rng)
        self.particles = [deepcopy(self.particles[j]) for j in index]
        for q in self.particles:
            q["lw"] = -np.log(P)
        return out


def _compare_with_reference(log: Log, params: FastSLAM2Params, information_form: bool,
                            seed: int) -> tuple[int, int, int]:
    """Run both side by side; returns the numbers of associated and of dropped observations,
    and of particle steps where a one-point hypothesis replaced the plain plan."""
    est = make_estimator("fastslam2", params, np.random.default_rng(seed))
    ref = ReferenceFastSLAM2(params, np.random.default_rng(seed), information_form)
    np.testing.assert_allclose(est.ps.poses, [q["pose"] for q in ref.particles], rtol=1e-12)
    associated = dropped = 0
    for k in range(log.num_steps):
        z = log.observations(k)
        ids_before = est.ps.ids.copy()
        est.predict(log.controls[k])
        est.correct(z)
        expected = ref.step(log.controls[k], z)
        prop = est.proposal
        for p, r in enumerate(expected):
            ids = [int(ids_before[p, c]) if c >= 0 else -1 for c in prop.choice[:, p]]
            assert ids == r["chosen"], (k, p)
            assert list(prop.dropped[:, p]) == r["dropped"], (k, p)
            np.testing.assert_allclose(prop.mean[p], r["mean"], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(prop.cov[p], r["cov"], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(prop.log_factor[:, p], r["factors"], rtol=1e-9,
                                       atol=1e-9)
            associated += sum(c >= 0 for c in r["chosen"])
            dropped += sum(r["dropped"])
        np.testing.assert_allclose(est.ps.poses, [q["pose"] for q in ref.particles],
                                   rtol=1e-9, atol=1e-9)
        for p, q in enumerate(ref.particles):
            lm_ids, means, covs = est.ps.landmarks_of(p)
            order = np.argsort(lm_ids)
            assert list(lm_ids[order]) == sorted(q["lms"])
            keys = sorted(q["lms"])
            np.testing.assert_allclose(means[order], [q["lms"][j]["mean"] for j in keys],
                                       rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(covs[order], [q["lms"][j]["cov"] for j in keys],
                                       rtol=1e-9, atol=1e-9)
    return associated, dropped, ref.hypotheses_won


@pytest.mark.parametrize("assignment", ["exclusive", "sequential"])
def test_matches_the_reference_on_the_lego_log(lego: Log, assignment: str) -> None:
    """Differential drive (rank-2 R_t): the Kalman form of the reference."""
    short = lego.head(40)
    params = FastSLAM2Params.from_log(short, particles=6, assignment=assignment)
    associated, _, _ = _compare_with_reference(short, params, information_form=False,
                                               seed=2)
    assert associated > 100


@pytest.mark.parametrize("association", ["likelihood", "mahalanobis"])
def test_matches_the_reference_with_odometry_increments(association: str) -> None:
    """Pose-increment odometry (full-rank R_t): the book's information form."""
    log = odometry_log(steps=60, seed=3)
    params = FastSLAM2Params.from_log(log, particles=5, association=association)
    associated, _, _ = _compare_with_reference(log, params, information_form=True, seed=5)
    assert associated > 100


@pytest.mark.parametrize("assignment", ["exclusive", "sequential"])
def test_matches_the_reference_with_displacements_and_the_outlier_gate(assignment: str) -> None:
    """Clutter beside the landmarks and a tight outlier gate: displaced and refused
    observations, dropped alike by both."""
    log = close_clutter_log(steps=60, seed=4)
    params = FastSLAM2Params.from_log(log, particles=5, assignment=assignment,
                                      outlier_probability=0.9)
    associated, dropped, _ = _compare_with_reference(log, params, information_form=False,
                                                     seed=1)
    assert associated > 100 and dropped > 5


@pytest.mark.parametrize("assignment", ["exclusive", "sequential"])
def test_matches_the_reference_where_one_point_hypotheses_win(assignment: str) -> None:
    """A sensor far more accurate than the motion (benchmarks/fastslam2_study.py's arena):
    predicted poses off by more than the gate, jointly compatible hypotheses."""
    scenario = load_scenario("arena")
    sensor = replace(scenario.sensor, sigma_range=18.0, sigma_bearing=np.radians(2.0))
    motion = replace(scenario.motion, motion_factor=0.35, turn_factor=0.6)
    log = simulate_seeded(replace(scenario, sensor=sensor, motion=motion, steps=60), 2)
    params = FastSLAM2Params.from_log(log, particles=4, assignment=assignment)
    associated, _, won = _compare_with_reference(log, params, information_form=False, seed=2)
    assert associated > 100 and won >= 3


# ---------------------------------------------------------------- behaviour
def test_same_seed_same_numbers_and_only_the_generator() -> None:
    log = synthetic_log(steps=60, clutter=0.3)
    params = FastSLAM2Params.from_log(log, particles=20)
    runs = []
    for _ in range(2):
        np.random.seed(1)  # noqa: NPY002 - the global state must not matter
        trace = run_estimator(log, "fastslam2", params, np.random.default_rng(7))
        np.random.seed(2)  # noqa: NPY002
        runs.append(trace)
    np.testing.assert_array_equal(runs[0].poses, runs[1].poses)
    np.testing.assert_array_equal(runs[0].associations, runs[1].associations)
    other = run_estimator(log, "fastslam2", params, np.random.default_rng(8))
    assert not np.array_equal(other.poses, runs[0].poses)


def test_standing_still_draws_the_predicted_pose() -> None:
    """With zero control the differential drive's R_t is 0: the proposal has no spread."""
    log = synthetic_log(steps=30)
    params = FastSLAM2Params.from_log(log, particles=8)
    est = FastSLAM2(params, np.random.default_rng(1))
    for k in range(10):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    before = est.ps.poses.copy()
    est.predict(np.zeros(2))
    est.correct(log.observations(10))
    assert est.proposal.drawn.any()
    np.testing.assert_array_equal(est.proposal.cov, 0.0)
    np.testing.assert_allclose(est.proposal.mean[est.proposal.drawn],
                               before[est.proposal.drawn], atol=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_maps_the_synthetic_world(seed: int) -> None:
    log = synthetic_log()
    params = FastSLAM2Params.from_log(log, particles=10)
    trace = run_estimator(log, "fastslam2", params, np.random.default_rng(seed))
    err = np.linalg.norm(trace.poses[:, :2] - log.truth_xy, axis=1)
    assert np.sqrt(np.mean(err**2)) < 50.0
    assert len(trace.final.landmark_ids) == 8


def test_oracle_associations_weigh_with_the_proposal() -> None:
    log = synthetic_log(steps=80, clutter=0.2)
    params = FastSLAM2Params.from_log(log, particles=10)
    trace = run_estimator(log, "fastslam2", params, np.random.default_rng(2), oracle=True)
    assert len(trace.final.landmark_ids) == len(np.unique(log.truth_ids[log.truth_ids >= 0]))
    err = np.linalg.norm(trace.poses[:, :2] - log.truth_xy, axis=1)
    assert np.sqrt(np.mean(err**2)) < 60.0


# ---------------------------------------------------------------- the budgets
@pytest.mark.parametrize("rank", [3, 2])
def test_batch_chain_is_the_one_at_a_time_update_linear_about_the_start(rank: int) -> None:
    """Each pair of a batch round meets the proposal after the pairs before it, all
    linearised at the round's start: the Kalman (Joseph) update one pair at a time with
    h(x) = h(mu_0) + H (x - mu_0), for a full-rank and a rank-2 (differential drive) Sigma_0;
    the first pair beyond the gate stops the batch."""
    rng = np.random.default_rng(rank)
    A, B = 4, 7
    mean = rng.normal(size=(A, 3)) * [100.0, 100.0, 0.3]
    covs = np.array([V @ V.T for V in rng.normal(size=(A, 3, rank)) * [[30.0], [30.0], [0.05]]])
    hx = rng.normal(size=(6, A, B)) * np.array([1.0, 1.0, 500.0, 1e-3, 1e-3, 1.0])[:, None, None]
    X = rng.normal(size=(A, B, 2, 2)) * [[200.0], [0.05]]
    S = X @ np.swapaxes(X, -1, -2) + np.diag([100.0, 1e-4])
    dz = rng.normal(size=(2, A, B)) * np.array([150.0, 0.05])[:, None, None]
    valid = np.arange(B) < np.array([7, 5, 1, 3])[:, None]
    entries = np.stack([S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]])
    for gate in (np.inf, 3.0):
        d2, ll, stop, m, c = batch_chain(mean, sqrt_psd(covs), hx, entries, dz, valid, gate)
        for a in range(A):
            mu, cov = mean[a].copy(), covs[a].copy()
            end = int(valid[a].sum())
            for j in range(end):
                H = hx[:, a, j].reshape(2, 3)
                nu = dz[:, a, j] - H @ (mu - mean[a])
                L = H @ cov @ H.T + S[a, j]
                want = nu @ np.linalg.solve(L, nu)
                np.testing.assert_allclose(d2[a, j], want, rtol=1e-8)
                np.testing.assert_allclose(ll[a, j], -0.5 * want - np.log(2 * np.pi)
                                           - 0.5 * np.log(np.linalg.det(L)), rtol=1e-10)
                if want > gate:
                    end = j
                    break
                K = cov @ H.T @ np.linalg.inv(L)
                A_ = np.eye(3) - K @ H
                mu, cov = mu + K @ nu, A_ @ cov @ A_.T + K @ S[a, j] @ K.T
            assert stop[a] == end
            mu[2] = wrap_angle(mu[2])
            np.testing.assert_allclose(m[a], mu, rtol=0, atol=1e-9)
            scale = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
            np.testing.assert_allclose(c[a] / scale, cov / scale, rtol=0, atol=1e-12)


def _log_of(est_log: Log, params: FastSLAM2Params, seed: int) -> tuple[np.ndarray, np.ndarray]:
    trace = run_estimator(est_log, "fastslam2", params, np.random.default_rng(seed))
    return trace.poses, trace.associations


def test_within_the_proposal_budget_nothing_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Steps of at most PROPOSAL_SEQUENTIAL_PAIRS pairs per particle take them one at a time:
    lifting the budget changes no number."""
    log = close_clutter_log(steps=40, seed=4)
    assert np.diff(log.obs_start).max() <= PROPOSAL_SEQUENTIAL_PAIRS
    params = FastSLAM2Params.from_log(log, particles=8, outlier_probability=0.95)
    budgeted = _log_of(log, params, 3)
    monkeypatch.setattr(fs2, "PROPOSAL_SEQUENTIAL_PAIRS", 10**9)
    lifted = _log_of(log, params, 3)
    np.testing.assert_array_equal(budgeted[0], lifted[0])
    np.testing.assert_array_equal(budgeted[1], lifted[1])


def test_batch_rounds_follow_the_one_at_a_time_proposal(monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    """Budget 0, every step in batch rounds, against the one-at-a-time path from the same
    state: the same associations; up to three pairs (batches of one) the same update to
    round-off; beyond, the difference of the linearisation at the round's start: a small
    fraction of the proposal's standard deviation, also for the odometry log's predicted
    headings that are up to 2 rad uncertain (the first pairs go one by one)."""
    for log, tol_sigma, tol_log in ((close_clutter_log(steps=60, seed=4), 1e-3, 1e-3),
                                    (odometry_log(steps=40, seed=3), 0.1, 0.5)):
        params = FastSLAM2Params.from_log(log, particles=6)
        est = make_estimator("fastslam2", params, np.random.default_rng(3))
        batched = 0
        for k in range(log.num_steps):
            est.predict(log.controls[k])
            other = deepcopy(est)
            monkeypatch.setattr(fs2, "PROPOSAL_SEQUENTIAL_PAIRS", 0)
            other.correct(log.observations(k))
            monkeypatch.setattr(fs2, "PROPOSAL_SEQUENTIAL_PAIRS", PROPOSAL_SEQUENTIAL_PAIRS)
            est.correct(log.observations(k))
            a, b = est.proposal, other.proposal
            np.testing.assert_array_equal(a.choice, b.choice)
            np.testing.assert_array_equal(a.dropped, b.dropped)
            pairs = (a.choice >= 0).sum(axis=0)
            few = pairs <= 3
            np.testing.assert_allclose(b.mean[few], a.mean[few], rtol=0, atol=1e-9)
            np.testing.assert_allclose(b.log_factor[:, few], a.log_factor[:, few], atol=1e-9)
            sigma = np.sqrt(np.diagonal(a.cov, axis1=1, axis2=2))
            off = np.abs(b.mean - a.mean)
            off[:, 2] = np.abs(wrap_angle(off[:, 2]))
            assert np.all(off <= tol_sigma * sigma + 1e-9)
            np.testing.assert_allclose(b.log_factor.sum(axis=0), a.log_factor.sum(axis=0),
                                       rtol=0, atol=tol_log)
            batched += int((pairs > 3).sum())
        assert batched > 10


def wide_dense_log(steps: int, clutter: float) -> Log:
    """The dense scenario with 100 landmarks at least 0.6 m apart, a +-90 deg field of view
    and 4.5 m range: about 50 observations a step, past PROPOSAL_SEQUENTIAL_PAIRS."""
    scenario = load_scenario("dense")
    sensor = replace(scenario.sensor, fov_min=-np.pi / 2, fov_max=np.pi / 2, max_range=4.5)
    layout = replace(scenario.layout, count=100, min_spacing=0.6)
    return simulate_seeded(replace(scenario, sensor=sensor, layout=layout, steps=steps,
                                   clutter_rate=clutter), 1)


def test_a_clutter_step_past_the_budget_still_associates_the_true_landmarks(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """About 70 observations a step (20 of them clutter), past PROPOSAL_SEQUENTIAL_PAIRS: the
    best particle associates the true detections with the landmarks their earlier
    detections started (as the one-at-a-time path: the associations come before the
    proposal), and each step's proposal stays within a small fraction of its standard
    deviation of the one-at-a-time proposal from the same state."""
    log = wide_dense_log(steps=14, clutter=20.0)
    params = FastSLAM2Params.from_log(log, particles=10)
    est = make_estimator("fastslam2", params, np.random.default_rng(1))
    truth = log.truth_ids
    right = wrong = batched = 0
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        exact = deepcopy(est)
        monkeypatch.setattr(fs2, "PROPOSAL_SEQUENTIAL_PAIRS", 10**9)
        exact.correct(log.observations(k))
        monkeypatch.setattr(fs2, "PROPOSAL_SEQUENTIAL_PAIRS", PROPOSAL_SEQUENTIAL_PAIRS)
        out = est.correct(log.observations(k))
        a, b = est.proposal, exact.proposal
        np.testing.assert_array_equal(a.choice, b.choice)
        batched += int(((a.choice >= 0).sum(axis=0) > PROPOSAL_SEQUENTIAL_PAIRS).sum())
        sigma = np.sqrt(np.diagonal(b.cov, axis1=1, axis2=2))
        off = np.abs(a.mean - b.mean)
        off[:, 2] = np.abs(wrap_angle(off[:, 2]))
        assert np.all(off <= 0.05 * sigma)
        lo = log.obs_start[k]
        t = truth[lo:log.obs_start[k + 1]]
        old = (t >= 0) & (out.landmark_ids >= 0) & (out.landmark_ids < lo)
        same = truth[out.landmark_ids[old]] == t[old]
        right, wrong = right + int(same.sum()), wrong + int((~same).sum())
    assert batched > 50
    assert right > 0.8 * (right + wrong)



def accurate_arena_log(steps: int, clutter: float, seed: int = 2) -> Log:
    """The arena with a sensor far more accurate than the motion (predicted poses off by more
    than the gate, where one-point hypotheses matter) and ``clutter`` false detections a
    step."""
    scenario = load_scenario("arena")
    sensor = replace(scenario.sensor, sigma_range=18.0, sigma_bearing=np.radians(2.0))
    motion = replace(scenario.motion, motion_factor=0.35, turn_factor=0.6)
    return simulate_seeded(replace(scenario, sensor=sensor, motion=motion, steps=steps,
                                   clutter_rate=clutter), seed)


def _plans_agree(log: Log, params: FastSLAM2Params) -> dict[str, int]:
    """Run the log; at each step where the gated plan applies, compare it with the dense plan
    from the same state. Returns how often the gated path decided, fell back, and where it
    decided, how often a hypothesis replaced a particle's plain plan."""
    est = make_estimator("fastslam2", params, np.random.default_rng(2))
    seen = {"gated": 0, "fallback": 0, "replaced": 0}
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        z = log.observations(k)
        n, U = len(z), est.ps.used
        per = max(1, fs2.HYPOTHESIS_PAIRINGS // max(n * U, 1))
        if n >= 2 and U and per < n:
            rows = np.arange(est.ps.num_particles)
            mu, cov = est._predicted.copy(), est._R.copy()
            gated = est._plan_step_gated(z, rows, mu, cov, per)
            dense = est._plan_step_dense(z, rows, mu, cov)
            if gated is None:
                seen["fallback"] += 1
            else:
                seen["gated"] += 1
                np.testing.assert_array_equal(gated[0], dense[0])
                np.testing.assert_array_equal(gated[1], dense[1])
                d2, ll, ok = est._scores(z, mu, cov, rows)
                plain = est._decide(d2, np.where(ok, ll, -np.inf), ok)
                seen["replaced"] += int((gated[0] != plain).any(axis=0).sum())
        est.correct(z)
    return seen


@pytest.mark.parametrize("association", ["likelihood", "mahalanobis"])
@pytest.mark.parametrize("assignment", ["exclusive", "sequential"])
def test_the_gated_plan_is_the_dense_plan(association: str, assignment: str) -> None:
    """About 35 observations a step (30 of them clutter): past HYPOTHESIS_PAIRINGS, the plan
    from the acceptable pairings alone is the plan from every pairing."""
    log = accurate_arena_log(steps=25, clutter=30.0)
    params = FastSLAM2Params.from_log(log, particles=5, association=association,
                                      assignment=assignment)
    seen = _plans_agree(log, params)
    assert seen["gated"] >= 20


@pytest.mark.parametrize("association", ["likelihood", "mahalanobis"])
@pytest.mark.parametrize("assignment", ["exclusive", "sequential"])
def test_the_gated_plan_adopts_the_hypotheses_of_the_dense_plan(
        association: str, assignment: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A small budget (one seed per particle) on a quiet log, and every hypothesis jointly
    compatible: hypotheses that pair more replace plain plans in both paths alike; where no
    observation has an acceptable slot, the gated path cannot tell the seeds and leaves the
    step to the dense one."""
    monkeypatch.setattr(fs2, "HYPOTHESIS_PAIRINGS", 64)
    monkeypatch.setattr(FastSLAM2, "_joint_gate", lambda self, m: np.full(np.shape(m), np.inf))
    log = accurate_arena_log(steps=80, clutter=3.0)
    params = FastSLAM2Params.from_log(log, particles=6, association=association,
                                      assignment=assignment)
    seen = _plans_agree(log, params)
    assert seen["gated"] >= 50 and seen["fallback"] >= 1
    assert seen["replaced"] >= 3


def test_copies_share_one_proposal() -> None:
    """Particles that resampling copied from one parent get the plan and proposal computed
    for the first of them: the same numbers as computing each particle's own, and a
    correction without a prediction before it shares nothing."""
    log = close_clutter_log(steps=30, seed=4)
    params = FastSLAM2Params.from_log(log, particles=12, outlier_probability=0.95)
    est = make_estimator("fastslam2", params, np.random.default_rng(5))
    shared, resampled = 0, None
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        shared += 12 - len(np.unique(est._step_copies))
        own = deepcopy(est)
        own._step_copies = np.arange(12)
        est.correct(log.observations(k))
        own.correct(log.observations(k))
        for name in ("mean", "cov", "choice", "dropped", "log_factor", "drawn", "noise"):
            np.testing.assert_array_equal(getattr(est.proposal, name),
                                          getattr(own.proposal, name))
        np.testing.assert_array_equal(est.ps.poses, own.ps.poses)
        np.testing.assert_array_equal(est.ps.log_weights, own.ps.log_weights)
        if len(np.unique(est._copies)) < 12 and len(log.observations(k)):
            resampled = (deepcopy(est), log.observations(k))
    assert shared > 20
    # after a resampling that made copies, a correction with no prediction before it shares
    # nothing: the copies' x_hat and R_t are still those of the particles before resampling
    est, z = resampled
    np.testing.assert_array_equal(est._step_copies, np.arange(12))
    own = deepcopy(est)
    own._copies = np.arange(12)
    est.correct(z)
    own.correct(z)
    np.testing.assert_array_equal(est.proposal.mean, own.proposal.mean)
