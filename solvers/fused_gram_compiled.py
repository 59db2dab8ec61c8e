"""Compiled kernel of :func:`solvers.fused_gram.fused_gram_dots` (numba; imported only when a reduction runs).

Compiled with re-association and contraction (:data:`solvers._jit.NJIT_FUSED`):
exact only where :mod:`solvers.exact_dots` certifies the rows, as
:mod:`solvers.fused_gram`'s notes explain. The batched-BLAS reference it is
checked against is ``solvers.reduction.slab_statistics(compiled=False)``
(``tests/test_fused_gram.py``).
"""

from __future__ import annotations

import numba
import numpy as np

from solvers._jit import NJIT_FUSED, NJIT_FUSED_INLINE

__all__ = ["fused"]


@numba.njit(**NJIT_FUSED_INLINE)
def _load(raw16, ex16, raw32, ex32, is16, table, c, x):
    D = x.shape[1]
    K = x.shape[0] - 1
    if is16:
        for d in range(D):
            x[0, d] = table[raw16[c, d]]
        for e in range(K):
            for d in range(D):
                x[e + 1, d] = table[ex16[c, e, d]]
    else:
        for d in range(D):
            x[0, d] = np.float64(raw32[c, d])
        for e in range(K):
            for d in range(D):
                x[e + 1, d] = np.float64(ex32[c, e, d])


@numba.njit(**NJIT_FUSED)
def fused(raw16, ex16, raw32, ex32, is16, table, image_start, pair_image, pair_query, pair_start,
           image_pairs, text, gram, dots):
    n_img = image_start.size - 1
    k1 = gram.shape[1]
    D = raw16.shape[1] if is16 else raw32.shape[1]
    x = np.empty((k1, D))
    for j in range(n_img):
        p0, p1 = image_pairs[j], image_pairs[j + 1]
        for c in range(image_start[j], image_start[j + 1]):
            _load(raw16, ex16, raw32, ex32, is16, table, c, x)
            for i in range(k1):
                for m in range(i, k1):
                    acc = 0.0
                    for d in range(D):
                        acc += x[i, d] * x[m, d]
                    gram[c, i, m] = acc
                    gram[c, m, i] = acc
            for p in range(p0, p1):
                t = text[pair_query[p]]
                row = pair_start[p] + (c - image_start[j])
                for i in range(k1):
                    acc = 0.0
                    for d in range(D):
                        acc += x[i, d] * t[d]
                    dots[row, i] = acc
