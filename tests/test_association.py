"""Mutual exclusion within a step (estimators/association.py: assign_exclusive, and
assign_pairs on the acceptable pairings alone)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

import estimators.association as association
from estimators.association import (
    NEW_LANDMARK,
    acceptable,
    assign_exclusive,
    assign_pairs,
    choose_landmark,
)

MIN_LIK = math.exp(-4.0)
GATE = 3.0


def brute_force(score: np.ndarray, ok: np.ndarray, likelihood: bool) -> list[tuple[int, float, tuple]]:
    """Every injective assignment of the accepted pairings of one row, as (pairings, total
    score as a cost, assignment), best first."""
    options = [[NEW_LANDMARK, *np.flatnonzero(row).tolist()] for row in ok]
    out = []
    for a in itertools.product(*options):
        used = [k for k in a if k != NEW_LANDMARK]
        if len(used) != len(set(used)):
            continue
        total = sum(score[i, k] for i, k in enumerate(a) if k != NEW_LANDMARK)
        out.append((len(used), -total if likelihood else total, a))
    out.sort(key=lambda t: (-t[0], t[1]))
    return out


def random_scores(rng: np.random.Generator, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Log-likelihoods and squared distances with a few NaN (degenerate S) and impossible
    candidates (-inf / +inf), scaled so that about half the pairings pass either gate."""
    d2 = rng.uniform(0.0, 6.0, shape)
    ll = -0.5 * d2 - rng.uniform(0.5, 2.5, shape)
    nan = rng.random(shape) < 0.08
    ll[nan], d2[nan] = np.nan, np.nan
    impossible = rng.random(shape) < 0.08
    ll[impossible], d2[impossible] = -np.inf, np.inf
    return ll, d2


@pytest.mark.parametrize("criterion", ["likelihood", "mahalanobis"])
def test_exclusive_matches_brute_force(criterion):
    rng = np.random.default_rng(7)
    likelihood = criterion == "likelihood"
    conflicts = 0
    for _ in range(150):
        m, K = int(rng.integers(1, 6)), int(rng.integers(0, 5))
        B = 8
        ll, d2 = random_scores(rng, (B, m, K))
        got = assign_exclusive(ll, d2, criterion, MIN_LIK, GATE)
        assert got.landmark.shape == got.displaced.shape == (B, m)
        ok = acceptable(ll, d2, criterion, MIN_LIK, GATE)
        greedy = choose_landmark(ll, d2, criterion, MIN_LIK, GATE)
        score = ll if likelihood else d2
        for b in range(B):
            a = got.landmark[b]
            used = a[a != NEW_LANDMARK]
            assert len(used) == len(set(used.tolist()))
            assert all(ok[b, i, k] for i, k in enumerate(a) if k != NEW_LANDMARK)
            ranked = brute_force(score[b], ok[b], likelihood)
            best_n, best_cost, best_a = ranked[0]
            total = sum(score[b, i, k] for i, k in enumerate(a) if k != NEW_LANDMARK)
            assert len(used) == best_n
            assert (-total if likelihood else total) == pytest.approx(best_cost, abs=1e-9)
            unique = len(ranked) == 1 or ranked[1][0] < best_n or ranked[1][1] - best_cost > 1e-9
            if unique:
                assert tuple(a.tolist()) == best_a
            # displaced: unpaired although some candidate was acceptable
            np.testing.assert_array_equal(got.displaced[b], (a == NEW_LANDMARK) & ok[b].any(-1))
            g = greedy[b]
            gu = g[g != NEW_LANDMARK]
            if len(gu) == len(set(gu.tolist())):
                np.testing.assert_array_equal(a, g)  # no conflict: the per-observation choice
            else:
                conflicts += 1
    assert conflicts > 50  # the random problems do exercise the exact solver


def test_sequential_mode_is_choose_landmark_per_observation():
    rng = np.random.default_rng(3)
    ll, d2 = random_scores(rng, (20, 4, 3))
    for criterion in ("likelihood", "mahalanobis"):
        got = assign_exclusive(ll, d2, criterion, MIN_LIK, GATE, mode="sequential")
        for i in range(4):
            np.testing.assert_array_equal(
                got.landmark[:, i], choose_landmark(ll[:, i], d2[:, i], criterion, MIN_LIK, GATE))
        assert not got.displaced.any()
        # and sequential does share landmarks somewhere in these problems, exclusive never
        s = np.sort(got.landmark, axis=-1)
        assert ((s[:, 1:] == s[:, :-1]) & (s[:, 1:] >= 0)).any()


