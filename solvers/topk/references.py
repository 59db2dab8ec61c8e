"""Reference solvers of the top-k problem, for the tests (never on the hot path).

:func:`milp_top_k` states the problem as a MILP for ``scipy.optimize.milp``
(HiGHS), with score variables and big-M ordering constraints for the ties;
:func:`brute_force_top_k` tries every permutation of ``n <= 8`` items
against the reachability theorem's condition. Like
:mod:`solvers.convex_checks`, this module is imported by tests only.
"""

from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np

from solvers._validate import check_int, score_box
from solvers.dcg import dcg, discounts
from solvers.topk.reachability import _dominance
from solvers.topk.results import TopKResult

__all__ = ["BRUTE_FORCE_MAX_N", "brute_force_top_k", "milp_top_k"]


#: Largest ``n`` :func:`brute_force_top_k` accepts (8! = 40320 permutations).
BRUTE_FORCE_MAX_N = 8


def _milp_top_k_iv(lo, hi, gain, k):
    lo, hi, gain = score_box(lo, hi, gain)
    k = check_int(k, "k", low=1)
    return lo, hi, gain, k


def milp_top_k(lo, hi, gain, *, k: int = 10) -> TopKResult:
    """Reference: the top-k problem as a MILP solved by HiGHS.

    Binaries :math:`x_{ip} = 1` iff item ``i`` is at position ``p < m``:

    .. math::

        \\max \\sum_{i,p} g_i d_p x_{ip} \\quad \\text{s.t.}\\quad
        \\sum_i x_{ip} = 1,\\quad \\sum_p x_{ip} \\le 1,\\quad
        x_{ip} \\le \\sum_{p' < p} x_{yp'} \\ \\ \\forall\\, y \\text{ dominating } i .

    Exact when no item's upper end equals another's lower end. Otherwise the
    items whose interval contains such a tie value get score variables
    :math:`t_i \\in [l_i, h_i]` and, for each ordered pair, a binary
    :math:`z_{ij} \\ge x_{ip} - \\sum_{p' < p} x_{jp'}` (``i`` listed above
    ``j``) with :math:`t_i - t_j \\ge \\eta [i > j] - M (1 - z_{ij})`, where
    :math:`\\eta` is half the smallest positive gap :math:`h_x - l_y` over ``n`` (so
    "strictly above" and ":math:`\\ge \\eta` above" coincide) and
    :math:`M = \\max h - \\min l + \\eta`. This needs :math:`\\eta` well above HiGHS's
    feasibility tolerance (1e-7): use it on well-spaced (e.g. integer)
    endpoints.

    Returns
    -------
    TopKResult
        ``status`` ``"optimal"`` or HiGHS's message; ``value`` recomputed from
        the list; ``n_nodes`` 1.
    """
    from scipy.optimize import Bounds, LinearConstraint, milp  # start-up: scipy only for the MILP reference
    from scipy.sparse import coo_array  # (scipy, as above)

    lo, hi, gain, k = _milp_top_k_iv(lo, hi, gain, k)
    n = lo.size
    m = min(k, n)
    if m == 0:
        return TopKResult(status="optimal", value=0.0, order=np.zeros(0, dtype=np.int64), n_nodes=1)
    d = discounts(m)
    nx = n * m

    def xv(i, p):
        return i * m + p

    # tie-relevant items: intervals containing a value hi_x == lo_y (x != y)
    eq = hi[:, None] == lo[None, :]
    np.fill_diagonal(eq, False)
    tie_vals = np.unique(hi[np.any(eq, axis=1)])
    tied = np.flatnonzero(np.any((lo[:, None] <= tie_vals[None, :]) & (tie_vals[None, :] <= hi[:, None]), axis=1))
    nt = tied.size
    pairs = [(a, b) for a in range(nt) for b in range(nt) if a != b]
    n_var = nx + nt + len(pairs)
    rows, cols, vals, lb, ub = [], [], [], [], []

    def add(entries, low, high):
        r = len(lb)
        for c, v in entries:
            rows.append(r)
            cols.append(c)
            vals.append(v)
        lb.append(low)
        ub.append(high)

    for p in range(m):
        add([(xv(i, p), 1.0) for i in range(n)], 1.0, 1.0)
    for i in range(n):
        add([(xv(i, p), 1.0) for p in range(m)], -np.inf, 1.0)
    dom = _dominance(lo, hi)
    for y, i in zip(*np.nonzero(dom)):
        for p in range(m):
            add([(xv(i, p), 1.0)] + [(xv(y, q), -1.0) for q in range(p)], -np.inf, 0.0)
    if nt:
        diffs = hi[:, None] - lo[None, :]
        gap = np.min(np.abs(diffs[diffs != 0])) if np.any(diffs != 0) else 1.0
        eta = gap / (2.0 * n)
        big_m = float(hi.max() - lo.min()) + eta
        for c, (a, b) in enumerate(pairs):
            i, j = tied[a], tied[b]
            zc = nx + nt + c
            for p in range(m):
                add([(xv(i, p), 1.0), (zc, -1.0)] + [(xv(j, q), -1.0) for q in range(p)], -np.inf, 0.0)
            add([(nx + a, 1.0), (nx + b, -1.0), (zc, -big_m)], eta * float(i > j) - big_m, np.inf)
    c_obj = np.zeros(n_var)
    c_obj[:nx] = -(gain[:, None] * d[None, :]).ravel()
    integrality = np.ones(n_var)
    integrality[nx:nx + nt] = 0
    var_lo = np.zeros(n_var)
    var_hi = np.ones(n_var)
    var_lo[nx:nx + nt] = lo[tied]
    var_hi[nx:nx + nt] = hi[tied]
    a_mat = coo_array((vals, (rows, cols)), shape=(len(lb), n_var)).tocsr()
    res = milp(c_obj, integrality=integrality, bounds=Bounds(var_lo, var_hi),
               constraints=LinearConstraint(a_mat, lb, ub), options={"mip_rel_gap": 0.0})
    if res.x is None:
        raise RuntimeError(f"HiGHS returned no solution: {res.message}")
    x = res.x[:nx].reshape(n, m)
    order = np.argmax(x, axis=0).astype(np.int64)
    status = "optimal" if res.status == 0 else str(res.message)
    return TopKResult(status=status, value=dcg(gain, order), order=order, n_nodes=1)


