"""The row-deterministic arithmetic of :mod:`solvers.intervals`'s numpy reference.

Every function here works on whole batches of rows as element-wise
operations, each sum in one fixed order (left to right over the index), so
that a row's numbers depend on that row alone (a batched ``einsum``/BLAS
product may round identical rows differently by position). The compiled
twin, :mod:`solvers.intervals._compiled`, repeats these orders row by row.
"""

from __future__ import annotations

import numpy as np

#: Rows per block of the element-wise kernels (:func:`_bilinear`,
#: :func:`_gram_row_checks`): a block of Gram matrices (4096 x 100 doubles,
#: 3.3 MB) stays in cache while its K+1 squared entries are visited. Blocking
#: changes no number: every operation is element-wise over the rows.
_BLOCK = 4096


def _gram_row_checks(G: np.ndarray):
    """Per row of ``G`` [N, n, n]: all entries finite, and ``max |G - G^T|``.

    Block by block (``_BLOCK`` rows), so the temporaries stay small; the
    values are those of the whole-array expressions.
    """
    N = G.shape[0]
    finite = np.empty(N, dtype=bool)
    asym = np.empty(N)
    for s in range(0, N, _BLOCK):
        g = G[s:s + _BLOCK]
        finite[s:s + g.shape[0]] = np.isfinite(g).all(axis=(1, 2))
        with np.errstate(invalid="ignore"):  # inf - inf in a non-finite row: NaN, and `finite` says why
            asym[s:s + g.shape[0]] = np.abs(g - np.swapaxes(g, 1, 2)).max(axis=(1, 2))
    return finite, asym


def _gram_checks(G: np.ndarray):
    """Per row of ``G`` [N, n, n]: finite, ``max |G - G^T|``, diagonal > 0, ``max |diag|`` (numpy reference)."""
    finite, asym = _gram_row_checks(G)
    diag = np.diagonal(G, axis1=1, axis2=2)
    return finite, asym, (diag > 0).all(axis=1), np.abs(diag).max(axis=1)


def _quad(G: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Row-wise ``lam @ G @ lam``, summed in one fixed order (row-deterministic).

    :math:`\\sum_i \\lambda_i (\\sum_j G_{ij} \\lambda_j)` with both sums
    running over the index in increasing order, as element-wise operations
    over the rows: a row's value depends on that row alone (a batched
    ``einsum``/BLAS product may round identical rows differently by position).
    """
    return _bilinear(G, lam, lam)


def _bilinear(G: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Row-wise ``y @ G @ x`` in the fixed order of :func:`_quad`.

    Computed block by block (``_BLOCK`` rows, each block transposed to
    ``[n, n, rows]`` so every step reads contiguous memory); the operations
    and their order per row are those of
    ``out = sum_i y_i * (sum_j G_ij x_j)`` with both sums left to right, so
    the numbers do not depend on the blocking (issue 12: 3-4x faster than
    the strided whole-batch loop, bit for bit the same).
    """
    N, n = x.shape
    out = np.empty(N)
    for s in range(0, N, _BLOCK):
        e = min(s + _BLOCK, N)
        g = np.ascontiguousarray(G[s:e].transpose(1, 2, 0))
        xs = np.ascontiguousarray(x[s:e].T)
        ys = xs if y is x else np.ascontiguousarray(y[s:e].T)
        acc = np.zeros(e - s)
        tmp = np.empty(e - s)
        for i in range(n):
            inner = g[i, 0] * xs[0]
            for j in range(1, n):
                np.multiply(g[i, j], xs[j], out=tmp)
                inner += tmp
            np.multiply(ys[i], inner, out=tmp)
            acc += tmp
        out[s:e] = acc
    return out


def _matvec(G: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Row-wise ``G @ x`` ([N, n, n] by [N, n]), each entry summed over ``j`` left to right.

    ``out_i = G_i0 x_0 + G_i1 x_1 + ...`` as element-wise operations over
    the rows, the order :mod:`solvers.intervals._compiled` repeats (numpy's
    ``einsum`` sums in SIMD lanes whose order depends on the CPU).
    """
    out = G[:, :, 0] * x[:, 0, None]
    for j in range(1, x.shape[-1]):
        out = out + G[:, :, j] * x[:, j, None]
    return out


def _rowsum(x: np.ndarray) -> np.ndarray:
    """Row-wise sum over the last axis, left to right (``x.sum(-1)`` sums pairwise)."""
    out = x[..., 0].copy()
    for i in range(1, x.shape[-1]):
        out = out + x[..., i]
    return out


def _dot(a: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Row-wise ``a @ lam`` in increasing index order (row-deterministic)."""
    out = a[:, 0] * lam[:, 0]
    for i in range(1, lam.shape[-1]):
        out = out + a[:, i] * lam[:, i]
    return out


def _score(G: np.ndarray, a: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Batched cosine without validation; NaN where ``lam @ G @ lam <= 0``.

    Row-deterministic (:func:`_quad`, :func:`_dot`): bitwise-identical rows
    get bitwise-identical scores wherever they sit in the batch.
    """
    num = _dot(a, lam)
    quad = _quad(G, lam)
    out = np.full(num.shape, np.nan)
    ok = quad > 0
    out[ok] = num[ok] / np.sqrt(quad[ok])
    return out
