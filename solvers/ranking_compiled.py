"""Compiled per-sample ranking of :func:`solvers.ranking.descending_order` (numba; imported only for large batches).

``segment_order(key, offsets)`` is ``np.lexsort((key, seg))`` for rows
grouped by sample (``seg`` non-decreasing): a stable sort of each sample's
rows by ``key``, ties in index order. The caller passes integer keys whose
order is the scores' (so no float comparison rule is involved).
"""

from __future__ import annotations

import numba
import numpy as np

from solvers._jit import NJIT_ROWS

__all__ = ["segment_order"]


@numba.njit(**NJIT_ROWS)
def segment_order(key, offsets):
    """Row indices sorted by (sample, key), stable: the order ``np.lexsort((key, seg))`` gives."""
    out = np.empty(key.size, np.int64)
    for s in range(offsets.size - 1):
        a, b = offsets[s], offsets[s + 1]
        if b > a:
            o = np.argsort(key[a:b], kind="mergesort")
            for i in range(b - a):
                out[a + i] = a + o[i]
    return out
