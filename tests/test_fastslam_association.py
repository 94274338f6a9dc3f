"""FastSLAM 1.0's step associations: mutual exclusion per particle against an exhaustive
search, the outlier gate, and M-of-N track confirmation on a log with clutter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_fastslam2 import _best_assignment
from test_fastslam_estimator import LANDMARKS, mapping_params, synthetic_log

from comparisons.logs.log import CLUTTER
from estimators import FastSLAM2Params, make_estimator
from estimators.association import chi2_gate
from estimators.landmarks import CHANCES, HITS
from estimators.models import measurement as mm
from fastslam import FastSLAM, correspondence_log_likelihood


def _mapped(particles: int, steps: int, **overrides: object) -> tuple[FastSLAM, object]:
    """A FastSLAM 1.0 run over the first ``steps`` steps of the synthetic log, never resampled
    (so that a step's log weights show its factors) and without existence counters."""
    log = synthetic_log()
    params = mapping_params(log, particles=particles, resample_threshold=0.0,
                            existence_counters=False, **overrides)
    est = make_estimator("fastslam", params, np.random.default_rng(3))
    for k in range(steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    return est, log


def _crowded_step(est: FastSLAM) -> np.ndarray:
    """Observations for the next step, from particle 0's pose: every landmark it sees, a second
    detection beside each of them (inside the acceptance region, so that two observations
    compete for one landmark), and one far from every landmark."""
    ps = est.ps
    pose = ps.poses[0]
    _, means, _ = ps.landmarks_of(0)
    z_hat = mm.expected_measurement(pose, means, est._offset)
    seen = z_hat[est.params.sensor.in_field_of_view(z_hat)]
    assert len(seen) >= 2
    beside = seen + np.array([25.0, 0.01])
    far = np.array([[1700.0, -1.4]])
    return np.vstack([seen + np.array([5.0, -0.002]), beside, far])


def _exhaustive(est: FastSLAM, z: np.ndarray, p: int) -> tuple[list[int], list[bool], float]:
    """Particle p's step by exhaustive search: the slot of each observation (-1: none), the
    displaced flags, and the sum of the log weight factors."""
    ps = est.ps
    slots = np.flatnonzero(ps.active[p])
    ll = np.array([[float(correspondence_log_likelihood(zi, ps.poses[p], ps.means[p, s],
                                                        ps.covs[p, s], est._Q, est._offset))
                    for s in slots] for zi in z])
    ok = ll >= math.log(est.params.min_likelihood)
    pick = _best_assignment(ok, ll, larger_is_better=True)
    chosen = [int(slots[c]) if c >= 0 else -1 for c in pick]
    displaced = [c < 0 and bool(ok[i].any()) for i, c in enumerate(pick)]
    total = sum(ll[i, c] if c >= 0 else math.log(est.params.min_likelihood)
                for i, c in enumerate(pick))
    return chosen, displaced, float(total)


def test_exclusion_matches_an_exhaustive_search_per_particle() -> None:
    est, log = _mapped(particles=2, steps=40)
    est.predict(log.controls[40])
    est.ps.poses[1] = est.ps.poses[0] + [15.0, -10.0, 0.01]  # two different hypotheses
    z = _crowded_step(est)
    ids_before = est.ps.ids.copy()
    lw_before = est.ps.log_weights.copy()
    expected = [_exhaustive(est, z, p) for p in range(2)]
    used_before = est.ps.active.sum(axis=1)
    est.correct(z)
    got = est._choice_hist[-1]  # (n, P): landmark id, the new landmark's id, or -1 (dropped)
    first = est._obs_seen - len(z)
    displaced_total = 0
    for p, (chosen, displaced, total) in enumerate(expected):
        want = [int(ids_before[p, c]) if c >= 0 else (-1 if d else first + i)
                for i, (c, d) in enumerate(zip(chosen, displaced, strict=True))]
        assert got[:, p].tolist() == want
        # a displaced observation starts no landmark
        started = est.ps.active[p].sum() - used_before[p]
        assert started == sum(c < 0 and not d for c, d in zip(chosen, displaced,
                                                                    strict=True))
        displaced_total += sum(displaced)
        expected[p] = (chosen, displaced, total + lw_before[p])
    assert displaced_total >= 2
    # the log weights before normalisation are the prior's plus the factors
    diff = est.ps.log_weights[0] - est.ps.log_weights[1]
    assert diff == pytest.approx(expected[0][2] - expected[1][2], rel=1e-9, abs=1e-9)


def test_sequential_lets_two_observations_share_a_landmark() -> None:
    est, log = _mapped(particles=2, steps=40, assignment="sequential")
    est.predict(log.controls[40])
    z = _crowded_step(est)
    est.correct(z)
    got = est._choice_hist[-1][:, 0]
    paired = got[got >= 0]
    paired = paired[paired < est._obs_seen - len(z)]
    assert len(np.unique(paired)) < len(paired)  # the detections beside went to the same
    assert not np.any(got == -1)  # nothing is dropped


def _one_landmark_estimator(name: str, oracle: bool = False, **overrides: object
                            ) -> tuple[FastSLAM, np.ndarray]:
    """An estimator that saw landmark LANDMARKS[0] once from the start pose (with the true
    association when ``oracle``); returns it and that observation (2,)."""
    log = synthetic_log(steps=5)
    if name == "fastslam2":
        params = FastSLAM2Params.from_log(log, particles=4, **overrides)
    else:
        params = mapping_params(log, particles=4, **overrides)
    est = make_estimator(name, params, np.random.default_rng(0))
    z0 = mm.expected_measurement(log.start_pose, LANDMARKS[0], log.sensor.offset)
    est.predict(np.zeros(2))
    if oracle:
        est.correct_known(z0[None], np.array([0]))
    else:
        est.correct(z0[None])
    return est, z0


# A fresh landmark seen again from the same pose has Ql = H (H^-1 Q H^-T) H^T + Q = 2 Q: 40 mm
# off in range is d2 = 40^2 / (2 30^2) = 0.89, inside every acceptance rule here and beyond
# the 20 % quantile of chi2(2) (0.45).
OFF = np.array([40.0, 0.0])


@pytest.mark.parametrize("name", ["fastslam", "fastslam2"])
def test_the_outlier_gate_refuses_updates(name: str) -> None:
    """An observation the association accepts but beyond the outlier gate: no update, no new
    landmark, the weight of an unexplained observation. Without the gate it updates."""
    for gate in (None, 0.2):
        est, z0 = _one_landmark_estimator(name, outlier_probability=gate)
        mean_before = est.ps.means[:, 0].copy()
        est.predict(np.zeros(2))
        out = est.correct((z0 + OFF)[None])
        if gate is None:
            assert out.landmark_ids[0] >= 0 and not out.is_new[0]
            assert out.nis[0] > chi2_gate(0.2)
            assert not np.allclose(est.ps.means[:, 0], mean_before)
        else:
            assert out.landmark_ids[0] == -1 and not out.is_new[0] and np.isnan(out.nis[0])
            np.testing.assert_array_equal(est.ps.means[:, 0], mean_before)
            assert est.ps.active.sum() == 4  # one landmark per particle: none started


@pytest.mark.parametrize("name", ["fastslam", "fastslam2"])
def test_the_outlier_gate_refuses_given_associations(name: str) -> None:
    for gate in (None, 0.2):
        est, z0 = _one_landmark_estimator(name, oracle=True, outlier_probability=gate)
        mean_before = est.ps.means[:, 0].copy()
        est.predict(np.zeros(2))
        out = est.correct_known((z0 + OFF)[None], np.array([0]))
        if gate is None:
            assert out.landmark_ids[0] >= 0 and out.nis[0] > chi2_gate(0.2)
            assert not np.allclose(est.ps.means[:, 0], mean_before)
        else:
            assert out.landmark_ids[0] == -1 and not out.is_new[0]
            np.testing.assert_array_equal(est.ps.means[:, 0], mean_before)
            assert est.ps.active.sum() == 4


def test_track_confirmation_keeps_clutter_out_of_the_map() -> None:
    log = synthetic_log(clutter=2.0, seed=5)
    k_of, n_of = 3, 5
    params = mapping_params(log, particles=20, existence_counters=False,
                            track_confirmation=(k_of, n_of))
    est = make_estimator("fastslam", params, np.random.default_rng(1))
    clutter_started = 0
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
        ids = est.estimate().landmark_ids
        # a landmark's id is the index of the observation that started it
        assert np.all(log.truth_ids[ids] != CLUTTER), k
        ps = est.ps
        tracks = ps.tracks[ps.active]
        hits = tracks[:, HITS]
        # tentative landmarks that can no longer be confirmed are gone
        assert not np.any((hits < k_of) & (np.maximum(tracks[:, CHANCES], hits) - hits
                                           > n_of - k_of))
        started = ps.ids[ps.active]
        clutter_started += int(np.sum(log.truth_ids[started] == CLUTTER))
    assert clutter_started > 0  # clutter did start (tentative) landmarks
    final = est.finish()
    found = np.linalg.norm(final.landmarks[:, None] - LANDMARKS[None], axis=-1).min(axis=0)
    assert np.all(found < 150.0)  # every true landmark reached the map
    assert len(final.landmark_ids) == len(LANDMARKS)


def test_without_confirmation_clutter_reaches_the_map() -> None:
    """The same log without confirmation (and without counters): clutter stays in the map, so
    the test above can fail."""
    log = synthetic_log(clutter=2.0, seed=5)
    params = mapping_params(log, particles=20, existence_counters=False)
    est = make_estimator("fastslam", params, np.random.default_rng(1))
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
    ids = est.finish().landmark_ids
    assert np.sum(log.truth_ids[ids] == CLUTTER) > 5
