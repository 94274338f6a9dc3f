"""Tests of the GTSAM smoother's association (estimators/gtsam_smoother.py): mutual exclusion
against brute force, JCBB on the joint marginal, the outlier gate, the sequential rule, and the
revision of past associations (merging a landmark started twice)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X
from test_gtsam_smoother import LANDMARKS, drive, synthetic_log, synthetic_params, with_outlier

import estimators.gtsam_smoother as gs
from comparisons.logs.log import CLUTTER
from comparisons.runner import run_estimator
from estimators.association import acceptable, chi2_gate, choose_landmark
from estimators.jcbb import jcbb, null_density, pair_innovations
from estimators.landmarks import HITS
from estimators.models import expected_measurement, gaussian_log_likelihood, mahalanobis_squared


@pytest.fixture(scope="module")
def log():
    return synthetic_log(clutter_every=7)


def scores_before_correct(est: gs.GtsamSmoother, z: np.ndarray, joint: bool = False):
    """What ``correct`` scores, computed from the estimator's state after ``predict``: the
    candidates (every active landmark; prefilter off), dz, S, Sigma, pose."""
    dS, odo_cov = est._pending
    S_pred = est.S.compose(dS)
    pose = np.array([S_pred.x(), S_pred.y(), S_pred.theta()])
    cand = np.flatnonzero(~est.pruned)
    dz, S, Sigma = est._innovations(z, pose, dS, odo_cov, cand, joint=joint)
    return cand, dz, S, Sigma, pose


def brute_force_exclusive(ll: np.ndarray, d2: np.ndarray, criterion: str, min_lik: float,
                          gate: float) -> np.ndarray:
    """Every injective assignment of the observations to candidates or none with accepted
    pairings only: the most pairings, then the best total score."""
    n, C = ll.shape
    ok = acceptable(ll, d2, criterion, min_lik, gate)
    best, best_key = None, None
    for choice in itertools.product(range(-1, C), repeat=n):
        used = [c for c in choice if c >= 0]
        if len(used) != len(set(used)) or any(c >= 0 and not ok[i, c]
                                              for i, c in enumerate(choice)):
            continue
        total = sum((ll[i, c] if criterion == "likelihood" else -d2[i, c])
                    for i, c in enumerate(choice) if c >= 0)
        key = (len(used), total)
        if best_key is None or key > best_key:
            best, best_key = choice, key
    return np.array(best)


@pytest.mark.parametrize("criterion", ["likelihood", "mahalanobis"])
def test_exclusive_matches_brute_force(log, criterion):
    """Two observations near one landmark (its true one and a second close by) and one of
    another: one of the two gets the landmark, the other is dropped, not started."""
    params = synthetic_params(log, association=criterion, prefilter=False)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=30)
    est.predict(log.controls[30])
    truth_pose = np.array([*log.truth_xy[30], log.truth_heading[30]])
    z_true = expected_measurement(truth_pose, LANDMARKS[[0, 4]], gs_offset(log))
    z = np.vstack([z_true[0], z_true[0] + [20.0, 0.01], z_true[1]])
    cand, dz, S, _, _ = scores_before_correct(est, z)
    ll, d2 = gaussian_log_likelihood(dz, S), mahalanobis_squared(dz, S)
    expected = brute_force_exclusive(ll, d2, criterion, params.min_likelihood, est.gate)
    seq = choose_landmark(ll, d2, criterion, params.min_likelihood, est.gate)
    assert seq[0] == seq[1] >= 0, "the case must be a conflict for the per-observation rule"
    n_before = len(est.tracks)
    out = est.correct(z)
    want = np.where(expected >= 0, cand[np.maximum(expected, 0)], -1)
    np.testing.assert_array_equal(out.landmark_ids, want)
    assert np.count_nonzero(want >= 0) == 2
    assert not out.is_new.any() and len(est.tracks) == n_before   # displaced: dropped


def gs_offset(log) -> float:
    return float(log.sensor.offset)


def test_sequential_is_the_per_observation_rule(log):
    """assignment = "sequential": each observation alone (choose_landmark), so two observations
    may take one landmark; the graph gets both factors."""
    params = synthetic_params(log, assignment="sequential", prefilter=False)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=30)
    est.predict(log.controls[30])
    truth_pose = np.array([*log.truth_xy[30], log.truth_heading[30]])
    z0 = expected_measurement(truth_pose, LANDMARKS[0], gs_offset(log))
    z = np.vstack([z0, z0 + np.array([20.0, 0.01])])
    cand, dz, S, _, _ = scores_before_correct(est, z)
    seq = choose_landmark(gaussian_log_likelihood(dz, S), mahalanobis_squared(dz, S),
                          "likelihood", params.min_likelihood, est.gate)
    out = est.correct(z)
    np.testing.assert_array_equal(out.landmark_ids, cand[seq])
    assert out.landmark_ids[0] == out.landmark_ids[1]


def test_sequential_run_follows_the_rule_at_every_step(log):
    """Over a whole short run in sequential mode (with the pre-gate), every step's associations
    are those of choose_landmark on the exact innovations against all active landmarks."""
    params = synthetic_params(log, assignment="sequential")
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    for k in range(40):
        est.predict(log.controls[k])
        z = log.observations(k)
        active = np.flatnonzero(~est.pruned)
        want = np.full(len(z), -1)
        if len(active):
            cand, dz, S, _, _ = scores_before_correct(est, z)
            c = choose_landmark(gaussian_log_likelihood(dz, S), mahalanobis_squared(dz, S),
                                "likelihood", params.min_likelihood, est.gate)
            want = np.where(c >= 0, cand[np.maximum(c, 0)], -1)
        first = len(est.tracks)
        out = est.correct(z)
        old = ~out.is_new
        np.testing.assert_array_equal(out.landmark_ids[old], want[old])
        assert np.all(want[out.is_new] == -1)
        assert np.all(out.landmark_ids[out.is_new] >= first)


@pytest.mark.parametrize("order", ["given", "fewest_candidates"])
@pytest.mark.parametrize("objective", ["likelihood", "pairings"])
def test_jcbb_path_chooses_what_jcbb_chooses(log, objective, order):
    """association = "jcbb": the step's choice is jcbb on (nu, H) of the shared model and the
    world-frame joint marginal of (new pose, candidates), with the objective's null density;
    jointly incompatible or displaced observations are dropped."""
    params = synthetic_params(log, association="jcbb", prefilter=False, jcbb_objective=objective,
                              jcbb_order=order)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=30)
    est.predict(log.controls[30])
    truth_pose = np.array([*log.truth_xy[30], log.truth_heading[30]])
    z_true = expected_measurement(truth_pose, LANDMARKS[[0, 4]], gs_offset(log))
    z = np.vstack([z_true[0], z_true[0] + [20.0, 0.01], z_true[1], [900.0, 0.3]])
    cand, _, _, Sigma, pose = scores_before_correct(est, z, joint=True)
    nu, H = pair_innovations(pose, est.lm_mean[cand], z, 0.0)
    result = jcbb(nu, H, Sigma, log.sensor.Q, params.gate_probability,
                  max_nodes=params.jcbb_max_nodes, null_density=null_density(params),
                  order=order)
    assert result.objective == objective
    assert result.num_pairings >= 2 and result.displaced.any()
    n_before = len(est.tracks)
    out = est.correct(z)
    paired = result.landmark >= 0
    np.testing.assert_array_equal(out.landmark_ids[paired], cand[result.landmark[paired]])
    np.testing.assert_array_equal(out.landmark_ids[result.displaced], -1)
    new = ~paired & ~result.displaced
    assert np.all(out.is_new == new)
    assert len(est.tracks) == n_before + int(new.sum())


def test_jcbb_order_reaches_the_search(log, jcbb_calls):
    """``jcbb_order`` is the order the smoother's JCBB call decides the observations in, and
    the call starts from the choice under mutual exclusion, as EKF-SLAM's does
    (``estimators.jcbb.estimator_jcbb``)."""
    for order in ("fewest_candidates", "given"):
        params = synthetic_params(log, association="jcbb", jcbb_order=order)
        jcbb_calls.clear()
        drive(gs.GtsamSmoother(params, np.random.default_rng(0)), log, steps=20)
        assert jcbb_calls and {c["order"] for c in jcbb_calls} == {order}
        assert all(c["initial"] is not None for c in jcbb_calls)


def test_joint_covariance_is_the_batch_joint_marginal(log):
    """Sigma (JCBB's P) is the batch joint marginal of (new pose, candidates) after adding the
    odometry factor, with the pose block rotated into the world frame."""
    params = synthetic_params(log, relinearize_threshold=0.0, relinearize_skip=1)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=25)
    for _ in range(5):
        est.isam.update()
    est._cache(full=True)
    est.predict(log.controls[25])
    dS, odo_cov = est._pending
    cand, _, _, Sigma, pose = scores_before_correct(est, log.observations(25), joint=True)
    graph = gtsam.NonlinearFactorGraph()
    graph.push_back(est.graph)
    graph.add(gtsam.BetweenFactorPose2(X(est.k), X(est.k + 1), dS,
                                       gtsam.noiseModel.Gaussian.Covariance(odo_cov)))
    values = est.isam.calculateEstimate()
    values.insert(X(est.k + 1), est.S.compose(dS))
    joint = gtsam.Marginals(graph, values).jointMarginalCovariance(
        [X(est.k + 1), *[L(int(j)) for j in cand]]).fullMatrix()
    T = np.eye(3 + 2 * len(cand))
    T[:3, :3] = gs.body_to_world(pose[2])
    np.testing.assert_allclose(Sigma, T @ joint @ T.T, rtol=1e-5, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(Sigma) > 0)


# --- the outlier gate -------------------------------------------------------------------------
def test_outlier_gate_refuses_a_gross_outlier_in_an_oracle_run(log):
    truth = log.truth_ids
    bad, i = with_outlier(log)
    moved = {}
    for p in (None, 0.999):
        params = synthetic_params(bad, outlier_probability=p)
        trace = run_estimator(bad, "gtsam", params, np.random.default_rng(0), oracle=True)
        final = trace.final
        first = int(np.flatnonzero(truth == 0)[0])
        lm = final.landmarks[list(final.landmark_ids).index(int(trace.associations[first]))]
        moved[p] = np.linalg.norm(lm - LANDMARKS[0])
        real = truth >= 0
        others = real.copy()
        others[i] = False
        if p is None:
            assert trace.associations[i] >= 0
        else:
            assert trace.associations[i] == -1 and np.isnan(trace.nis[i])
            # ... and nothing else is refused
            assert np.all(final.associations[others] >= 0)
    assert moved[0.999] < 0.5 * moved[None]


def test_outlier_gate_refuses_in_own_association(log):
    """A gross outlier that the (loose) association rule pairs is refused: no update and no new
    landmark."""
    params = synthetic_params(log, association="mahalanobis", gate_probability=1 - 1e-12,
                              outlier_probability=0.999, prefilter=False)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=30)
    est.predict(log.controls[30])
    truth_pose = np.array([*log.truth_xy[30], log.truth_heading[30]])
    z = expected_measurement(truth_pose, LANDMARKS[[0]], gs_offset(log)) + np.array([260.0, 0.0])
    _, dz, S, _, _ = scores_before_correct(est, z)
    d2 = mahalanobis_squared(dz, S)[0]
    assert est.outlier_gate < d2.min() <= est.gate      # paired by the rule, beyond the gate
    n_before = len(est.tracks)
    out = est.correct(z)
    assert out.landmark_ids.tolist() == [-1] and not out.is_new.any()
    assert len(est.tracks) == n_before


# --- revision --------------------------------------------------------------------------------
def run_with_duplicates(log, revise: bool, split_at: int = 12, revise_every: int | None = None,
                        **overrides):
    """A run in which every landmark seen at step ``split_at`` is started a second time (the
    gate closed for that one step), then association as usual."""
    params = synthetic_params(log, association="mahalanobis", revise=revise,
                              revise_every=revise_every, **overrides)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        if k == split_at:
            gate, pregate = est.gate, est.pregate
            est.gate = est.pregate = 0.0
            est.correct(log.observations(k))
            est.gate, est.pregate = gate, pregate
        else:
            est.correct(log.observations(k))
    return est, est.finish()


def test_revision_merges_a_landmark_started_twice():
    log = synthetic_log()          # no clutter: every observation is of a true landmark
    truth = log.truth_ids
    split_at = 12
    at = slice(log.obs_start[split_at], log.obs_start[split_at + 1])
    first = np.array([int(np.flatnonzero(truth == t)[0]) for t in truth[at]])
    # without pruning, so that both copies stay candidates (a pruned copy is not merged)
    plain_est, plain = run_with_duplicates(log, revise=False, split_at=split_at,
                                           existence_counters=False)
    assert np.all(plain_est.online_history[split_at] >= len(LANDMARKS) - 1)   # all started
    assert np.all(plain.associations[at] != plain.associations[first])
    # Revised soon after the split: copies that share a landmark's observations for long drift
    # apart (each takes the observations on its side) until the test tells them apart.
    est, final = run_with_duplicates(log, revise=True, split_at=split_at, revise_every=5,
                                     existence_counters=False)
    assert final.status == "ok"
    assert final.info["merged_landmarks"] >= 1
    # the duplicates' observations point at the first landmark of their true landmark
    np.testing.assert_array_equal(final.associations[at], final.associations[first])
    for t in range(len(LANDMARKS)):
        values, counts = np.unique(final.associations[truth == t], return_counts=True)
        assert values[np.argmax(counts)] in final.landmark_ids
        plain_values = np.unique(plain.associations[truth == t])
        assert len(values) <= len(plain_values)
    assert len(final.landmarks) < len(plain.landmarks)
    # the graph holds exactly the revised associations
    from test_gtsam_smoother import observation_factor_keys
    steps = log.obs_step + 1
    used = final.associations >= 0
    want = sorted(zip(steps[used].tolist(), final.associations[used].tolist(), strict=True))
    assert sorted(observation_factor_keys(est.graph)) == want
    # a merge alone revises no association: merged ids read as their survivor
    renamed = np.count_nonzero(np.concatenate(est.online_history) != final.associations)
    assert final.info["revised_associations"] < renamed
    err = np.linalg.norm(final.trajectory[:, :2] - log.truth_xy, axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 60.0


def test_a_revision_cholesky_cannot_take_goes_on_with_qr(monkeypatch):
    """A revised graph whose marginals Cholesky cannot take (a landmark the re-optimisation put
    next to a pose that observes it): the run goes on with QR, the revision kept, as after an
    update that Cholesky cannot factor."""
    from test_gtsam_smoother import Failing

    log = synthetic_log()
    _, reference = run_with_duplicates(log, revise=True, split_at=12, revise_every=5,
                                       existence_counters=False)
    real = gs.GtsamSmoother._rebuild_from
    broken = []

    def rebuild_then_fail(self, *args, **kwargs):
        used = real(self, *args, **kwargs)
        if used is not None and self.isam_params.getFactorization() == "CHOLESKY":
            self.isam = Failing.making("marginalCovariance")(self.isam)
            broken.append(len(self.assoc_history))
        return used

    monkeypatch.setattr(gs.GtsamSmoother, "_rebuild_from", rebuild_then_fail)
    est, final = run_with_duplicates(log, revise=True, split_at=12, revise_every=5,
                                     existence_counters=False)
    assert len(broken) == 1                      # after it, the run is on QR
    assert final.status == "ok" and not est.failures
    assert final.info["factorization"] == "QR" and final.info["merged_landmarks"] >= 1
    np.testing.assert_array_equal(final.associations, reference.associations)
    np.testing.assert_allclose(final.trajectory, reference.trajectory, atol=1e-6)


def test_a_cache_failure_after_the_final_revision_does_not_fail_the_run(monkeypatch):
    """After the revision in finish no step needs the cached estimate: where GTSAM cannot give
    it, the failure is recorded and the batch solve runs from the revised graph, which gives
    the same result as when the cache succeeds; during the run the same failure fails the
    smoother (its next step needs the estimate)."""
    log = synthetic_log()
    split_at = log.num_steps - 6      # duplicates that only the revision in finish merges
    _, reference = run_with_duplicates(log, revise=True, split_at=split_at, revise_every=1000,
                                       existence_counters=False)
    assert reference.info["merged_landmarks"] >= 1 and reference.status == "ok"
    assert reference.info["revisions"] == 1

    def refuse(self):
        raise RuntimeError("no marginal (injected)")

    monkeypatch.setattr(gs.GtsamSmoother, "_cache_rebuilt", refuse)
    est, final = run_with_duplicates(log, revise=True, split_at=split_at, revise_every=1000,
                                     existence_counters=False)
    assert final.status == "ok" and est.failed is None
    assert est.failures == ["cache after a revision at the end: no marginal (injected)"]
    assert final.info["merged_landmarks"] == reference.info["merged_landmarks"]
    np.testing.assert_array_equal(final.associations, reference.associations)
    np.testing.assert_allclose(final.trajectory, reference.trajectory, atol=1e-6)
    # a periodic revision's cache failure fails the smoother
    est, final = run_with_duplicates(log, revise=True, split_at=12, revise_every=5,
                                     existence_counters=False)
    assert est.failed is not None and est.failed.startswith("failed after a revision at step")
    assert final.status == est.failed


def test_revision_keeps_landmarks_seen_in_one_step_apart():
    """Two landmarks observed in the same step are never merged, however close: two true
    landmarks 60 apart (2 range sigmas) both observed at every step stay two."""
    log = synthetic_log()
    params = synthetic_params(log, association="mahalanobis", revise=True, revise_every=20,
                              merge_probability=1 - 1e-9)
    trace = run_estimator(log, "gtsam", params, np.random.default_rng(0))
    final = trace.final
    # every true landmark keeps its own id (they are seen together at many steps)
    firsts = {int(np.unique(final.associations[log.truth_ids == t])[0])
              for t in range(len(LANDMARKS))}
    assert len(firsts) == len(LANDMARKS)
    assert final.info["revisions"] >= log.num_steps // 20


def test_periodic_revision_runs_online(log):
    params = synthetic_params(log, revise=True, revise_every=15)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, steps=45)
    assert est.revisions == 3
    final = est.finish()
    assert final.status == "ok" and final.info["revisions"] == 4
    assert len(final.associations) == log.obs_start[45]
    for key in ("merged_landmarks", "revised_associations"):
        assert isinstance(final.info[key], int)


def test_oracle_runs_are_not_revised(log):
    params = synthetic_params(log, revise=True, revise_every=10)
    trace = run_estimator(log, "gtsam", params, np.random.default_rng(0), oracle=True)
    assert trace.final.info["revisions"] == 0
    np.testing.assert_array_equal(trace.final.associations, trace.associations)


def test_revision_parameters_are_checked():
    from pydantic import ValidationError

    from estimators import GtsamParams
    for bad in ({"merge_probability": 1.0}, {"revise_every": 0}, {"max_revision_rounds": 0}):
        with pytest.raises(ValidationError):
            GtsamParams(**bad)
    assert math.isclose(GtsamParams().merge_probability, 0.99)


# --- final re-association --------------------------------------------------------------------
def kept_distances(log, final) -> np.ndarray:
    """dz^T Q^-1 dz of every observation ``final`` associates, against its landmark seen from
    its step's smoothed pose."""
    from estimators.models.measurement import measurement_residual

    kept = np.flatnonzero(final.associations >= 0)
    lm = dict(zip(final.landmark_ids.tolist(), final.landmarks, strict=True))
    m = np.array([lm[int(j)] for j in final.associations[kept]])
    z_hat = expected_measurement(final.trajectory[log.obs_step][kept], m, log.sensor.offset)
    return mahalanobis_squared(measurement_residual(log.obs_z[kept], z_hat), log.sensor.Q)


def corrupted_run(log, count: int = 8, **overrides):
    """A smoother driven through ``log`` whose graph then holds ``count`` wrong associations
    (each moved to another reported landmark that its step leaves free), as if ``correct`` had
    made them; returns the estimator and the corrupted observations' indices. Online, with the
    wide gate, every true landmark gets one landmark of the map."""
    params = synthetic_params(log, association="mahalanobis", existence_counters=False,
                              gate_probability=0.9999, **overrides)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log)
    assoc = [ids.copy() for ids in est.assoc_history]
    reported = est._reported()
    rng = np.random.default_rng(3)
    bad = []
    for s in rng.choice(np.arange(5, log.num_steps), size=count, replace=False):
        ids = assoc[s]
        free = np.setdiff1d(reported, ids)
        i = int(rng.integers(len(ids)))
        if ids[i] < 0 or not len(free):
            continue
        ids[i] = int(rng.choice(free))
        bad.append(int(log.obs_start[s]) + i)
    used = est._rebuild_from(assoc, est.isam.calculateEstimate())
    assert used is not None
    est._adopt(assoc, used, "the test's corruption")
    return est, np.array(bad)


