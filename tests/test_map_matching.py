"""Loop closure's map matching (estimators/map_matching.py) against a plain enumeration of every
two-correspondence hypothesis, and on planted constellations."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from estimators.map_matching import match_maps


def brute_force(Y, O, tol, min_sep, max_shift=math.inf, allowed=None):
    """The module docstring's rule, one hypothesis and one landmark at a time."""
    n, m = len(Y), len(O)
    ok = np.ones((n, m), bool) if allowed is None else allowed
    best = None
    tried = 0
    for i, j in itertools.combinations(range(n), 2):
        sep = math.dist(Y[i], Y[j])
        if sep < min_sep:
            continue
        for a, b in itertools.product(range(m), repeat=2):
            if a == b or not (ok[i, a] and ok[j, b]):
                continue
            if abs(math.dist(O[a], O[b]) - sep) > tol:
                continue
            phi = (math.atan2(O[b][1] - O[a][1], O[b][0] - O[a][0])
                   - math.atan2(Y[j][1] - Y[i][1], Y[j][0] - Y[i][0]))
            R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
            t = 0.5 * (O[a] + O[b]) - R @ (0.5 * (Y[i] + Y[j]))
            moved = [R @ y + t for y in Y]
            if max(math.dist(p, y) for p, y in zip(moved, Y, strict=True)) > max_shift:
                continue
            tried += 1
            choice = {}
            for y in range(n):
                d = [math.dist(moved[y], O[o]) if ok[y, o] else math.inf for o in range(m)]
                o = int(np.argmin(d))
                if d[o] <= tol and (o not in choice or (d[o], y) < choice[o]):
                    choice[o] = (d[o], y)
            count = len(choice)
            sq = sum(d * d for d, _ in choice.values())
            if count and (best is None or (count, -sq) > (best[0], -best[1])):
                pairs = sorted((y, o) for o, (_, y) in choice.items())
                best = (count, sq, pairs, phi, t, (i, j))
    return None if best is None else (*best, tried)


@pytest.mark.parametrize("seed", range(40))
def test_the_search_is_the_plain_enumeration(seed):
    rng = np.random.default_rng(seed)
    m, n = rng.integers(2, 9), rng.integers(2, 8)
    O = rng.uniform(0, 20, (m, 2))
    # part of the young set is a displaced subset of the old one, the rest new
    k = int(rng.integers(0, min(n, m) + 1))
    phi = rng.uniform(-0.4, 0.4)
    R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    Y = np.vstack([(O[rng.permutation(m)[:k]] - rng.uniform(-3, 3, 2)) @ R
                   + rng.normal(0, 0.1, (k, 2)), rng.uniform(0, 20, (n - k, 2))])
    allowed = rng.random((n, m)) > 0.15
    tol = float(rng.uniform(0.3, 1.5))
    shift = float(rng.choice([math.inf, 6.0]))
    got = match_maps(Y, O, tol, 2.0, shift, allowed)
    want = brute_force(Y, O, tol, 2.0, shift, allowed)
    if want is None:
        assert got is None
        return
    assert got is not None
    assert [tuple(p) for p in got.pairs.tolist()] == want[2]
    assert got.sq_distance == pytest.approx(want[1], abs=1e-9)
    assert got.hypotheses == want[6]
    np.testing.assert_allclose(got.apply(Y[got.pairs[:, 0]]),
                               Y[got.pairs[:, 0]] @ np.array(
                                   [[math.cos(want[3]), math.sin(want[3])],
                                    [-math.sin(want[3]), math.cos(want[3])]]) + want[4],
                               atol=1e-9)


def planted(rng, m=30, k=8, extra=4, noise=0.05, phi=0.12, shift=(4.0, -2.5)):
    """An old map, and young landmarks: k of the old ones under a rigid motion's inverse (with
    noise), plus ``extra`` new ones."""
    O = rng.uniform(0, 60, (m, 2))
    idx = rng.permutation(m)[:k]
    R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    Y = (O[idx] - np.asarray(shift)) @ R + rng.normal(0, noise, (k, 2))   # T^-1(o) + noise
    Y = np.vstack([Y, rng.uniform(0, 60, (extra, 2))])
    return Y, O, idx, R


def test_a_planted_constellation_is_found_with_its_motion():
    rng = np.random.default_rng(3)
    Y, O, idx, _ = planted(rng)
    match = match_maps(Y, O, 0.3, 1.0)
    assert match is not None
    pairs = {tuple(p) for p in match.pairs.tolist()}
    assert {(y, int(o)) for y, o in enumerate(idx)} <= pairs
    assert len(pairs) <= len(idx) + 1     # a new landmark may land near an old one by chance
    assert match.rotation == pytest.approx(0.12, abs=0.02)
    np.testing.assert_allclose(match.apply(Y[:len(idx)]), O[idx], atol=0.3)


