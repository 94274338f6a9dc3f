"""FastSLAM 1.0's numba kernel (fastslam/kernel.py) against the vectorised numpy path it replaces:
with one seed, the same numbers to 1e-12 at every step (poses, weights, landmark means and
covariances, landmark states, associations), on the Lego log and on a simulated log, in both
assignment modes."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from conftest import LEGO, require
from pydantic import ValidationError

from comparisons.harness import LogSpec, build_log
from comparisons.logs import read_log
from comparisons.logs.log import Log
from estimators import FastSLAM2Params, FastSLAMParams, make_estimator
from estimators.association import assign_exclusive, choose_landmark
from fastslam import kernel as kn

TOL = 1e-12


@pytest.fixture(scope="module")
def lego() -> Log:
    require(LEGO)
    return read_log(LEGO, format="lego")


@pytest.fixture(scope="module")
def cluttered() -> Log:
    """The simulated arena's first 60 steps with 5 false detections per step: contested
    observations in most steps, landmarks started and pruned."""
    return build_log(LogSpec(scenario="arena", scenario_seed=1,
                             scenario_changes={"scenario.steps": 60},
                             perturb={"clutter_rate": 5.0}), 1)


def assert_same(a: Any, b: Any, what: str) -> None:
    """a and b equal to TOL of the larger of 1 and a's largest magnitude."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, what
    scale = max(float(np.max(np.abs(a[np.isfinite(a)]), initial=0.0)), 1.0)
    np.testing.assert_allclose(a, b, rtol=0.0, atol=TOL * scale, equal_nan=True, err_msg=what)


def lockstep(log: Log, steps: int | None = None, oracle: bool = False,
             **overrides: Any) -> dict[str, int]:
    """Run FastSLAM with kernel "numpy" and "numba" side by side (same parameters, same seed)
    and compare everything after every step and at the end. Returns counts of what the run
    exercised: updates, new landmarks, resampled steps."""
    runs = {}
    for kernel in ("numpy", "numba"):
        params = FastSLAMParams.from_log(log, kernel=kernel, **overrides)
        est = make_estimator("fastslam", params, np.random.default_rng(7))
        weights: list[np.ndarray] = []

        def recording(w: np.ndarray, rng: np.random.Generator, resample=est._resample,
                      weights: list[np.ndarray] = weights) -> np.ndarray:
            weights.append(w.copy())
            return resample(w, rng)

        est._resample = recording
        runs[kernel] = (est, weights)
    (a, wa), (b, wb) = runs["numpy"], runs["numba"]
    updates = 0
    for k in range(log.num_steps if steps is None else steps):
        z = log.observations(k)
        out = {}
        for kernel, (est, _) in runs.items():
            est.predict(log.controls[k])
            out[kernel] = (est.correct_known(z, log.observation_truth(k)) if oracle else est.correct(z),
                           est.estimate())
        (ra, ea), (rb, eb) = out["numpy"], out["numba"]
        at = f"step {k}"
        np.testing.assert_array_equal(ra.landmark_ids, rb.landmark_ids, err_msg=at)
        np.testing.assert_array_equal(ra.is_new, rb.is_new, err_msg=at)
        assert_same(ra.nis, rb.nis, at + ": nis")
        for key in ra.extras:
            assert_same(ra.extras[key], rb.extras[key], f"{at}: {key}")
        np.testing.assert_array_equal(a._choice_hist[-1], b._choice_hist[-1], err_msg=at)
        np.testing.assert_array_equal(a._parent_hist[-1], b._parent_hist[-1], err_msg=at)
        assert_same(a._pose_hist[-1], b._pose_hist[-1], at + ": poses before resampling")
        assert len(wa) == len(wb), at
        if wa:
            assert_same(wa[-1], wb[-1], at + ": weights before resampling")
        pa, pb = a.ps, b.ps
        assert (pa.used, pa.capacity) == (pb.used, pb.capacity), at
        assert_same(pa.poses, pb.poses, at + ": poses")
        assert_same(pa.log_weights, pb.log_weights, at + ": log weights")
        np.testing.assert_array_equal(pa.active, pb.active, err_msg=at)
        on = pa.active
        np.testing.assert_array_equal(pa.ids[on], pb.ids[on], err_msg=at)
        np.testing.assert_array_equal(pa.tracks[on], pb.tracks[on], err_msg=at)
        assert_same(pa.means[on], pb.means[on], at + ": landmark means")
        assert_same(pa.covs[on], pb.covs[on], at + ": landmark covariances")
        for name in ("pose", "pose_cov", "landmark_ids", "landmarks", "landmark_covs"):
            assert_same(getattr(ea, name), getattr(eb, name), f"{at}: estimate {name}")
        updates += int(np.isfinite(ra.nis).sum())
    fa, fb = a.finish(), b.finish()
    for name in ("trajectory", "landmark_ids", "landmarks", "landmark_covs", "associations"):
        assert_same(getattr(fa, name), getattr(fb, name), f"finish {name}")
    assert {k: v for k, v in fa.info.items() if k != "updates"} == \
        {k: v for k, v in fb.info.items() if k != "updates"}
    if overrides.get("record_updates"):
        ua, ub = a.recorded_updates(), b.recorded_updates()
        assert len(ua["z"]) > 50
        for key in ua:
            assert_same(ua[key], ub[key], f"recorded {key}")
    return {"updates": updates, "created": fa.info["landmarks_created"],
            "resampled": fa.info["resampled_steps"], "contested": b._contested}


