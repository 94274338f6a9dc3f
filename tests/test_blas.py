"""The in-place symmetric rank-k update on a block of a larger buffer (estimators/blas.py)."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.blas import syrk_lower


@pytest.mark.parametrize("n,capacity,k,alpha", [(1, 1, 1, 1.0), (5, 9, 2, -1.0),
                                                 (37, 50, 7, 0.5), (300, 301, 12, -1.0)])
def test_syrk_lower_updates_the_blocks_lower_triangle_in_place(n, capacity, k, alpha):
    rng = np.random.default_rng(n)
    buffer = rng.standard_normal((capacity, capacity))
    before = buffer.copy()
    C = buffer[:n, :n]
    G = rng.standard_normal((n, k))
    syrk_lower(C, G, alpha)
    want = before[:n, :n] + alpha * G @ G.T
    np.testing.assert_allclose(np.tril(C), np.tril(want), rtol=1e-13, atol=1e-12)
    # the strict upper triangle and everything outside the block are left as they were
    np.testing.assert_array_equal(np.triu(C, 1), np.triu(before[:n, :n], 1))
    np.testing.assert_array_equal(buffer[n:], before[n:])
    np.testing.assert_array_equal(buffer[:, n:], before[:, n:])


def test_syrk_lower_takes_g_in_any_layout_and_refuses_other_blocks():
    rng = np.random.default_rng(0)
    G = rng.standard_normal((6, 3))
    C1, C2 = np.zeros((6, 6)), np.zeros((6, 6))
    syrk_lower(C1, G)
    syrk_lower(C2, np.asfortranarray(G[:, ::-1]))       # the same columns, another layout
    np.testing.assert_allclose(C1, C2, rtol=1e-14)
    with pytest.raises(ValueError, match="adjacent entries"):
        syrk_lower(np.zeros((6, 6)).T, G)                 # rows adjacent, not their entries
    with pytest.raises(ValueError, match=r"\(6, 6\)"):
        syrk_lower(np.zeros((5, 5)), G)
    with pytest.raises(ValueError, match="float64"):
        syrk_lower(np.zeros((6, 6), dtype=np.float32), G)
    with pytest.raises(ValueError, match="whole number"):
        syrk_lower(np.zeros((6, 6))[::-1], G)            # rows in reverse: a negative stride
    read_only = np.zeros((6, 6))
    read_only.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        syrk_lower(read_only, G)
    syrk_lower(np.zeros((0, 0)), np.zeros((0, 3)))      # nothing to do
