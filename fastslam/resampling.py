"""Resampling schemes for a particle set, drawing randomness only from a numpy Generator.

filterpy's ``filterpy.monte_carlo`` functions draw from the global ``np.random`` state, so they
cannot be used here; these implementations take a :class:`numpy.random.Generator` and return the
same indices as filterpy for the same uniform draws (systematic, stratified, multinomial; tested).
filterpy's residual resampling takes the fractional parts of ``w - floor(N w)`` (a known bug);
:func:`residual_resample` uses ``N w - floor(N w)`` as in Liu and Chen (1998).

All functions: ``weights`` (N,) normalised (sum 1), returns ancestor indices (N,) int.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def effective_sample_size(weights: np.ndarray) -> float:
    """N_eff = 1 / sum w_i^2 for normalised weights (N,)."""
    w = np.asarray(weights, dtype=float)
    return float(1.0 / np.sum(w * w))


def _cumulative(weights: np.ndarray) -> np.ndarray:
    c = np.cumsum(np.asarray(weights, dtype=float))
    # round-off: the last bin of positive weight must catch every position < 1 (the sum may
    # fall short of 1 by an ulp); trailing zero weights share its value, and searchsorted
    # (side "right") picks the first of equal entries, so they are never drawn
    c[c >= c[-1]] = 1.0
    return c


def indices_from_positions(weights: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """For each position in [0, 1), the first j with position < cumsum(w)[j] (N,)."""
    c = _cumulative(weights)
    idx = np.searchsorted(c, positions, side="right")
    return np.minimum(idx, len(c) - 1)


def systematic_indices(weights: np.ndarray, offset: float) -> np.ndarray:
    """Low-variance resampling with one uniform ``offset`` in [0, 1): positions (offset + i) / N."""
    n = len(weights)
    return indices_from_positions(weights, (offset + np.arange(n)) / n)


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic (low-variance) resampling: one uniform draw for all N positions."""
    return systematic_indices(weights, float(rng.random()))


def stratified_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Stratified resampling: one uniform draw in each of the N strata [i/N, (i+1)/N)."""
    n = len(weights)
    return indices_from_positions(weights, (rng.random(n) + np.arange(n)) / n)


def multinomial_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Multinomial resampling: N independent draws (in draw order, as filterpy)."""
    n = len(weights)
    c = _cumulative(weights)
    return np.minimum(np.searchsorted(c, rng.random(n)), n - 1)


def residual_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Residual resampling: floor(N w_i) copies of each particle, the rest multinomially from
    the residuals N w_i - floor(N w_i)."""
    w = np.asarray(weights, dtype=float)
    n = len(w)
    copies = np.floor(n * w).astype(int)
    fixed = np.repeat(np.arange(n), copies)
    rest = n - len(fixed)
    if rest == 0:
        return fixed
    residual = n * w - copies
    residual /= residual.sum()
    c = _cumulative(residual)
    drawn = np.minimum(np.searchsorted(c, rng.random(rest)), n - 1)
    return np.sort(np.concatenate([fixed, drawn]))


RESAMPLERS: dict[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]] = {
    "systematic": systematic_resample,
    "stratified": stratified_resample,
    "multinomial": multinomial_resample,
    "residual": residual_resample,
}


def resampler(name: str) -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
    """The resampling function of a scheme name (one of RESAMPLERS)."""
    if name not in RESAMPLERS:
        raise ValueError(f"unknown resampling scheme {name!r}; known: {', '.join(RESAMPLERS)}")
    return RESAMPLERS[name]
