"""Resampling: the same indices as filterpy for the same uniform draws; unbiasedness."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy import monte_carlo

from fastslam.resampling import (
    RESAMPLERS,
    effective_sample_size,
    indices_from_positions,
    resampler,
    residual_resample,
    systematic_indices,
)


def random_weights(rng: np.random.Generator, n: int) -> np.ndarray:
    w = rng.gamma(0.5, size=n)
    return w / w.sum()


@pytest.mark.parametrize("n", [1, 2, 7, 25, 1000])
def test_systematic_matches_filterpy_for_the_same_offset(n: int) -> None:
    w = random_weights(np.random.default_rng(n), n)
    for seed in range(5):
        # filterpy draws its offset from the global np.random: seed it only here.
        np.random.seed(seed)  # noqa: NPY002
        u = np.random.random()  # noqa: NPY002
        np.random.seed(seed)  # noqa: NPY002
        expected = monte_carlo.systematic_resample(w)
        np.testing.assert_array_equal(systematic_indices(w, u), expected)


@pytest.mark.parametrize("n", [3, 25, 500])
def test_stratified_and_multinomial_match_filterpy_for_the_same_draws(n: int) -> None:
    w = random_weights(np.random.default_rng(10 + n), n)
    for seed in range(5):
        np.random.seed(seed)  # noqa: NPY002
        u = np.random.random(n)  # noqa: NPY002
        np.random.seed(seed)  # noqa: NPY002
        expected = monte_carlo.stratified_resample(w)
        np.testing.assert_array_equal(indices_from_positions(w, (u + np.arange(n)) / n), expected)
        np.random.seed(seed)  # noqa: NPY002
        expected = monte_carlo.multinomial_resample(w)
        np.testing.assert_array_equal(np.minimum(np.searchsorted(np.cumsum(w), u), n - 1),
                                      expected)
        # and our multinomial draws from a Generator with the same searchsorted rule
        g = np.random.default_rng(seed)
        draws = np.random.default_rng(seed).random(n)
        c = np.cumsum(w)
        c[-1] = 1.0
        np.testing.assert_array_equal(RESAMPLERS["multinomial"](w, g),
                                      np.minimum(np.searchsorted(c, draws), n - 1))


def test_generator_versions_use_only_the_generator() -> None:
    w = random_weights(np.random.default_rng(0), 50)
    for name, fn in RESAMPLERS.items():
        np.random.seed(1)  # noqa: NPY002
        before = np.random.get_state()[1].copy()  # noqa: NPY002
        a = fn(w, np.random.default_rng(7))
        b = fn(w, np.random.default_rng(7))
        assert np.array_equal(np.random.get_state()[1], before), name  # noqa: NPY002
        np.testing.assert_array_equal(a, b)
        assert a.shape == (50,) and a.min() >= 0 and a.max() < 50


@pytest.mark.parametrize("name", sorted(RESAMPLERS))
def test_schemes_are_unbiased(name: str) -> None:
    rng = np.random.default_rng(3)
    n = 20
    w = random_weights(np.random.default_rng(4), n)
    counts = np.zeros(n)
    trials = 4000
    fn = resampler(name)
    for _ in range(trials):
        counts += np.bincount(fn(w, rng), minlength=n)
    mean = counts / trials
    # E[copies of i] = N w_i; the tolerance is about 5 standard errors of a multinomial draw
    se = np.sqrt(n * w * (1 - w) / trials)
    assert np.all(np.abs(mean - n * w) <= 5 * se + 1e-3), (name, mean - n * w)


@pytest.mark.parametrize("name", ["systematic", "stratified", "residual"])
def test_low_variance_schemes_keep_floor_copies(name: str) -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        w = random_weights(rng, 30)
        counts = np.bincount(resampler(name)(w, rng), minlength=30)
        if name == "residual":
            assert np.all(counts >= np.floor(30 * w))
        if name == "systematic":
            assert np.all(np.abs(counts - 30 * w) < 1.0 + 1e-9)


def test_residual_fixes_filterpys_fraction_bug() -> None:
    # Three particles with weights (0.5, 0.5, 0): N w = (1.5, 1.5, 0); the last must never be
    # drawn (filterpy's residual uses w - floor(N w) and can draw it).
    w = np.array([0.5, 0.5, 0.0])
    rng = np.random.default_rng(0)
    for _ in range(200):
        idx = residual_resample(w, rng)
        assert 2 not in idx
        assert sorted(np.bincount(idx, minlength=3)[:2]) in ([1, 2], [2, 1])


def test_effective_sample_size() -> None:
    assert effective_sample_size(np.full(8, 1 / 8)) == pytest.approx(8.0)
    assert effective_sample_size(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0)


def test_unknown_scheme_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown resampling"):
        resampler("wheel")


def test_trailing_zero_weights_are_never_drawn():
    """Weights that sum to one ulp short of 1 with zero weights at the end: a position in the
    gap [sum w, 1) goes to the last particle of positive weight, not to a zero-weight one."""
    w = np.array([0.1] * 10 + [0.0, 0.0])
    assert np.cumsum(w)[-1] < 1.0
    positions = np.array([0.0, 0.5, np.cumsum(w)[-1], np.nextafter(1.0, 0.0)])
    assert indices_from_positions(w, positions).tolist() == [0, 5, 9, 9]
    # a positive last weight keeps the last bin
    assert indices_from_positions(np.array([0.5, 0.5]), np.array([0.99])).tolist() == [1]