@pytest.mark.parametrize(("assignment", "particles"), [("sequential", 25), ("exclusive", 100)])
def test_kernel_equals_numpy_on_the_lego_log(lego: Log, assignment: str, particles: int) -> None:
    # sequential with 25 particles: the lecture set-up of the seed reproduction
    done = lockstep(lego, particles=particles, assignment=assignment)
    assert done["updates"] > 500 and done["resampled"] == lego.num_steps


@pytest.mark.parametrize("assignment", ["sequential", "exclusive"])
def test_kernel_equals_numpy_on_a_cluttered_simulated_log(cluttered: Log, assignment: str
                                                          ) -> None:
    done = lockstep(cluttered, particles=30, assignment=assignment)
    assert done["updates"] > 100 and done["created"] > 100
    # exclusive: many particle-steps with contested observations, which the kernel's own
    # exclusive assignment decided
    assert (done["contested"] > 100) if assignment == "exclusive" else done["contested"] == 0


@pytest.mark.parametrize("overrides", [
    {"association": "mahalanobis", "outlier_probability": 0.99, "track_confirmation": (2, 4)},
    {"initial_capacity": 1, "resample_threshold": 0.5, "resampling": "residual",
     "record_updates": True},
    {"assignment": "sequential", "existence_counters": False, "resampling": "multinomial",
     "record_updates": True},
])
def test_kernel_equals_numpy_with_other_settings(cluttered: Log, overrides: dict) -> None:
    done = lockstep(cluttered, steps=40, particles=20, **overrides)
    assert done["updates"] > 50


def test_kernel_equals_numpy_in_oracle_steps(cluttered: Log) -> None:
    # correct_known stays on the numpy path; the resampling gather is the kernel's
    lockstep(cluttered, steps=30, oracle=True, particles=10)


def test_kernel_is_a_validated_choice(lego: Log) -> None:
    assert FastSLAMParams.from_log(lego).kernel == "numba"
    with pytest.raises(ValidationError, match="kernel"):
        FastSLAMParams.from_log(lego, kernel="fortran")
    # FastSLAM 2.0's proposal has no kernel
    assert FastSLAM2Params.from_log(lego).kernel == "numpy"
    with pytest.raises(ValidationError, match="kernel"):
        FastSLAM2Params.from_log(lego, kernel="numba")