@lru_cache(maxsize=BRUTE_FORCE_MAX_N + 1)
def _permutations(n: int) -> np.ndarray:
    return np.array(list(itertools.permutations(range(n))), dtype=np.int64).reshape(-1, n)


def _reachable_permutations(lo: np.ndarray, hi: np.ndarray, perms: np.ndarray) -> np.ndarray:
    """Which full rankings (rows of ``perms``) some score vector realises.

    The theorem's condition for every pair of positions ``p < q``:
    ``hi[a_p] > lo[a_q]``, or equality with increasing indices from p to q.
    """
    n = perms.shape[1]
    lo_p, hi_p = lo[perms], hi[perms]
    down = perms[:, :-1] > perms[:, 1:]  # step r -> r+1 goes to a smaller index
    n_down = np.zeros((perms.shape[0], n), dtype=np.int64)
    np.cumsum(down, axis=1, out=n_down[:, 1:])
    ok = np.ones(perms.shape[0], dtype=bool)
    for p in range(n):
        for q in range(p + 1, n):
            increasing = n_down[:, q] == n_down[:, p]
            ok &= (hi_p[:, p] > lo_p[:, q]) | ((hi_p[:, p] == lo_p[:, q]) & increasing)
    return ok


def _brute_force_top_k_iv(lo, hi, gain, k):
    lo, hi, gain = score_box(lo, hi, gain)
    k = check_int(k, "k", low=1)
    if lo.size > BRUTE_FORCE_MAX_N:
        raise ValueError(f"`lo` must have at most {BRUTE_FORCE_MAX_N} items for brute force; found {lo.size}")
    return lo, hi, gain, k


def brute_force_top_k(lo, hi, gain, *, k: int = 10) -> TopKResult:
    """Reference for ``n <= 8``: every permutation of all ``n`` items.

    A permutation is kept when some score vector realises it as the full
    ranking, tested directly with the theorem's pairwise condition over all
    position pairs ``p < q`` (``hi > lo``, or equality with increasing
    indices in between); the best DCG@k of the kept permutations' first
    ``min(k, n)`` entries is returned (the first maximiser in
    lexicographic order).
    """
    lo, hi, gain, k = _brute_force_top_k_iv(lo, hi, gain, k)
    n = lo.size
    m = min(k, n)
    if m == 0:
        return TopKResult(status="optimal", value=0.0, order=np.zeros(0, dtype=np.int64), n_nodes=1)
    perms = _permutations(n)
    ok = _reachable_permutations(lo, hi, perms)
    values = gain[perms[:, :m]] @ discounts(m)
    values[~ok] = -np.inf
    best = int(np.argmax(values))
    order = perms[best, :m].copy()
    return TopKResult(status="optimal", value=dcg(gain, order), order=order, n_nodes=int(perms.shape[0]))
