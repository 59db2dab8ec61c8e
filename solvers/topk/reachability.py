"""Which top lists a box of score intervals can produce: the reachability theorem.

Candidate ``i`` can take any score :math:`t_i \\in [l_i, h_i]`; a score
vector ranks by the key :math:`(-t_i, i)` (descending score, ties by index).
With every unlisted item put at position ``m`` and a pair (earlier ``x``,
later ``y``) called *tight* when :math:`h_x = l_y`:

**Theorem.** A top list ``a`` is reachable iff for every earlier
``x = a_p`` and later ``y``: :math:`h_x > l_y`, or :math:`h_x = l_y` and the
indices increase along the list from ``x`` to ``y`` (to the end of the list,
then ``y``, when ``y`` is unlisted).

``y`` *dominates* ``x`` (:func:`_dominance`) iff :math:`l_y > h_x`, or
:math:`l_y = h_x` and :math:`y < x`: a strict partial order, necessary in
every case and, without ties, sufficient. With ties it is not: for
``[l, h] = [0, 1], [1, 2], [0.5, 1.5]`` the list ``(0, 2)`` passes every
pairwise test, but item 2 between items 0 and 1 must score exactly 1 and
the tie-break ranks it after item 1. :func:`_chain` checks the exact
condition and returns the step structure that
:func:`solvers.topk.separation_targets` builds its scores on.

The proof (necessity, and sufficiency by an explicit construction) is in
``docs/theory/exact-oracle.md``.
"""

from __future__ import annotations

import numpy as np

__all__ = []


def _dominance(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``D[y, x]``: ``y`` dominates ``x`` (must rank above it in every ranking)."""
    out = lo[:, None] > hi[None, :]
    eq = lo[:, None] == hi[None, :]
    if eq.any():  # ties (rare): the earlier index dominates
        out |= np.triu(eq, 1)
    return out



def _chain(lo: np.ndarray, hi: np.ndarray, a: np.ndarray):
    """The step structure of the top list ``a`` (the theorem of the notes).

    Returns ``(un, hl, hu, forced, fu, error)``: the unlisted items,
    ``hl[p, q] = hi[a_p] - lo[a_q]``, ``hu[p, j] = hi[a_p] - lo[un_j]``,
    ``forced[r]`` (step ``r -> r+1`` lies inside a tight pair), ``fu[j]``
    (unlisted ``un_j``'s step below ``a_{m-1}`` does), and ``error``: None
    when ``a`` is reachable, else why not (one line).
    """
    n, m = lo.size, a.size
    listed = np.zeros(n, dtype=bool)
    listed[a] = True
    un = np.flatnonzero(~listed)
    forced = np.zeros(m - 1, dtype=bool)
    hl = hi[a][:, None] - lo[a][None, :]
    hu = hi[a][:, None] - lo[un][None, :]
    fu = np.zeros(un.size, dtype=bool)
    upper = np.triu(np.ones((m, m), dtype=bool), 1)
    bad = np.argwhere(upper & (hl < 0))
    if bad.size:
        p, q = bad[0]
        return un, hl, hu, forced, fu, (f"item {a[q]} (lo={lo[a[q]]}) cannot rank below item {a[p]} "
                                        f"(hi={hi[a[p]]})")
    if un.size and np.any(hu < 0):
        p, j = np.argwhere(hu < 0)[0]
        return un, hl, hu, forced, fu, (f"unlisted item {un[j]} (lo={lo[un[j]]}) cannot rank below item "
                                        f"{a[p]} (hi={hi[a[p]]})")
    for p, q in np.argwhere(upper & (hl == 0)):
        forced[p:q] = True
    tight_u = hu == 0
    if np.any(tight_u):
        fu = np.any(tight_u, axis=0)
        forced[np.argmax(np.any(tight_u, axis=1)):] = True
    drop = np.flatnonzero(forced & (a[:-1] > a[1:]))
    if drop.size:
        r = drop[0]
        return un, hl, hu, forced, fu, (f"items {a[r]} and {a[r + 1]} are forced to tie (a tight pair spans "
                                        f"them), so index order puts {a[r + 1]} first")
    late = np.flatnonzero(fu & (un < a[-1]))
    if late.size:
        j = un[late[0]]
        return un, hl, hu, forced, fu, (f"unlisted item {j} is forced to tie with item {a[-1]}, so index "
                                        f"order puts {j} first")
    return un, hl, hu, forced, fu, None
