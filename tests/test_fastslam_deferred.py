"""Deferred resampling (``fastslam/particles.py``): a set that records resampling's ancestor
indices and copies a landmark column only when a step touches it holds, at every point, what a
set that copies everything at every resampling holds."""

from __future__ import annotations

import numpy as np
import pytest
from test_fastslam_kernel import assert_same_particles

import fastslam.estimator as fe
import fastslam.particles as fp
from comparisons.harness import LogSpec, build_log
from estimators import FastSLAMParams, make_estimator
from fastslam import kernel as kn
from fastslam.particles import ParticleSet


def _pair(rng: np.random.Generator, P: int, M: int, used: int
          ) -> tuple[ParticleSet, ParticleSet]:
    """An eager and a deferred set with the same random contents."""
    poses = rng.normal(size=(P, 3))
    eager, deferred = (ParticleSet.create(poses, capacity=M) for _ in range(2))
    lm = rng.normal(size=(6, P, M))
    tracks = rng.integers(-1, 5, (P, M, 3))
    active = np.zeros((P, M), dtype=bool)
    active[:, :used] = rng.random((P, used)) < 0.8
    active[0, used - 1] = True
    ids = np.where(active, rng.integers(0, 999, (P, M)), -1)
    for ps in (eager, deferred):
        ps.lm[...], ps.tracks[...], ps.active[...], ps.ids[...] = lm, tracks, active, ids
        ps.used = used
    return eager, deferred


def _start_first_free(ps: ParticleSet, rows: np.ndarray, values: np.ndarray, lid: int) -> None:
    """Start a landmark in the first free slot of each particle in ``rows`` through ``raw``,
    as the compiled step does."""
    lm, active, ids, _ = ps.raw
    for p, v in zip(rows, values, strict=True):
        s = int(np.argmin(active[p]))
        lm[:, p, s], active[p, s], ids[p, s] = v, True, lid
        ps.used = max(ps.used, s + 1)


@pytest.mark.parametrize("seed", [0, 1])
def test_deferred_set_holds_what_the_eager_set_holds(seed: int) -> None:
    """Random resamplings, steps that touch random columns, landmark starts and prunes, over
    more resamplings than the history keeps: the gathered columns, the maps of single
    particles and, at the end, every array agree with a set that copies at every take."""
    rng = np.random.default_rng(seed)
    P, M = 9, 40
    eager, deferred = _pair(rng, P, M, used=30)
    for step in range(2 * fp.HISTORY + 20):
        index = np.sort(rng.integers(0, P, P))
        eager.take(index)
        deferred.take(index, defer=True)
        assert deferred._version >= 1  # the copy is deferred
        slots = np.flatnonzero(rng.random(eager.used) < 0.2)
        got = [ps.gather(slots) for ps in (eager, deferred)]
        for a, b in zip(*got, strict=True):
            np.testing.assert_array_equal(a, b)
        lm, active, ids, tracks = got[0]
        lm = lm + rng.normal(size=lm.shape)  # the step's updates
        tracks = tracks + 1
        gone = active & (rng.random(active.shape) < 0.05)  # and prunes
        active, ids = active & ~gone, np.where(gone, -1, ids)
        for ps in (eager, deferred):
            ps.scatter(slots, lm, active, ids, tracks)
            ps.raw[1][:, slots], ps.raw[2][:, slots] = active, ids
        if step % 3 == 0:
            deferred.prepare_starts()
            rows = np.flatnonzero(rng.random(P) < 0.5)
            values = rng.normal(size=(len(rows), 6))
            if eager.used + 1 >= eager.capacity:
                eager.grow()
                deferred.grow()
            for ps in (eager, deferred):
                _start_first_free(ps, rows, values, lid=1000 + step)
        p = int(rng.integers(P))
        shown = (lambda t: t[:, 0] >= 2) if step % 2 else None
        for a, b in zip(eager.landmarks_of(p, shown), deferred.landmarks_of(p, shown),
                        strict=True):
            np.testing.assert_array_equal(a, b)
    assert_same_particles(eager, deferred)
    assert deferred._version == 0  # reading the arrays made every column current


