"""The C library's math over arrays, compiled: the same bits as MuJoCo's calls, at numpy's speed.

numpy's own vectorised ``arctan2`` (SIMD builds) may differ from the C library's ``atan2`` in the
last bit (about 1 in 400 of random arguments on the 2-core machine); MuJoCo calls the C library's,
and numba's ``math.atan2`` is that function. Imported only where used (it imports numba).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _atan2_loop(y, x, out):  # pragma: no cover (compiled)
    for i in range(y.shape[0]):
        out[i] = math.atan2(y[i], x[i])


def atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The C library's ``atan2(y, x)`` [rad] of each pair of elements (same shapes)."""
    y, x = np.broadcast_arrays(np.asarray(y, np.float64), np.asarray(x, np.float64))
    out = np.empty(y.shape)
    _atan2_loop(np.ascontiguousarray(y).reshape(-1), np.ascontiguousarray(x).reshape(-1), out.reshape(-1))
    return out
