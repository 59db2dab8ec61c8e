"""Row-deterministic sums and dot products: each row's value depends only on that row.

A batched matrix product (BLAS ``gemm``/``gemv``, ``torch.bmm``, ``@``) may
sum a row's products in an order that depends on where the row sits in the
batch (register blocking, edge tiles, threads), so two bitwise-identical rows
can come out one ulp apart. The oracle compares scores with the index
tie-break, never with a tolerance, so equal inputs must give equal numbers.
Here the sum over the last axis runs in one fixed order, a balanced binary
tree over positions, written as whole-array element-wise additions: every
element of such an addition is one correctly rounded IEEE operation, so the
result of each row is a fixed function of that row's values and of the
length of the axis alone.

(Products of float16 or float32 values are exact in float64, so for stored
features the tree's additions are the only rounding.)

Examples
--------
>>> import numpy as np
>>> x = np.array([[1e16, 1.0, -1e16, 1.0], [1e16, -1e16, 1.0, 1.0]])
>>> tree_sum(x).tolist()        # (x0 + x2) + (x1 + x3): the order is fixed, not the values'
[2.0, 0.0]
"""

from __future__ import annotations

import numpy as np

__all__ = ["fold_sum", "tree_sum", "row_dots"]


def fold_sum(p: np.ndarray) -> np.ndarray:
    """Sum ``p`` over its *first* axis in place, in the fixed tree order; returns ``p[0]``.

    With ``n`` the length of the axis and ``h = ceil(n / 2)``, one fold adds
    the second half onto the first (``p[:n - h] += p[h:n]``) and keeps
    ``p[:h]``, until one position is left: the order depends on ``n`` only.
    Summing over the leading axis makes every fold one contiguous
    element-wise addition over all the rows at once. ``p`` (float64, at
    least 1-D, ``n >= 1``) is overwritten.
    """
    n = p.shape[0]
    while n > 1:
        h = (n + 1) // 2
        p[: n - h] += p[h:n]
        n = h
    return p[0]


def tree_sum(x) -> np.ndarray:
    """Sum over the last axis in :func:`fold_sum`'s fixed order.

    Parameters
    ----------
    x : array_like, shape (..., n)
        Values (converted to float64).

    Returns
    -------
    ndarray, shape (...)
        0 where ``n == 0``.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1] == 0:
        return np.zeros(x.shape[:-1])
    return fold_sum(np.array(np.moveaxis(x, -1, 0), order="C", copy=True)).copy()


def row_dots(x, y, *, block: int = 1 << 19) -> np.ndarray:
    """``sum(x * y, axis=-1)`` in :func:`fold_sum`'s fixed order, in blocks.

    ``x`` and ``y`` broadcast against each other; the leading axis is cut
    into blocks of at most ``block`` products, each block is laid out with
    the summed axis first and folded (:func:`fold_sum`). The value of a row
    depends on its own ``x`` and ``y`` only.

    Parameters
    ----------
    x, y : array_like, shape (..., n)
    block : int, default 2**19
        Products per block (a cache-sized buffer of ``8 * block`` bytes).

    Returns
    -------
    ndarray, shape broadcast(x, y).shape[:-1]

    Examples
    --------
    >>> import numpy as np
    >>> v = np.arange(6.0).reshape(2, 3)
    >>> row_dots(v, v).tolist()
    [5.0, 50.0]
    """
    x = np.asarray(x)
    y = np.asarray(y)
    shape = np.broadcast_shapes(x.shape, y.shape)
    if len(shape) == 1:
        return tree_sum(np.multiply(x, y, dtype=np.float64))
    x = np.broadcast_to(x, shape)
    y = np.broadcast_to(y, shape)
    n = shape[-1]
    out = np.zeros(shape[:-1])
    if n == 0 or out.size == 0:
        return out
    step = max(1, block // int(np.prod(shape[1:], dtype=np.int64)))
    buf = np.empty((min(step, shape[0]),) + shape[1:])  # reused: no fresh pages per block
    for r in range(0, shape[0], step):
        m = min(step, shape[0] - r)
        p = buf[:m]
        np.multiply(x[r:r + m], y[r:r + m], out=p, dtype=np.float64)
        k = n
        while k > 1:  # fold_sum over the last axis
            h = (k + 1) // 2
            p[..., : k - h] += p[..., h:k]
            k = h
        out[r:r + m] = p[..., 0]
    return out
