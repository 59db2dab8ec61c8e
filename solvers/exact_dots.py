"""Fixed-order dot products at batched-BLAS speed, where the sum is provably exact.

:mod:`solvers.rowsum` sums every dot product in one fixed order so that a
row's value depends on that row only; written element-wise, that order is
slow. This module computes the same numbers, bit for bit, with batched
matrix products (BLAS ``gemm``), falling back to
:mod:`solvers.rowsum` only where it cannot prove the two agree.

The certificate (proof in ``docs/theory/exact-dots.md``)
--------------------------------------------------
Call a power of two :math:`g_x` a *granule* of a vector :math:`x` when every
entry of :math:`x` is an integer multiple of :math:`g_x` (every float16 is
a multiple of :math:`2^{-24}`, every float32 of :math:`2^{-149}`; the
largest granule of a vector is the lowest set bit among its entries). If

.. math::

    \\|x\\|^2 \\le 2^{52} g_x^2, \\qquad \\|y\\|^2 \\le 2^{52} g_y^2,
    \\qquad g_x, g_y \\ge 2^{-537},

then every product :math:`x_d y_d` and every partial sum of them, in any
order, is an integer multiple of :math:`g_x g_y` of magnitude at most
:math:`\\sum_d |x_d y_d| \\le \\|x\\| \\|y\\| \\le 2^{52} g_x g_y < 2^{53}
g_x g_y` (Cauchy-Schwarz), hence exactly representable in float64: every
multiplication and addition is exact, with or without fused multiply-adds,
whatever the blocking. The computed sum is then the exact dot product,
the same for every summation order, and in particular equal to
:func:`solvers.rowsum.row_dots`'s fixed-order result. The test uses the
*computed* squared norm: its relative error is at most ``D * 2**-53``,
far inside the factor 2 between :math:`2^{52}` and :math:`2^{53}`.

One value escapes the argument: the sign of an exact zero (the fixed order
returns ``-0.0`` only when every product is ``-0.0``; a BLAS accumulator
starting at ``+0.0`` does not). Entries that come out zero are therefore
recomputed in the fixed order, as are entries whose vectors carry no
certificate (float32 features of full precision, huge or tiny scales,
non-finite values).

Examples
--------
>>> import numpy as np
>>> from solvers.rowsum import row_dots
>>> x = np.random.default_rng(0).standard_normal((6, 3, 64)).astype(np.float16)
>>> g = exact_gram(x)
>>> x64 = x.astype(np.float64)
>>> bool(np.array_equal(g.gram, row_dots(x64[:, :, None], x64[:, None])))
True
>>> int(g.n_fallback)
0
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solvers.rowsum import row_dots

__all__ = ["ExactGram", "certify_rows", "exact_gram", "exact_dots", "certify_vectors", "granule", "dtype_granule", "as_float64",
           "upper_gram"]

#: Exactness bound on ``|x|^2 / g_x^2`` (a factor 2 below 2**53: room for the computed norm's rounding).
_BOUND_EXP = 52
#: Smallest granule accepted: the product of two granules stays a normal float64 (2**-1074 is the least).
_MIN_GRANULE_EXP = -537


def dtype_granule(dtype) -> float:
    """The granule every value of a float16/float32 ``dtype`` is a multiple of (its smallest subnormal); 0 otherwise."""
    dtype = np.dtype(dtype)
    if dtype in (np.dtype(np.float16), np.dtype(np.float32)):
        return float(np.finfo(dtype).smallest_subnormal)
    return 0.0


def granule(x) -> np.ndarray:
    """The largest power of two dividing every entry of each row (last axis) of ``x``.

    Exact: with ``|x| = m 2**e`` (:func:`numpy.frexp`, ``m`` in [0.5, 1)),
    ``m * 2**53`` is an integer whose lowest set bit gives the entry's
    largest power-of-two divisor. Zero entries divide by anything and are
    skipped; an all-zero row gets ``inf``, a row with a non-finite entry 0.

    >>> granule(np.array([[0.75, 2.0, 0.0], [3.0, 0.0, 0.0]])).tolist()
    [0.25, 1.0]
    """
    x = np.asarray(x, dtype=np.float64)
    out_shape = x.shape[:-1]
    if x.shape[-1] == 0:
        return np.full(out_shape, np.inf)
    finite = np.isfinite(x).all(axis=-1)
    xs = np.where(np.isfinite(x), np.abs(x), 0.0)
    m, e = np.frexp(xs)
    mant = (m * 2.0 ** 53).astype(np.int64)
    low = mant & -mant  # the lowest set bit, a power of two (0 for a zero entry)
    _, lb = np.frexp(low.astype(np.float64))
    lowest = np.where(xs != 0, e.astype(np.int64) + lb.astype(np.int64) - 1 - 53, np.iinfo(np.int64).max)
    lo = lowest.min(axis=-1)
    out = np.where(lo == np.iinfo(np.int64).max, np.inf, np.ldexp(1.0, np.clip(lo, -1100, 1023).astype(np.int32)))
    return np.where(finite, out, 0.0)


def certify_rows(sq, x, base):
    """The certified granule of each row of ``x`` [..., D] with computed squared norms ``sq`` (0: none).

    ``base`` is a granule known for every row (from the stored dtype; 0:
    none): rows it certifies are done without looking at their entries;
    the others get their exact :func:`granule`, which may certify them.
    """
    sq = np.asarray(sq, dtype=np.float64)
    g = np.zeros(sq.shape)
    if base > 0 and np.log2(base) >= _MIN_GRANULE_EXP:
        ok = sq <= np.ldexp(base * base, _BOUND_EXP)  # NaN compares False: no certificate
        g[ok] = base
    else:
        ok = np.zeros(sq.shape, dtype=bool)
    rest = ~ok & np.isfinite(sq)
    if rest.any():
        gr = granule(x[rest])
        good = (gr >= np.ldexp(1.0, _MIN_GRANULE_EXP)) & np.isfinite(gr) & (sq[rest] <= np.ldexp(1.0, _BOUND_EXP) * gr * gr)
        g[rest] = np.where(good, gr, 0.0)
    return g


def as_float64(x) -> np.ndarray:
    """``x`` as a C-contiguous float64 array (exact for float16/float32 values)."""
    return np.ascontiguousarray(x, dtype=np.float64)


def upper_gram(v: np.ndarray, *, block: int = 1 << 18) -> np.ndarray:
    """Gram ``v v^T`` [n, k, k] of float64 rows [n, k, D] in the fixed order, exactly symmetric.

    The ``k (k + 1) / 2`` products of the upper triangle of a block of
    candidates go into one reused buffer, then every entry is summed over D
    in :func:`solvers.rowsum.fold_sum`'s fixed order (the fold is written
    over the last axis here) and mirrored: the same numbers as
    ``row_dots(v[:, :, None], v[:, None])`` at half the products. The
    reference (and fallback) of :func:`exact_gram`.
    """
    v = np.asarray(v, dtype=np.float64)
    n, k1, D = v.shape
    iu, ju = np.triu_indices(k1)
    g = np.empty((n, k1, k1))
    if n == 0:
        return g
    if D == 0:
        g[...] = 0.0
        return g
    starts = np.concatenate([[0], np.cumsum(np.arange(k1, 0, -1))])
    step = max(1, block // (iu.size * D))
    buf = np.empty((min(step, n), iu.size, D))
    upper = np.empty((n, iu.size))
    for r in range(0, n, step):
        m = min(step, n - r)
        p, vb = buf[:m], v[r:r + m]
        for i in range(k1):  # row i of the upper triangle: pairs (i, i..k-1)
            np.multiply(vb[:, i:i + 1], vb[:, i:], out=p[:, starts[i]:starts[i + 1]])
        k = D
        while k > 1:
            h = (k + 1) // 2
            p[..., : k - h] += p[..., h:k]
            k = h
        upper[r:r + m] = p[..., 0]
    g[:, iu, ju] = upper
    g[:, ju, iu] = upper
    return g


@dataclass(frozen=True)
class ExactGram:
    """Result of :func:`exact_gram`.

    Attributes
    ----------
    gram : ndarray [n, k, k]
        ``x x^T`` of each item, equal bit for bit to the fixed-order sums
        (:func:`upper_gram`, :func:`solvers.rowsum.row_dots`).
    x : ndarray [n, k, D]
        The rows as float64 (for :func:`exact_dots`).
    granule : ndarray [n, k]
        The certified granule of each row (0: not certified).
    n_fallback : int
        Items whose Gram was recomputed in the fixed order.
    """

    gram: np.ndarray
    x: np.ndarray
    granule: np.ndarray
    n_fallback: int


def _exact_gram_iv(x):
    x = np.asarray(x)
    if x.ndim != 3:
        raise ValueError(f"`x` must be a 3-D array [n, k, D], found shape {x.shape}")
    if x.dtype.kind != "f":
        raise TypeError(f"`x` must hold floating-point values, found {x.dtype}")
    return x


def exact_gram(x, *, granule_hint: float | None = None) -> ExactGram:
    """Gram ``x x^T`` of each item's k rows, by batched BLAS, bitwise equal to the fixed-order sums.

    .. math::  G_{c,ij} = \\sum_d x_{c,i,d}\\, x_{c,j,d}

    Parameters
    ----------
    x : ndarray [n, k, D], float16, float32 or float64
        Converted to float64 (exactly).
    granule_hint : float, optional
        A granule of every row, e.g. :func:`dtype_granule` of the dtype the
        values were stored in (default: that of ``x``'s dtype; 0 for
        float64). Rows it does not certify get their exact :func:`granule`.

    The products are numpy's stacked ``matmul`` (one BLAS ``gemm`` per
    item; measured faster than ``torch.bmm`` here, see
    ``benchmarks/floor.py``). Items with an uncertified row, or a zero or
    non-finite entry, are recomputed with :func:`upper_gram` (the fixed
    order): the result does not depend on the batch, the BLAS or the threads.
    """
    x = _exact_gram_iv(x)
    base = dtype_granule(x.dtype) if granule_hint is None else float(granule_hint)
    x64 = as_float64(x)
    n, k, D = x64.shape
    if n == 0 or D == 0:
        return ExactGram(upper_gram(x64), x64, np.zeros((n, k)), 0)
    g = np.matmul(x64, x64.transpose(0, 2, 1))
    g_cert = certify_rows(np.diagonal(g, axis1=1, axis2=2), x64, base)
    bad = ~(g_cert > 0).all(axis=1) | (g == 0).any(axis=(1, 2)) | ~np.isfinite(g).all(axis=(1, 2))
    if bad.any():
        g[bad] = upper_gram(x64[bad])
    return ExactGram(g, x64, g_cert, int(bad.sum()))


def exact_dots(x, t, *, x_granule, t_granule, block: int = 1 << 14) -> np.ndarray:
    """Dots ``[n, k, m]`` of rows ``x`` [n, k, D] with vectors ``t`` [m, D], bitwise equal to the fixed-order sums.

    .. math::  E_{c,i,q} = \\sum_d x_{c,i,d}\\, t_{q,d}

    ``x_granule`` [n, k] and ``t_granule`` [m] are certified granules (from
    :func:`exact_gram` and :func:`certify_vectors`; 0: none). Entries with
    an uncertified factor, and exact zeros, are recomputed with
    :func:`solvers.rowsum.row_dots`, ``block`` entries at a time.
    """
    x = np.asarray(x, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    n, k, D = x.shape
    m = t.shape[0]
    if n == 0 or m == 0 or D == 0:
        return np.zeros((n, k, m))
    e = (x.reshape(n * k, D) @ t.T).reshape(n, k, m)
    ok = (np.asarray(x_granule)[:, :, None] > 0) & (np.asarray(t_granule)[None, None, :] > 0) & (e != 0)
    if not ok.all():
        c, i, q = np.nonzero(~ok)
        for r in range(0, c.size, block):
            s = slice(r, r + block)
            e[c[s], i[s], q[s]] = row_dots(x[c[s], i[s]], t[q[s]])
    return e


def certify_vectors(t) -> tuple[np.ndarray, np.ndarray]:
    """``(t as float64, certified granule of each row)`` for vectors ``t`` [m, D] (see :func:`exact_dots`)."""
    t = np.asarray(t)
    base = dtype_granule(t.dtype)
    t64 = as_float64(t)
    return t64, certify_rows(row_dots(t64, t64), t64, base)