def test_two_observations_one_landmark_keeps_the_better_and_flags_the_other():
    # both observations fit landmark 0 best; observation 1 fits it better, observation 0 also
    # fits landmark 1 a little: exclusion gives 0 -> 1 and 1 -> 0 (two pairings beat one)
    d2 = np.array([[0.5, 2.0, 9.0],
                   [0.2, 8.0, 9.0],
                   [0.4, 7.0, 9.5]])
    ll = -0.5 * d2
    got = assign_exclusive(ll, d2, "mahalanobis", MIN_LIK, GATE)
    np.testing.assert_array_equal(got.landmark, [1, 0, NEW_LANDMARK])
    np.testing.assert_array_equal(got.displaced, [False, False, True])
    np.testing.assert_array_equal(choose_landmark(ll, d2, "mahalanobis", MIN_LIK, GATE), [0, 0, 0])


def test_leading_dimensions_and_degenerate_shapes():
    rng = np.random.default_rng(11)
    ll, d2 = random_scores(rng, (2, 3, 4, 3))
    got = assign_exclusive(ll, d2, "likelihood", MIN_LIK, GATE)
    flat = assign_exclusive(ll.reshape(6, 4, 3), d2.reshape(6, 4, 3), "likelihood", MIN_LIK, GATE)
    np.testing.assert_array_equal(got.landmark.reshape(6, 4), flat.landmark)
    np.testing.assert_array_equal(got.displaced.reshape(6, 4), flat.displaced)
    # K == 0: every observation new, none displaced
    none = assign_exclusive(np.zeros((5, 3, 0)), np.zeros((5, 3, 0)), "mahalanobis", MIN_LIK, GATE)
    assert none.landmark.shape == (5, 3) and (none.landmark == NEW_LANDMARK).all()
    assert not none.displaced.any()
    # m == 0
    empty = assign_exclusive(np.zeros((5, 0, 4)), np.zeros((5, 0, 4)), "likelihood", MIN_LIK, GATE)
    assert empty.landmark.shape == (5, 0)
    # all NaN: nothing acceptable
    nan = np.full((2, 2), np.nan)
    got = assign_exclusive(nan, nan, "likelihood", MIN_LIK, GATE)
    assert (got.landmark == NEW_LANDMARK).all() and not got.displaced.any()


def test_bad_arguments_raise():
    z = np.zeros((2, 2))
    with pytest.raises(ValueError, match="mode"):
        assign_exclusive(z, z, "likelihood", MIN_LIK, GATE, mode="joint")
    with pytest.raises(ValueError, match="criterion"):
        assign_exclusive(z, z, "nearest", MIN_LIK, GATE)
    with pytest.raises(ValueError, match="m, K"):
        assign_exclusive(np.zeros(3), np.zeros(3), "likelihood", MIN_LIK, GATE)


def test_vectorised_assignment_matches_scipy_on_larger_problems():
    from scipy.optimize import linear_sum_assignment

    from estimators.association import _assign_rows, gated_costs

    rng = np.random.default_rng(21)
    for m, K in ((6, 15), (6, 3), (4, 30), (1, 5), (5, 1)):
        ll, d2 = random_scores(rng, (200, m, K))
        d2[..., :2] *= 0.2  # crowd the first candidates: many conflicts
        ok = acceptable(ll, d2, "mahalanobis", MIN_LIK, GATE)
        cost = gated_costs(d2, ok, likelihood=False)
        got = _assign_rows(cost, ok)
        for b in range(200):
            r, c = linear_sum_assignment(cost[b])
            cols = np.where(got[b] >= 0, got[b], -1)
            # the total of the vectorised assignment, dummy / rejected pairings at cost W
            W = cost[b, 0, K]
            mine = sum(cost[b, i, k] if k >= 0 else W for i, k in enumerate(cols))
            assert mine == pytest.approx(cost[b][r, c].sum(), rel=1e-12, abs=1e-9)
            used = cols[cols >= 0]
            assert len(used) == len(set(used.tolist()))


