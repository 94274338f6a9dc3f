"""GTSAM's errors and marginals where Cholesky gives up: one place for the smoother and the
calibrated batch.

GTSAM's Cholesky elimination meets a pivot it cannot take on an ill-conditioned graph (a long
chain of tight headings under loose positions: Victoria Park), in any elimination order, and
raises an "indeterminate system" error; QR is stable there and slower. :class:`Marginals`
answers as ``gtsam.Marginals`` does and falls back to QR where Cholesky gives up.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

# Errors GTSAM raises through its Python bindings (indeterminate system -> RuntimeError, a key
# missing from the Bayes tree -> IndexError, a bad value type -> ValueError).
GTSAM_ERRORS = (RuntimeError, ValueError, IndexError)


def cholesky_gave_up(error: Exception) -> bool:
    """Whether GTSAM's error is the indeterminate-system one (a pivot Cholesky cannot take),
    the one a switch to QR can mend."""
    return isinstance(error, RuntimeError) and "ndeterminate" in str(error)


class Marginals:
    """The marginals of ``graph`` linearised at ``values``, as ``gtsam.Marginals`` answers them
    (Cholesky); where Cholesky gives up (:func:`cholesky_gave_up`), in the constructor or in a
    query, that query and every later one is answered by a QR iSAM2 over the same graph at the
    same linearisation point (the Python wrapper does not expose Marginals' own QR; the two
    agree to round-off where both succeed)."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        self._graph, self._values = graph, values
        self._qr: gtsam.ISAM2 | None = None
        self._cholesky: gtsam.Marginals | None = None
        try:
            self._cholesky = gtsam.Marginals(graph, values)
        except GTSAM_ERRORS as e:
            if not cholesky_gave_up(e):
                raise

    def _ask(self, method: str, *args: Any) -> Any:
        if self._cholesky is not None:
            try:
                return getattr(self._cholesky, method)(*args)
            except GTSAM_ERRORS as e:
                if not cholesky_gave_up(e):
                    raise
                self._cholesky = None
        if self._qr is None:
            params = gtsam.ISAM2Params()
            params.setFactorization("QR")
            qr = gtsam.ISAM2(params)
            qr.update(self._graph, self._values)
            self._qr = qr   # only once it holds the graph: a failed update is not asked again
        return getattr(self._qr, method)(*args)

    @property
    def factorization(self) -> str:
        """"QR" once a query was answered by the QR iSAM2, else "CHOLESKY"."""
        return "CHOLESKY" if self._qr is None else "QR"

    def marginalCovariance(self, key: int) -> np.ndarray:
        return self._ask("marginalCovariance", key)

    def jointMarginalCovariance(self, keys: list[int]) -> Any:
        return self._ask("jointMarginalCovariance", keys)


__all__ = ["GTSAM_ERRORS", "Marginals", "cholesky_gave_up"]
