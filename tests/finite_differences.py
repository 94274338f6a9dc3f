"""The one finite-difference Jacobian the tests check the analytic Jacobians against."""

from __future__ import annotations

import numpy as np

from estimators.models import wrap_angle


def numeric_jacobian(f, x: np.ndarray, eps: float = 1e-6, wrap_rows=()) -> np.ndarray:
    """Central differences of f at x: (..., n) for f(x) of shape (...) and x of shape (n,).
    ``wrap_rows``: rows of f that are angles, whose differences are wrapped to [-pi, pi)."""
    x = np.asarray(x, dtype=float)
    cols = []
    for j in range(len(x)):
        d = np.zeros_like(x)
        d[j] = eps
        diff = np.asarray(f(x + d), dtype=float) - np.asarray(f(x - d), dtype=float)
        for r in wrap_rows:
            diff[r] = wrap_angle(diff[r])
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=-1)
