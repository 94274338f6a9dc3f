"""FastSLAM's slot grid (fastslam/slot_grid.py): the compiled correction on the slots near the
sensor gives the numbers of the numpy path on every slot, the grid's invariant holds, and the
query radius bounds every landmark an observation can accept."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_fastslam_kernel import lockstep

import fastslam.estimator as fe
from comparisons.harness import LogSpec, build_log
from estimators import FastSLAMParams, make_estimator
from estimators.association import chi2_gate, likelihood_contour
from estimators.models import RangeBearingSensor, measurement_with_jacobians, wrap_angle
from fastslam import kernel as kn
from fastslam.slot_grid import SlotGrid, candidate_radius, largest_eigenvalue


def _check_grid(grid: SlotGrid, lm: np.ndarray, active: np.ndarray, tag: object) -> int:
    """The invariant (every active landmark's slot listed in its cell) and the agreement of
    cells, where, stored and listed; returns the number of active landmarks checked."""
    p, s = np.nonzero(active)
    with np.errstate(invalid="ignore"):
        held = np.stack([np.floor(lm[0, p, s] / grid.cell), np.floor(lm[1, p, s] / grid.cell),
                         s], axis=1).astype(np.int64)
    listed = np.array([(i, j, slot) for (i, j), members in grid.cells.items()
                       for slot in members], dtype=np.int64).reshape(-1, 3)
    _, ids = np.unique(np.concatenate([held, listed]), axis=0, return_inverse=True)
    assert np.isin(ids[:len(held)], ids[len(held):]).all(), tag
    for key, members in grid.cells.items():
        assert members and all(key in grid.where[s] for s in members), (tag, key)
    for slot, keys in grid.where.items():
        assert keys and all(slot in grid.cells[k] for k in keys), (tag, slot)
        assert grid.listed[slot] == len(keys), (tag, slot)
        if len(keys) <= kn.SLOT_CELLS_MAX:
            assert {tuple(c) for c in grid.stored[slot, :len(keys)].tolist()} == keys, (tag, slot)
    unlisted = [slot for slot in range(len(grid.listed)) if slot not in grid.where]
    assert not grid.listed[unlisted].any(), tag
    return len(held)


@pytest.fixture
def query_sizes(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, int]]:
    """(candidates, used slots) of every grid query of the run."""
    sizes: list[tuple[int, int]] = []
    query = SlotGrid.query

    def recording(self, *args):
        slots = query(self, *args)
        sizes.append((len(slots), args[-1]))
        return slots

    monkeypatch.setattr(SlotGrid, "query", recording)
    return sizes


def test_the_grid_gives_the_numpy_paths_numbers_on_a_large_map(query_sizes) -> None:
    # `large`'s first 300 steps: a few hundred landmarks, of which the sensor sees a few dozen
    log = build_log(LogSpec(scenario="large", scenario_seed=1,
                            scenario_changes={"scenario.steps": 300}), 1)
    done = lockstep(log, particles=20)
    assert done["updates"] > 1000
    late = [(k, u) for k, u in query_sizes if u >= 200]
    assert len(late) > 50 and all(k < u / 2 for k, u in late)


@pytest.mark.parametrize("overrides", [
    {"association": "mahalanobis", "outlier_probability": 0.99},
    {"assignment": "sequential", "existence_counters": False},
])
def test_the_grid_from_the_first_landmark_gives_the_numpy_paths_numbers(
        monkeypatch: pytest.MonkeyPatch, query_sizes, overrides: dict) -> None:
    # the arena under heavy clutter: landmarks started and pruned in most steps; the grid's
    # candidates used however many they are
    monkeypatch.setattr(fe, "GRID_MIN_SLOTS", 1)
    monkeypatch.setattr(fe, "GRID_MAX_SHARE", 1.0)
    log = build_log(LogSpec(scenario="arena", scenario_seed=2,
                            scenario_changes={"scenario.steps": 60},
                            perturb={"clutter_rate": 5.0}), 2)
    done = lockstep(log, particles=15, **overrides)
    assert done["created"] > 100 and len(query_sizes) > 50


def test_query_holds_every_slot_with_a_landmark_in_the_box() -> None:
    rng = np.random.default_rng(3)
    P, M = 6, 40
    lm = np.zeros((6, P, M))
    lm[2] = lm[5] = 0.01
    active = rng.random((P, M)) < 0.5
    lm[0:2] = rng.uniform(-20.0, 20.0, (2, P, M))
    grid = SlotGrid(5.0)
    grid.build(lm, active, M)
    for _ in range(30):
        # a step: the candidates of a random box move (some out of it), then new landmarks
        lo = rng.uniform(-20.0, 10.0, 2)
        hi = lo + rng.uniform(1.0, 12.0, 2)
        slots = grid.query(lo[0], hi[0], lo[1], hi[1], M)
        inside = active & (lm[0] >= lo[0]) & (lm[0] <= hi[0]) & (lm[1] >= lo[1]) & (lm[1] <= hi[1])
        assert set(np.flatnonzero(inside.any(axis=0))) <= set(slots.tolist())
        compact = np.take(lm, slots, axis=2)
        compact[0:2] += rng.normal(0.0, 2.0, compact[0:2].shape)
        lm[:, :, slots] = compact
        grid.refresh(compact, np.take(active, slots, axis=1), slots)
        p, s = rng.integers(0, P, 3), rng.integers(0, M, 3)
        active[p, s] = True
        lm[0:2, p, s] = rng.uniform(-20.0, 20.0, (2, 3))
        grid.add(lm[0, p, s], lm[1, p, s], s, np.full(3, 0.01))
        _check_grid(grid, lm, active, "query test")


def test_largest_eigenvalue_is_numpys() -> None:
    rng = np.random.default_rng(4)
    A = rng.normal(size=(50, 2, 2))
    C = A @ np.swapaxes(A, 1, 2)
    np.testing.assert_allclose(largest_eigenvalue(C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]),
                               np.linalg.eigvalsh(C)[:, -1], rtol=1e-12)


@pytest.mark.parametrize("likelihood", [False, True])
def test_no_landmark_beyond_the_radius_is_accepted(likelihood: bool) -> None:
    # landmarks at the radius's edge: the accepted ones must all lie inside it, and some must
    # lie near it (the bound is tight enough to mean something)
    rng = np.random.default_rng(5)
    sensor = RangeBearingSensor(offset=0.0, sigma_range=0.15, sigma_bearing=0.03)
    gate, min_likelihood = chi2_gate(0.99), 0.05
    d2_max = likelihood_contour(min_likelihood, sensor.Q) if likelihood else gate
    pose = np.zeros(3)
    worst, accepted = 0.0, 0
    for _ in range(3000):
        A = rng.normal(size=(2, 2)) * rng.uniform(0.01, 0.5)
        Sigma = A @ A.T + 1e-6 * np.eye(2)
        z = np.array([rng.uniform(1.0, 8.0), rng.uniform(-1.0, 1.0)])
        radius = candidate_radius(z[0], 0.0, d2_max, float(np.linalg.eigvalsh(Sigma)[-1]),
                                  sensor.sigma_range**2)
        # a landmark beyond the observed one along its ray, at up to 1.2 x the radius
        r = rng.uniform(z[0], 1.2 * radius)
        b = z[1] + rng.normal(0.0, 0.01)
        m = np.array([r * math.cos(b), r * math.sin(b)])
        z_hat, _, Hm = measurement_with_jacobians(pose, m, 0.0)
        S = Hm @ Sigma @ Hm.T + sensor.Q
        dz = np.array([z[0] - z_hat[0], wrap_angle(z[1] - z_hat[1])])
        d2 = float(dz @ np.linalg.solve(S, dz))
        log_density = -math.log(2.0 * math.pi) - 0.5 * math.log(np.linalg.det(S)) - 0.5 * d2
        if (log_density >= math.log(min_likelihood)) if likelihood else (d2 <= gate):
            accepted += 1
            dist = float(np.hypot(*m))
            assert dist <= radius
            worst = max(worst, (dist - z[0]) / (radius - z[0]))
    assert accepted > 100 and worst > 0.8


def test_the_estimators_grid_keeps_its_invariant_and_its_numbers(monkeypatch) -> None:
    # Grid on and off, bit for bit, on `large` under clutter; after every step of the grid run
    # every active (particle, slot) landmark's slot is listed in the cell it lies in. While
    # the map is small the query returns more than GRID_MAX_SHARE of it: those steps score
    # every slot and keep the grid.
    log = build_log(LogSpec(scenario="large", scenario_seed=3,
                            scenario_changes={"scenario.steps": 250},
                            perturb={"clutter_rate": 2.0}), 3)
    paths = []
    candidates = fe.FastSLAM._candidate_slots

    def recording(self, z, sensor):
        slots = candidates(self, z, sensor)
        paths.append("kept" if slots is None and self._grid is not None else "other")
        return slots

    monkeypatch.setattr(fe.FastSLAM, "_candidate_slots", recording)
    runs = {}
    for label, smallest in (("grid", 1), ("full", 10**9)):
        monkeypatch.setattr(fe, "GRID_MIN_SLOTS", smallest)
        est = make_estimator("fastslam", FastSLAMParams.from_log(log, particles=12),
                             np.random.default_rng(11))
        checked = 0
        for k in range(log.num_steps):
            est.predict(log.controls[k])
            est.correct(log.observations(k))
            grid = est._grid
            if label == "full" or grid is None:
                continue
            checked += _check_grid(grid, est.ps.lm, est.ps.active, f"step {k}")
        runs[label] = (est.finish(), checked)
    (a, checked), (b, _) = runs["grid"], runs["full"]
    assert checked > 100_000 and paths.count("kept") > 10
    for name in ("trajectory", "associations", "landmark_ids", "landmarks", "landmark_covs"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_a_radius_of_zero_scores_every_slot(monkeypatch) -> None:
    # min_likelihood above N(0, Q)'s peak accepts nothing; without existence counters nothing
    # is counted as expected: the radius is 0, and the step goes to the full path
    monkeypatch.setattr(fe, "GRID_MIN_SLOTS", 1)
    log = build_log(LogSpec(scenario="arena", scenario_seed=1,
                            scenario_changes={"scenario.steps": 20}), 1)
    params = FastSLAMParams.from_log(log, particles=5, existence_counters=False,
                                     min_likelihood=1e9)
    est = make_estimator("fastslam", params, np.random.default_rng(1))
    gridded = []
    for k in range(log.num_steps):  # every other step without observations, the last one too
        est.predict(log.controls[k])
        est.correct(log.observations(k) if k % 2 == 0 else np.zeros((0, 2)))
        gridded.append(est._grid is not None)
    assert gridded[-1] is False and any(gridded) and est.ps.used > 0
    with pytest.raises(ValueError, match="positive"):
        SlotGrid(0.0)


def test_random_operations_keep_the_grid_exact_and_consistent() -> None:
    # random starts, steps (refresh with every particle's version of the candidates), moves
    # across many cells, pruning (inactive entries left as NaN or huge numbers), resampling and
    # slots beyond the grid's arrays
    most_cells = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        # up to 24 particles: a slot's landmarks can then lie in more cells than the compiled
        # scan reports
        P, M = int(rng.integers(1, 25)), int(rng.integers(1, 6))
        grid = SlotGrid(float(rng.choice([0.5, 1.0, 3.0, 7.3])))
        lm, active = np.full((6, P, M), np.nan), np.zeros((P, M), dtype=bool)
        built = False
        for t in range(150):
            op = int(rng.integers(0, 4))
            if op == 0 or not built:  # new landmarks, in slots that may need more room
                p, s = rng.integers(0, P, 4), rng.integers(0, M + 3, 4)
                if s.max() >= M:
                    grown = max(2 * M, int(s.max()) + 1)
                    lm2, act2 = np.full((6, P, grown), np.nan), np.zeros((P, grown), dtype=bool)
                    lm2[:, :, :M], act2[:, :M] = lm, active
                    lm, active, M = lm2, act2, grown
                free = ~active[p, s]
                _, first = np.unique(p[free] * 1000 + s[free], return_index=True)
                p, s = p[free][first], s[free][first]
                lm[0:2, p, s] = rng.uniform(-30.0, 30.0, (2, len(p)))
                lm[2:6, p, s] = 0.1
                active[p, s] = True
                if built:
                    grid.add(lm[0, p, s], lm[1, p, s], s, np.full(len(s), 0.1))
                else:
                    grid.build(lm, active, M)
                    built = True
            elif op == 1:  # a step on some slots
                if rng.random() < 0.5:
                    lo = rng.uniform(-35.0, 20.0, 2)
                    hi = lo + rng.uniform(0.0, 20.0, 2)
                    slots = grid.query(lo[0], hi[0], lo[1], hi[1], M)
                else:
                    slots = np.flatnonzero(rng.random(M) < 0.5).astype(np.int64)
                compact = np.take(lm, slots, axis=2)
                on = np.take(active, slots, axis=1)
                moved = compact[0:2] + rng.normal(0.0, rng.choice([0.01, 1.0, 10.0]),
                                                  compact[0:2].shape)
                compact[0:2] = np.where(on, moved, compact[0:2])
                lm[:, :, slots] = compact
                grid.refresh(compact, on, slots)
            elif op == 2:  # pruning
                gone = active & (rng.random(active.shape) < 0.1)
                active &= ~gone
                lm[:, gone] = np.nan if rng.random() < 0.5 else 1e300
            else:  # resampling
                index = rng.integers(0, P, P)
                lm, active = lm[:, index].copy(), active[index].copy()
            _check_grid(grid, lm, active, (seed, t, op))
            most_cells = max(most_cells, int(grid.listed.max(initial=0)))
    # slots listed in more cells than the compiled scan reports: its overflow path ran
    assert most_cells > kn.SLOT_CELLS_MAX
