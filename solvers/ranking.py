"""Stable per-sample ranking by descending score: the sort behind every ranking metric.

For rows grouped by sample (sample ``s`` owns rows ``offsets[s]:offsets[s + 1]``)
:func:`descending_order` returns the row indices sorted by (sample, -score),
ties in index order: ``np.lexsort((-scores, seg))``, a stable sort. From the
``"ranking"`` threshold of :data:`solvers._jit.COMPILED_MIN_SIZE` on, each
sample's rows are sorted in compiled code instead
(:mod:`solvers.ranking_compiled`), on integer keys whose order is the scores'
(no float comparison rule involved): the same permutation
(``tests/test_rank_compiled.py``).

Examples
--------
>>> import numpy as np
>>> scores = np.array([0.2, 0.9, 0.2, 0.5, -0.0, 0.0])
>>> descending_order(scores, np.array([0, 3, 6])).tolist()
[1, 0, 2, 3, 4, 5]
"""

from __future__ import annotations

import numpy as np

from solvers._jit import use_compiled

__all__ = ["descending_order"]


def descending_order(scores: np.ndarray, offsets: np.ndarray, seg: np.ndarray | None = None, *,
                     compiled: bool | None = None) -> np.ndarray:
    """Rows sorted by (sample, -score), ties in index order (``np.lexsort((-scores, seg))``).

    Parameters
    ----------
    scores : ndarray of float64, shape (n,)
        Finite scores (not checked here: the metrics check them).
    offsets : ndarray of int64, shape (S + 1,)
        Sample ``s`` owns rows ``offsets[s]:offsets[s + 1]`` (from 0 to ``n``,
        non-decreasing).
    seg : ndarray of int, shape (n,), optional
        The sample of each row (``np.repeat(np.arange(S), np.diff(offsets))``,
        computed when not given).
    compiled : bool or None, default None
        True: :func:`solvers.ranking_compiled.segment_order`; False:
        ``np.lexsort``; None: by the number of rows (``"ranking"`` in
        :data:`solvers._jit.COMPILED_MIN_SIZE`: from 16,384 rows in a process
        that has numba loaded, from 2**18 in one that has not). The same
        permutation either way.

    Returns
    -------
    ndarray of int64, shape (n,)
    """
    if not use_compiled(compiled, "ranking", scores.size):
        if seg is None:
            seg = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))
        return np.lexsort((-scores, seg))  # a stable sort: ties keep the index order
    from solvers.ranking_compiled import segment_order  # numba: imported when the compiled sort first runs

    # -score as an int64 of the same order: -0.0 becomes +0.0 (equal scores tie), then the IEEE
    # bit pattern with the magnitude bits of negatives flipped is monotone in the value
    bits = (-scores + 0.0).view(np.int64)
    return segment_order(bits ^ ((bits >> 63) & np.int64(0x7FFFFFFFFFFFFFFF)), offsets)