@pytest.mark.parametrize("calibrate", [[], ["bearing_offset"]])
def test_reassociation_restores_wrong_associations(calibrate):
    log = synthetic_log()          # no clutter: every observation is of a true landmark
    truth = log.truth_ids
    est, bad = corrupted_run(log, reassociate=True, calibrate=calibrate)
    assert len(bad) >= 5
    corrupted = np.concatenate(est.assoc_history)
    final = est.finish()
    assert final.status == "ok" and final.info["reassociation_rounds"] >= 1
    a = final.associations
    # each true landmark's observations all point at one landmark of the map again, the
    # corrupted ones included
    for t in range(len(LANDMARKS)):
        values = np.unique(a[truth == t])
        assert len(values) == 1 and values[0] in final.landmark_ids
    # back to what ``correct`` returned (so none counts as revised)
    np.testing.assert_array_equal(a[bad], np.concatenate(est.online_history)[bad])
    assert np.all(a[bad] != corrupted[bad])
    assert final.info["revised_associations"] == 0
    # the policy state follows: a landmark's hits are its associations after the first
    counts = np.bincount(a[a >= 0], minlength=len(est.tracks))
    np.testing.assert_array_equal(est.tracks[:, HITS], counts - 1)
    # a step's observations never share a landmark (mutual exclusion)
    for s in range(log.num_steps):
        ids = a[log.obs_start[s]:log.obs_start[s + 1]]
        ids = ids[ids >= 0]
        assert len(np.unique(ids)) == len(ids)
    if not calibrate:   # the graph holds exactly the re-associated sequence
        from test_gtsam_smoother import observation_factor_keys
        steps = log.obs_step + 1
        used = a >= 0
        want = sorted(zip(steps[used].tolist(), a[used].tolist(), strict=True))
        assert sorted(observation_factor_keys(est.graph)) == want


