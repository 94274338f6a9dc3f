"""GOSPA for maps: hand-computed cases, brute force over all assignments, and Stone Soup."""

from __future__ import annotations

import datetime
import itertools

import numpy as np
import pytest

from comparisons.metrics import RigidTransform2D
from comparisons.metrics.gospa import map_gospa


def brute_force_gospa(X: np.ndarray, Y: np.ndarray, c: float, p: float) -> float:
    """The paper's definition enumerated: every partial one-to-one assignment gamma, cost
    sum min(d, c)^p over gamma + c^p / 2 per unassigned point of either set; the minimum."""
    best = c**p / 2 * (len(X) + len(Y))
    for k in range(1, min(len(X), len(Y)) + 1):
        for rows in itertools.combinations(range(len(X)), k):
            for cols in itertools.permutations(range(len(Y)), k):
                d = np.linalg.norm(X[list(rows)] - Y[list(cols)], axis=1)
                cost = np.sum(np.minimum(d, c) ** p) + c**p / 2 * (len(X) + len(Y) - 2 * k)
                best = min(best, cost)
    return best ** (1 / p)


def test_hand_computed_case():
    # one pair 1 apart, one estimate 10 away from everything (false), one truth alone (missed)
    est = np.array([[0.0, 0.0], [10.0, 0.0]])
    truth = np.array([[1.0, 0.0], [0.0, -20.0]])
    g = map_gospa(est, truth, c=3.0, p=2)
    assert g.localisation == pytest.approx(1.0)
    assert (g.missed, g.false) == (1, 1)
    assert g.total == pytest.approx(np.sqrt(1.0 + 9.0 / 2 * 2))
    assert g.pairs.tolist() == [[0, 0]]


def test_pair_at_or_beyond_cutoff_is_a_miss_and_a_false():
    est = np.array([[0.0, 0.0]])
    for dist in (3.0, 5.0):  # exactly c and beyond
        g = map_gospa(est, np.array([[dist, 0.0]]), c=3.0, p=1)
        assert (g.missed, g.false, len(g.pairs)) == (1, 1, 0)
        assert g.localisation == 0.0
        assert g.total == pytest.approx(3.0)


def test_perfect_map_is_zero_and_order_p_enters():
    truth = np.array([[0.0, 0.0], [5.0, 5.0], [9.0, 1.0]])
    assert map_gospa(truth[::-1], truth, c=2.0).total == 0.0
    shifted = truth + np.array([0.5, 0.0])
    assert map_gospa(shifted, truth, c=2.0, p=1).total == pytest.approx(1.5)
    assert map_gospa(shifted, truth, c=2.0, p=3).total == pytest.approx((3 * 0.5**3) ** (1 / 3))


@pytest.mark.parametrize(("M", "N"), [(0, 0), (0, 3), (4, 0)])
def test_empty_maps(M, N):
    rng = np.random.default_rng(M * 10 + N)
    g = map_gospa(rng.normal(size=(M, 2)), rng.normal(size=(N, 2)), c=2.0, p=2)
    assert (g.missed, g.false, g.localisation) == (N, M, 0.0)
    assert g.total == pytest.approx(np.sqrt(4.0 / 2 * (M + N)))
    assert g.pairs.shape == (0, 2)


def test_non_finite_estimates_are_false_landmarks():
    truth = np.array([[0.0, 0.0], [4.0, 0.0]])
    est = np.array([[np.nan, 1.0], [0.1, 0.0], [np.inf, np.inf], [4.0, 0.2]])
    g = map_gospa(est, truth, c=1.0, p=2)
    assert g.non_finite == 2
    assert (g.missed, g.false) == (0, 2)
    assert g.pairs.tolist() == [[1, 0], [3, 1]]  # indices into the given rows
    assert g.localisation == pytest.approx(0.01 + 0.04)
    clean = map_gospa(est[[1, 3]], truth, c=1.0, p=2)
    assert g.total == pytest.approx(np.sqrt(clean.total**2 + 2 * 0.5))


def test_bad_input_raises_a_clear_error():
    with pytest.raises(ValueError, match="true landmarks must be finite"):
        map_gospa(np.zeros((1, 2)), np.array([[np.nan, 0.0]]), c=1.0)
    with pytest.raises(ValueError, match="cut-off"):
        map_gospa(np.zeros((1, 2)), np.zeros((1, 2)), c=0.0)
    with pytest.raises(ValueError, match="order p"):
        map_gospa(np.zeros((1, 2)), np.zeros((1, 2)), c=1.0, p=0.5)
    with pytest.raises(ValueError, match="alpha"):
        map_gospa(np.zeros((1, 2)), np.zeros((1, 2)), c=1.0, alpha=1.0)


def test_transform_is_applied_to_the_estimate():
    truth = np.array([[0.0, 0.0], [3.0, 1.0]])
    tf = RigidTransform2D(angle=0.0, t=np.array([1.0, -2.0]))
    g = map_gospa(truth - np.array([1.0, -2.0]), truth, c=1.0, transform=tf)
    assert g.total == pytest.approx(0.0, abs=1e-12)


def test_matches_brute_force_on_random_small_sets():
    rng = np.random.default_rng(7)
    for _ in range(60):
        M, N = rng.integers(0, 5, size=2)
        X, Y = rng.uniform(0, 4, size=(M, 2)), rng.uniform(0, 4, size=(N, 2))
        c, p = rng.uniform(0.3, 3.0), rng.choice([1.0, 2.0, 3.0])
        g = map_gospa(X, Y, c=c, p=p)
        assert g.total == pytest.approx(brute_force_gospa(X, Y, c, p), rel=1e-10, abs=1e-12)
        assert g.total == pytest.approx((g.localisation + c**p / 2 * (g.missed + g.false))
                                        ** (1 / p))
        assert g.missed == N - len(g.pairs) and g.false == M - len(g.pairs)


def test_matches_stone_soup():
    from stonesoup.metricgenerator.ospametric import GOSPAMetric
    from stonesoup.types.state import State

    stamp = datetime.datetime(2017, 7, 10)
    rng = np.random.default_rng(3)
    for _ in range(30):
        M, N = rng.integers(1, 9, size=2)
        X, Y = rng.uniform(0, 10, size=(M, 2)), rng.uniform(0, 10, size=(N, 2))
        c, p = float(rng.uniform(0.5, 5.0)), float(rng.choice([1, 2]))
        ref = GOSPAMetric(p=p, c=c)
        metric, _ = ref.compute_gospa_metric([State(x[:, None], timestamp=stamp) for x in X],
                                             [State(y[:, None], timestamp=stamp) for y in Y])
        v = metric.value
        g = map_gospa(X, Y, c=c, p=p)
        assert g.total == pytest.approx(float(v["distance"]), rel=1e-9)
        assert g.localisation == pytest.approx(float(v["localisation"]), rel=1e-9, abs=1e-12)
        # Stone Soup reports the missed and false parts as costs c^p / 2 per landmark
        assert g.missed * c**p / 2 == pytest.approx(float(v["missed"]), abs=1e-9)
        assert g.false * c**p / 2 == pytest.approx(float(v["false"]), abs=1e-9)
