"""Angle conventions shared by every model: radians, wrapped to [-pi, pi)."""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(angle: np.ndarray | float, out: np.ndarray | None = None) -> np.ndarray:
    """Wrap angles (any shape) to [-pi, pi); into ``out`` if given (may be ``angle`` itself).

    x - 2 pi floor((x + pi) / 2 pi) lies in [-pi, pi) in real numbers; in floating point the
    quotient can round onto an integer (x = pi - 1 ulp gives -pi - 1 ulp), so a result that
    rounding put outside the interval is moved back by one turn (exact: r and 2 pi are within
    a factor of 2 of each other, Sterbenz)."""
    a = np.asarray(angle, dtype=float)
    # floor instead of %: several times faster on large arrays (FastSLAM's hot path)
    if a.ndim == 0 and out is None:
        x = float(a)
        if math.isfinite(x):   # the same IEEE operations in math: a filter's scalar headings
            r = x - TWO_PI * math.floor((x + math.pi) / TWO_PI)
            if r < -math.pi:
                r += TWO_PI
            return np.float64(r - TWO_PI if r >= math.pi else r)
        return a - 2.0 * np.pi * np.floor((a + np.pi) / (2.0 * np.pi))
    turns = a + np.pi
    turns /= 2.0 * np.pi
    np.floor(turns, out=turns)
    turns *= 2.0 * np.pi
    r = np.subtract(a, turns, out=out)
    low = r < -np.pi
    if low.any():
        r[low] += TWO_PI
    high = r >= np.pi
    if high.any():
        r[high] -= TWO_PI
    return r


def circular_mean(angles: np.ndarray, weights: np.ndarray | None = None, axis: int = -1) -> np.ndarray:
    """Weighted circular mean of angles along ``axis`` (atan2 of the mean sine and cosine)."""
    angles = np.asarray(angles, dtype=float)
    if weights is None:
        s, c = np.sin(angles).mean(axis=axis), np.cos(angles).mean(axis=axis)
    else:
        w = np.asarray(weights, dtype=float)
        s = (w * np.sin(angles)).sum(axis=axis) / w.sum(axis=axis)
        c = (w * np.cos(angles)).sum(axis=axis) / w.sum(axis=axis)
    return wrap_angle(np.arctan2(s, c))