def test_without_reassociation_the_wrong_associations_stay():
    log = synthetic_log()
    est, bad = corrupted_run(log, reassociate=False)
    corrupted = np.concatenate(est.assoc_history)
    final = est.finish()
    assert final.info["reassociation_rounds"] == 0
    np.testing.assert_array_equal(final.associations[bad], corrupted[bad])


def test_reassociation_gate_drops_what_no_landmark_explains():
    """Clutter far from every landmark: each starts a tentative landmark online (seen once, never
    confirmed), which is no candidate at the end; then the gate drops it. Without the chi-square
    gate the objective's bound drops it too (its factor would cost more than its drop); without
    either, an observation that its step's others leave a landmark goes to its nearest one."""
    log = synthetic_log(clutter_every=3)
    clutter = log.truth_ids == CLUTTER
    finals, ests = {}, {}
    for p in (0.99, None, "neither"):
        params = synthetic_params(log, association="mahalanobis", existence_counters=False,
                                  track_confirmation=(2, 4), reassociate=True,
                                  reassociate_probability=None if p == "neither" else p)
        ests[p] = gs.GtsamSmoother(params, np.random.default_rng(0))
        if p == "neither":
            ests[p]._drop_bound = lambda assoc: math.inf
        drive(ests[p], log)
        finals[p] = ests[p].finish()
    gated, ungated = finals[0.99], finals["neither"]
    bound = ests[None]._drop_bound(ests[None].assoc_history)
    assert chi2_gate(0.99) < bound < math.inf
    np.testing.assert_array_equal(finals[None].associations[clutter] < 0, True)
    # the policy state follows the moves: a landmark's hits are its associations after the
    # first (a clutter landmark that lost its one observation: -1)
    counts = np.bincount(gated.associations[gated.associations >= 0],
                         minlength=len(ests[0.99].tracks))
    np.testing.assert_array_equal(ests[0.99].tracks[:, HITS], counts - 1)
    assert np.any(counts == 0)
    # every association the gated pass keeps lies inside the gate at the smoothed estimate
    assert np.all(kept_distances(log, gated) <= chi2_gate(0.99) + 1e-9)
    assert np.count_nonzero(gated.associations[clutter] < 0) > 0.8 * np.count_nonzero(clutter)
    for final in (gated, ungated):   # only reported landmarks hold observations
        assert set(final.associations[final.associations >= 0].tolist()) <= set(
            final.landmark_ids.tolist())
    assert (np.count_nonzero(ungated.associations[clutter] >= 0)
            > np.count_nonzero(gated.associations[clutter] >= 0))