def test_used_is_the_highest_column_a_particle_of_the_resampled_set_holds() -> None:
    """Resamplings with few survivors and prunes of the touched columns: ``shrink_used`` gives
    the eager set's ``used``, also where a column above it is still held by stored rows that
    no particle descends from (counted: the case the exact rule is for), and empties the
    columns above it in every stored row."""
    overstated = 0
    for seed in range(60):
        rng = np.random.default_rng(seed)
        P, M = int(rng.integers(2, 8)), 24
        eager, deferred = _pair(rng, P, M, used=int(rng.integers(2, M)))
        for _ in range(int(rng.integers(1, 40))):
            index = rng.integers(0, P, P)
            eager.take(index)
            deferred.take(index, defer=True)
            slots = np.flatnonzero(rng.random(eager.used) < 0.4)
            lm, active, ids, tracks = eager.gather(slots)
            deferred.gather(slots)
            gone = active & (rng.random(active.shape) < 0.5)
            active, ids = active & ~gone, np.where(gone, -1, ids)
            for ps in (eager, deferred):
                ps.scatter(slots, lm, active, ids, tracks)
                ps.raw[1][:, slots], ps.raw[2][:, slots] = active, ids
            held = np.flatnonzero(deferred.raw[1][:, :eager.used].any(axis=0))
            eager.shrink_used()
            deferred.shrink_used()
            assert deferred.used == eager.used
            overstated += (int(held[-1]) + 1 if len(held) else 0) != deferred.used
            _, active, ids, _ = deferred.raw
            assert not active[:, deferred.used:].any() and (ids[:, deferred.used:] == -1).all()
        assert_same_particles(eager, deferred)
    assert overstated > 10


def test_a_take_after_a_full_history_makes_every_column_current() -> None:
    rng = np.random.default_rng(3)
    eager, deferred = _pair(rng, 5, 8, used=6)
    for _ in range(fp.HISTORY + 1):
        index = rng.integers(0, 5, 5)
        eager.take(index)
        deferred.take(index, defer=True)
    assert deferred._version == 1  # brought up to date at HISTORY, then one take recorded
    assert_same_particles(eager, deferred)


def _run(log, params: FastSLAMParams) -> tuple:
    est = make_estimator("fastslam", params, np.random.default_rng(4))
    deferred, used = 0, []
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))
        deferred = max(deferred, est.ps._version)
        used.append(est.ps.used)
        assert not est.ps.raw[1][:, est.ps.used:].any()  # no landmark from used on, any row
    ps = est.ps
    assert (ps.ids[~ps.active] == -1).all()  # no id on an empty slot
    f = est.finish()
    return deferred, (f.trajectory, f.associations, f.landmark_ids, f.landmarks,
                      f.landmark_covs, used)


@pytest.mark.parametrize("scenario, steps, perturb", [
    ("large", 250, {}),
    # landmarks started and pruned in most steps (the slot grid from the first landmark on)
    ("arena", 60, {"clutter_rate": 5.0}),
])
def test_compiled_fastslam_gives_the_same_numbers_with_and_without_deferral(
        monkeypatch: pytest.MonkeyPatch, scenario: str, steps: int, perturb: dict) -> None:
    if perturb:
        monkeypatch.setattr(fe, "GRID_MIN_SLOTS", 1)
        monkeypatch.setattr(fe, "GRID_MAX_SHARE", 1.0)
    log = build_log(LogSpec(scenario=scenario, scenario_seed=2,
                            scenario_changes={"scenario.steps": steps}, perturb=perturb), 2)
    params = FastSLAMParams.from_log(log, particles=20)
    kn.warm_up()  # it calls every kernel once
    takes: list[int] = []
    monkeypatch.setattr(kn, "take_particles",
                        lambda *a, _t=kn.take_particles: (takes.append(1), _t(*a))[1])
    deferred, got = _run(log, params)
    assert deferred > 10  # copies deferred over many resamplings
    take = ParticleSet.take
    monkeypatch.setattr(ParticleSet, "take",
                        lambda self, index, compiled, defer: take(self, index, compiled))
    eager, want = _run(log, params)
    assert eager == 0 and takes  # every resampling copied everything
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
