"""BLAS's symmetric rank-k update on a block of a larger matrix.

scipy's Python wrapper of ``dsyrk`` accepts only a contiguous C matrix and copies any other
(a view into a larger buffer, whose rows are further apart than its width). EKF-SLAM keeps its
covariance in a buffer with room to grow (:class:`estimators.ekf_slam.SlamEKF`), so it calls
the same BLAS routine that scipy exports for Cython (``scipy.linalg.cython_blas``) through
ctypes, with the view's row stride as BLAS's leading dimension: the update is done in place,
with no copy of the n x n matrix.
"""

from __future__ import annotations

import ctypes
from functools import cache

import numpy as np

_double_p = ctypes.POINTER(ctypes.c_double)
_int_p = ctypes.POINTER(ctypes.c_int)


@cache
def _dsyrk() -> ctypes._CFuncPtr:
    """scipy's ``dsyrk`` (Fortran calling convention, every argument by reference)."""
    import scipy.linalg.cython_blas as cython_blas

    capsule = cython_blas.__pyx_capi__["dsyrk"]
    # prototypes of our own: setting argtypes on ctypes.pythonapi's would change them for
    # every other user in the process
    get_name = ctypes.PYFUNCTYPE(ctypes.c_char_p, ctypes.py_object)(
        ("PyCapsule_GetName", ctypes.pythonapi))
    get_pointer = ctypes.PYFUNCTYPE(ctypes.c_void_p, ctypes.py_object, ctypes.c_char_p)(
        ("PyCapsule_GetPointer", ctypes.pythonapi))
    address = get_pointer(capsule, get_name(capsule))
    # uplo, trans, n, k, alpha, a, lda, beta, c, ldc; the arrays' addresses are passed as
    # integers (their ``ctypes.data``), which costs a fraction of building ctypes pointers
    p = ctypes.c_void_p
    signature = ctypes.CFUNCTYPE(None, ctypes.c_char_p, ctypes.c_char_p, _int_p, _int_p,
                                 _double_p, p, _int_p, _double_p, p, _int_p)
    return signature(address)


def syrk_lower(C: np.ndarray, G: np.ndarray, alpha: float = 1.0) -> None:
    """C += alpha G G^T on and below the diagonal of C, in place; the strict upper triangle
    is not touched.

    C (n, n): a writeable C-ordered matrix or a block ``buffer[:n, :n]`` of one (rows a
    constant stride of at least n entries apart, entries within a row adjacent).
    G (n, k), any layout (a Fortran-ordered copy is passed to BLAS when it is not one,
    n k entries).
    """
    n, k = G.shape
    item = C.itemsize
    rows_ok = n <= 1 or (C.strides[1] == item and C.strides[0] % item == 0
                         and C.strides[0] >= n * item)
    if C.shape != (n, n) or C.dtype != np.float64 or not rows_ok:
        raise ValueError(f"C must be a ({n}, {n}) float64 block of rows a whole number of "
                         f"entries apart with adjacent entries, got {C.shape} {C.dtype} with "
                         f"strides {C.strides}")
    if not C.flags.writeable:
        raise ValueError("C is read-only")
    if n == 0 or k == 0:
        return
    G = np.asfortranarray(G, dtype=np.float64)
    ldc = C.strides[0] // C.itemsize if n > 1 else 1
    # C's memory read in Fortran order is C^T with leading dimension ldc: BLAS's upper
    # triangle of C^T is C's lower one
    n_, k_ = ctypes.c_int(n), ctypes.c_int(k)
    _dsyrk()(b"U", b"N", n_, k_, ctypes.c_double(alpha), G.ctypes.data, n_,
             ctypes.c_double(1.0), C.ctypes.data, ctypes.c_int(ldc))


__all__ = ["syrk_lower"]