def test_reassociation_bound_tightens_a_finite_gate():
    """With false detections in the log and Gaussian factors, a drop's price in the objective
    puts the bound inside the chi-square 0.9999 gate: what the pass keeps lies inside the bound
    (the objective's terms at the final drops, a fixed point of the rounds), and the bound
    changes what is kept."""
    from estimators.map_objective import drop_price, loss_bound, measurement_volume

    # the data's noise 1.6 x the assumed one, so that true observations reach past the bound
    log = synthetic_log(clutter_every=2, sigma_range=48.0, sigma_bearing=math.radians(4.8))
    assumed = dataclasses.replace(log.sensor, sigma_range=30.0, sigma_bearing=math.radians(3.0))
    log = dataclasses.replace(log, sensor=assumed)
    finals, ests = {}, {}
    for bounded in (True, False):
        params = synthetic_params(log, association="mahalanobis", existence_counters=False,
                                  track_confirmation=(2, 4), reassociate=True,
                                  reassociate_probability=0.9999)
        ests[bounded] = gs.GtsamSmoother(params, np.random.default_rng(0))
        if not bounded:
            ests[bounded]._drop_bound = lambda assoc: math.inf
        drive(ests[bounded], log)
        finals[bounded] = ests[bounded].finish()
    est, final = ests[True], finals[True]
    usable = est.usable_observations()
    dropped = int(np.count_nonzero(usable & (final.associations < 0)))
    bound = loss_bound(drop_price(dropped, log.num_steps,
                                  measurement_volume(log.sensor, log.obs_z[usable]), log.sensor),
                       None)
    assert math.isclose(est._drop_bound(est.assoc_history), bound)
    assert bound < chi2_gate(0.9999)
    d2 = kept_distances(log, final)
    assert np.all(d2 <= bound + 1e-6)
    # without the bound the pass keeps observations beyond it
    d2_u = kept_distances(log, finals[False])
    assert np.any(d2_u > bound) and len(d2_u) > len(d2)