def test_excluded_pairs_and_the_shift_bound_are_respected():
    rng = np.random.default_rng(4)
    Y, O, idx, _ = planted(rng, extra=0)
    allowed = np.ones((len(Y), len(O)), bool)
    allowed[0, idx[0]] = False            # seen in one step: two landmarks
    match = match_maps(Y, O, 0.3, 1.0, allowed=allowed)
    assert match is not None
    assert (0, int(idx[0])) not in {tuple(p) for p in match.pairs.tolist()}
    assert len(match.pairs) >= len(idx) - 1
    # the planted motion moves the young landmarks by about 4.7 (translation 4.7 plus rotation)
    moved = np.linalg.norm(match.apply(Y) - Y, axis=1).max()
    assert match_maps(Y, O, 0.3, 1.0, max_shift=moved - 1.0) is None or \
        len(match_maps(Y, O, 0.3, 1.0, max_shift=moved - 1.0).pairs) < len(idx) - 1


def test_nothing_to_match_gives_none_and_bad_arguments_are_refused():
    assert match_maps(np.zeros((1, 2)), np.ones((5, 2)), 1.0, 1.0) is None
    assert match_maps(np.array([[0.0, 0.0], [0.5, 0.0]]), np.array([[0, 0], [9, 9.0]]),
                      0.1, 1.0) is None      # the only young pair is too close
    with pytest.raises(ValueError, match="tolerance"):
        match_maps(np.zeros((3, 2)), np.zeros((3, 2)), 0.0, 1.0)
    with pytest.raises(ValueError, match="allowed"):
        match_maps(np.zeros((3, 2)), np.zeros((3, 2)), 1.0, 1.0, allowed=np.ones((2, 3), bool))


def test_false_alarms_by_hand():
    """H * P(Binomial(n - 2, p) >= K - 2), p from the local density, computed by hand."""
    rng = np.random.default_rng(11)
    O = rng.uniform(0, 40, (25, 2))
    Y = O[:6] + np.array([1.5, -0.5]) + rng.normal(0, 0.05, (6, 2))   # a translated subset
    tol = 0.4
    got = match_maps(Y, O, tol, 1.0)
    want = brute_force(Y, O, tol, 1.0)
    assert len(got.pairs) == 6 and got.hypotheses == want[6]
    i, j = want[5]
    others = [y for y in range(6) if y not in (i, j)]
    r = 10.0 * tol
    moved = got.apply(Y[others])
    p = np.mean([min(1.0, np.sum(np.linalg.norm(O - q, axis=1) <= r) * (tol / r) ** 2)
                 for q in moved])
    n, extra = len(others), len(got.pairs) - 2
    tail = sum(math.comb(n, x) * p ** x * (1 - p) ** (n - x) for x in range(extra, n + 1))
    assert got.false_alarms == pytest.approx(got.hypotheses * tail, rel=1e-9)
    assert got.false_alarms < 1e-3
    # a chance pair or two among many hypotheses: many false alarms expected
    noise = rng.uniform(0, 40, (6, 2))
    chance = match_maps(noise, O, tol, 1.0)
    assert chance is not None and chance.false_alarms > 1.0


def test_exact_ties_go_to_the_earliest_hypothesis():
    """The young triangle sits exactly on two copies in the old map, A = old {0, 3, 4} and
    B = old {1, 2, 5}. The first young pair (0, 1) meets A first (old pair (0, 3) before
    (1, 2)); the last, (1, 2), meets B first ((2, 5) before (3, 4)). Both copies pair all three
    at distance 0: the earliest hypothesis, A, is kept."""
    Y = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])
    A, B = Y + np.array([10.0, 0.0]), Y + np.array([0.0, 20.0])
    O = np.array([A[0], B[0], B[1], A[1], A[2], B[2]])
    got = match_maps(Y, O, 0.1, 1.0)
    assert got.sq_distance == 0.0
    assert got.pairs.tolist() == [[0, 0], [1, 3], [2, 4]]
    want = brute_force(Y, O, 0.1, 1.0)
    assert want[2] == [(0, 0), (1, 3), (2, 4)]


def test_an_old_landmark_equally_near_two_young_ones_keeps_the_lower_index():
    from estimators.map_matching import _pairs

    # one hypothesis, young 0, 1, 2 and old 0, 1: young 1 and 2 are both 0.5 from old 1
    D = np.array([[[0.1, 3.0], [2.0, 0.5], [2.0, 0.5]]])
    partner, sq = _pairs(D, 0.6)
    assert partner.tolist() == [[0, 1, -1]]
    assert sq.tolist() == [0.1 ** 2 + 0.25]
    # the nearer one keeps it whatever its index
    partner, _ = _pairs(np.array([[[0.1, 3.0], [2.0, 0.5], [2.0, 0.4]]]), 0.6)
    assert partner.tolist() == [[0, -1, 1]]