def test_log_norm_and_directions_follow_the_numpy_path() -> None:
    rng = np.random.default_rng(3)
    P, M, U = 4, 5, 3
    sensor = rng.normal(size=(3, P))
    lm = rng.normal(size=(6, P, M)) * 10
    b = kn.landmark_directions(sensor, lm, U)
    np.testing.assert_array_equal(
        b, np.arctan2(lm[1, :, :U] - sensor[1][:, None], lm[0, :, :U] - sensor[0][:, None]))
    planes = np.empty((kn.NS, P, U))
    det = np.abs(rng.normal(size=(P, U))) + 0.1
    planes[kn.S_LN] = det
    kn.finish_log_norm(planes)
    np.testing.assert_allclose(planes[kn.S_LN], -np.log(2 * np.pi) - 0.5 * np.log(det),
                               rtol=1e-15)


def _kernel_against_shared_rule(ll: np.ndarray, d2: np.ndarray, active: np.ndarray,
                                criterion: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kernel's exclusive assignment of one step checked against ``assign_exclusive``
    (gate chi2(2) at 0.99, min_likelihood 1e-3); returns the per-observation choice and the
    shared rule's landmark and displaced (n,)."""
    gate, min_likelihood = 9.21, 1e-3
    ll_c = np.where(active, ll, -np.inf)
    d2_c = np.where(active, d2, np.inf)
    choice = choose_landmark(ll_c, d2_c, criterion, min_likelihood, gate)
    n = len(ll)
    landmark = np.empty(n, dtype=np.int64)
    displaced = np.empty(n, dtype=bool)
    kn.exclusive_assignment(ll, d2, active, choice.astype(np.int64), criterion == "likelihood",
                            math.log(min_likelihood), gate, landmark, displaced)
    got = assign_exclusive(ll_c[None], d2_c[None], criterion, min_likelihood, gate)
    np.testing.assert_array_equal(landmark, got.landmark[0])
    np.testing.assert_array_equal(displaced, got.displaced[0])
    return choice, got.landmark[0], got.displaced[0]


@pytest.mark.parametrize("criterion", ["likelihood", "mahalanobis"])
def test_exclusive_assignment_is_the_shared_rule(criterion: str) -> None:
    """The kernel's exclusive assignment against ``assign_exclusive`` on random steps of 2-9
    observations and 1-8 slots (some empty), most of them contested."""
    rng = np.random.default_rng(11)
    contested = 0
    for _ in range(3000):
        n, U = int(rng.integers(2, 10)), int(rng.integers(1, 9))
        d2 = rng.chisquare(2, size=(n, U)) * rng.choice([0.3, 1.0, 4.0], size=(n, U))
        ll = rng.normal(-3.0, 1.0, size=(1, U)) - 0.5 * d2
        choice, landmark, displaced = _kernel_against_shared_rule(ll, d2, rng.random(U) < 0.85,
                                                                  criterion)
        contested += bool(displaced.any() or (landmark != choice).any())
    assert contested > 300


@pytest.mark.parametrize("criterion", ["likelihood", "mahalanobis"])
def test_exclusive_assignment_is_the_shared_rule_under_clutter(criterion: str) -> None:
    """The same on clutter-sized steps (20-80 observations, 20-80 slots), each observation with
    1-3 acceptable slots near its place along the field of view: many parts per step, some
    contested, some not, some with more observations than slots."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(12)
    displaced_seen = multi_part = 0
    for _ in range(300):
        n, U = int(rng.integers(20, 81)), int(rng.integers(20, 81))
        d2 = np.full((n, U), 400.0)
        for i in range(n):
            centre = int(rng.integers(0, U))
            near = np.clip(centre + rng.integers(-2, 3, size=int(rng.integers(1, 4))), 0, U - 1)
            d2[i, near] = rng.chisquare(2, size=len(near))
        ll = rng.normal(-3.0, 1.0, size=(1, U)) - 0.5 * d2
        _, _, displaced = _kernel_against_shared_rule(ll, d2, rng.random(U) < 0.9, criterion)
        displaced_seen += int(displaced.sum())
        i, k = np.nonzero(d2 <= 9.21)
        graph = coo_matrix((np.ones(len(i)), (i, n + k)), shape=(n + U, n + U))
        parts = connected_components(graph, directed=False)[1][:n]
        multi_part += np.sum(np.bincount(parts) >= 2) >= 2
    assert displaced_seen > 100 and multi_part > 200


def test_lsap_is_scipys() -> None:
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(4)
    for _ in range(300):
        r = int(rng.integers(1, 8))
        cost = rng.random((r, r + int(rng.integers(0, 6))))
        rows, cols = linear_sum_assignment(cost)
        np.testing.assert_array_equal(kn.lsap(cost)[rows], cols)


def test_rectangular_lsap_is_scipys_for_either_shape() -> None:
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(5)
    for _ in range(300):
        cost = rng.random((int(rng.integers(1, 9)), int(rng.integers(1, 9))))
        rows, cols = linear_sum_assignment(cost)
        got = kn.lsap_rect(cost)
        np.testing.assert_array_equal(got[rows], cols)
        assert (np.delete(got, rows) == -1).all()


def assert_same_particles(a, b) -> None:
    """Two particle sets hold the same particles: poses, weights and every active landmark
    (the contents of empty slots are meaningless)."""
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.log_weights, b.log_weights)
    np.testing.assert_array_equal(a.active, b.active)
    np.testing.assert_array_equal(a.ids, b.ids)
    on = a.active
    np.testing.assert_array_equal(a.lm[:, on], b.lm[:, on])
    np.testing.assert_array_equal(a.tracks[on], b.tracks[on])


def test_compiled_take_equals_numpy_take_as_the_used_slots_shrink() -> None:
    """Resampling's compiled gather reuses the set's previous arrays: slots a particle of them
    still holds above the current high-water mark must come out empty."""
    from fastslam.particles import ParticleSet

    rng = np.random.default_rng(9)
    P, M = 7, 6

    def fill(ps: ParticleSet, used: int) -> None:
        ps.lm[...] = rng.normal(size=ps.lm.shape)
        ps.tracks[...] = rng.integers(-1, 5, ps.tracks.shape)
        ps.active[...] = False
        ps.active[:, :used] = rng.random((P, used)) < 0.7
        ps.active[0, used - 1] = True  # used is the high-water mark
        ps.ids[...] = np.where(ps.active, rng.integers(0, 99, (P, M)), -1)
        ps.used = used

    sets = [ParticleSet.create(rng.normal(size=(P, 3)), capacity=M) for _ in range(2)]
    for used in (6, 5, 2, 4, 1, 6, 3):
        for ps in sets:
            fill(ps, used)
        sets[1].lm[...], sets[1].tracks[...] = sets[0].lm, sets[0].tracks
        sets[1].active[...], sets[1].ids[...] = sets[0].active, sets[0].ids
        sets[1].poses = sets[0].poses.copy()
        index = rng.integers(0, P, P)
        sets[0].take(index)
        sets[1].take(index, compiled=True)
        assert_same_particles(*sets)
    assert sets[1]._spare is not None  # the compiled set alternates between two sets of arrays


def test_warm_up_compiles_what_the_estimator_calls(lego: Log) -> None:
    """The warm-up (run when a FastSLAM with the numba kernel is built) passes the estimator's
    argument types: the run's steps then use the kernels it compiled, and compile none."""
    kn.warm_up()
    kernels = (kn.score_planes, kn.correct_particles, kn.start_landmarks, kn.take_particles,
               kn.gather_columns, kn.scatter_columns,
               kn.ancestor_rows)
    before = [list(k.signatures) for k in kernels]
    assert all(len(s) >= 1 for s in before)
    short = lego.head(40)
    for overrides in ({}, {"assignment": "sequential", "record_updates": True}):
        params = FastSLAMParams.from_log(short, particles=5, initial_capacity=1, **overrides)
        est = make_estimator("fastslam", params, np.random.default_rng(0))
        for k in range(short.num_steps):
            est.predict(short.controls[k])
            est.correct(short.observations(k))
    assert [list(k.signatures) for k in kernels] == before