def test_a_free_drop_leaves_the_chi_square_gate_alone(monkeypatch):
    """Clutter so dense that a drop costs nothing would drop every observation: there the bound
    steps aside."""
    log = synthetic_log(steps=20)
    est = gs.GtsamSmoother(synthetic_params(log, reassociate=True), np.random.default_rng(0))
    drive(est, log)
    assert est._drop_bound(est.assoc_history) < math.inf
    monkeypatch.setattr(gs, "drop_price", lambda *args: 0.0)
    assert est._drop_bound(est.assoc_history) == math.inf


def test_reassociation_keeps_mutual_exclusion(monkeypatch):
    """One detection logged twice in a step: the two never share a landmark. Inside the gate
    only one keeps it, and without the chi-square gate the objective's bound still drops the
    other (the nearest landmark left free is far); without either, the other takes it."""
    log = synthetic_log()
    s, n = 20, int(log.obs_start[20])
    z = np.insert(log.obs_z, n, log.obs_z[n], axis=0)
    truth = np.insert(log.truth_ids, n, log.truth_ids[n])
    start = log.obs_start + (np.arange(len(log.obs_start)) > s)
    doubled = log.with_observations(start, z, truth)
    pairs = {}
    for p in (0.9999, None, "neither"):
        if p == "neither":
            monkeypatch.setattr(gs.GtsamSmoother, "_drop_bound", lambda self, assoc: math.inf)
        params = synthetic_params(doubled, association="mahalanobis", existence_counters=False,
                                  reassociate=True,
                                  reassociate_probability=None if p == "neither" else p)
        final = run_estimator(doubled, "gtsam", params, np.random.default_rng(0)).final
        pairs[p] = final.associations[[n, n + 1]]
    assert np.count_nonzero(pairs[0.9999] >= 0) == 1
    assert np.count_nonzero(pairs[None] >= 0) == 1
    assert np.all(pairs["neither"] >= 0) and pairs["neither"][0] != pairs["neither"][1]


def test_oracle_runs_are_not_reassociated(log):
    """A gross outlier given as its true landmark stays with it (re-association would drop it:
    26 range sigmas out)."""
    bad, i = with_outlier(log)
    params = synthetic_params(bad, reassociate=True)
    trace = run_estimator(bad, "gtsam", params, np.random.default_rng(0), oracle=True)
    assert trace.final.info["reassociation_rounds"] == 0
    np.testing.assert_array_equal(trace.final.associations, trace.associations)
    assert trace.final.associations[i] >= 0


def test_reassociation_parameters_are_checked():
    from pydantic import ValidationError

    from estimators import GtsamParams
    for bad in ({"reassociate_probability": 1.0}, {"reassociate_probability": 0.0},
                {"max_reassociation_rounds": 0}, {"max_reassociation_rounds": 101}):
        with pytest.raises(ValidationError):
            GtsamParams(**bad)
    assert GtsamParams(reassociate_probability=None).reassociate_probability is None
    assert not GtsamParams().reassociate