def test_one_row_of_many_observations_matches_scipy_on_the_whole_problem():
    # a filter under heavy clutter: one row, many observations, few of them contested; the
    # contested-only solve must reach the optimum of the whole problem
    from scipy.optimize import linear_sum_assignment

    from estimators.association import gated_costs

    rng = np.random.default_rng(5)
    for m, K in ((60, 80), (120, 40), (30, 30)):
        d2 = rng.uniform(0.0, 200.0, (1, m, K))
        ll = -0.5 * d2
        ok = acceptable(ll, d2, "mahalanobis", MIN_LIK, GATE)
        got = assign_exclusive(ll, d2, "mahalanobis", MIN_LIK, GATE).landmark[0]
        used = got[got != NEW_LANDMARK]
        assert len(used) == len(set(used.tolist()))
        assert all(ok[0, i, k] for i, k in enumerate(got) if k != NEW_LANDMARK)
        cost = gated_costs(d2, ok, likelihood=False)[0]
        r, c = linear_sum_assignment(cost)
        best_pairs = sum(1 for i, k in zip(r, c, strict=True) if k < K and ok[0, i, k])
        best_total = sum(d2[0, i, k] for i, k in zip(r, c, strict=True) if k < K and ok[0, i, k])
        assert len(used) == best_pairs
        assert sum(d2[0, i, k] for i, k in enumerate(got) if k >= 0) == pytest.approx(best_total)
        assert (ok[0].sum(axis=0) >= 2).any()  # some candidates are contested


def test_row_by_row_and_vectorised_solvers_reach_the_same_optimum():
    # both exact methods of assign_exclusive on problems either could get: same pairings, same
    # total (ties may pick different but equally good assignments)
    from estimators.association import _assign_contested, _assign_rows, gated_costs

    rng = np.random.default_rng(11)
    for m, K in ((8, 6), (10, 12), (12, 5), (9, 20)):
        ll, d2 = random_scores(rng, (40, m, K))
        d2[..., :3] *= 0.2
        ll = -0.5 * d2 - 1.0
        ok = acceptable(ll, d2, "mahalanobis", MIN_LIK, GATE)
        greedy = choose_landmark(ll, d2, "mahalanobis", MIN_LIK, GATE)
        a = _assign_contested(d2, ok, greedy, likelihood=False)
        b = _assign_rows(gated_costs(d2, ok, likelihood=False), ok)
        for r in range(40):
            for got in (a[r], b[r]):
                used = got[got >= 0]
                assert len(used) == len(set(used.tolist()))
                assert all(ok[r, i, k] for i, k in enumerate(got) if k >= 0)
            assert (a[r] >= 0).sum() == (b[r] >= 0).sum()
            ta = sum(d2[r, i, k] for i, k in enumerate(a[r]) if k >= 0)
            tb = sum(d2[r, i, k] for i, k in enumerate(b[r]) if k >= 0)
            assert ta == pytest.approx(tb, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("criterion", ["likelihood", "mahalanobis"])
@pytest.mark.parametrize("mode", ["exclusive", "sequential"])
def test_assign_pairs_is_assign_exclusive_on_the_acceptable_pairings(criterion, mode,
                                                                      monkeypatch):
    """The same assignment, element for element, from the list of acceptable pairings as from
    the dense scores: small and large rows, few and many conflicting rows (both solvers of
    assign_exclusive, and the contested parts split or whole), ties included."""
    rng = np.random.default_rng(3)
    solvers = {"_assign_contested_pairs": 0, "_assign_rows": 0}
    inside = [False]    # count the solvers that assign_pairs calls, not assign_exclusive's
    for name in solvers:
        inner = getattr(association, name)

        def spy(*args, _inner=inner, _name=name, **kwargs):
            solvers[_name] += inside[0]
            return _inner(*args, **kwargs)

        monkeypatch.setattr(association, name, spy)
    for _ in range(150):
        B, m, K = int(rng.integers(1, 30)), int(rng.integers(1, 40)), int(rng.integers(0, 40))
        d2 = rng.uniform(0.0, 6.0, (B, m, K))
        if rng.random() < 0.3:
            d2 = np.round(d2, 1)      # ties
        ll = -0.5 * d2 - 1.0
        ok = acceptable(ll, d2, criterion, MIN_LIK, GATE) & (rng.random((B, m, K)) < 0.5)
        ll, d2 = np.where(ok, ll, -np.inf), np.where(ok, d2, np.inf)
        want = assign_exclusive(ll, d2, criterion, MIN_LIK, GATE, mode=mode)
        b, i, k = np.nonzero(ok)
        inside[0] = True
        got = assign_pairs(b, i, k, (ll if criterion == "likelihood" else d2)[b, i, k],
                           (B, m, K), criterion, mode)
        inside[0] = False
        np.testing.assert_array_equal(got.landmark, want.landmark)
        np.testing.assert_array_equal(got.displaced, want.displaced)
    if mode == "exclusive":
        assert solvers["_assign_contested_pairs"] > 10 and solvers["_assign_rows"] > 10
