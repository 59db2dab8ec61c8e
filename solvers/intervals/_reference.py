"""The numpy reference of :mod:`solvers.intervals`: batched Lawson-Hanson NNLS and the interval kernels.

Whole blocks of rows at a time, one element-wise operation after another,
every sum in the fixed orders of :mod:`solvers.intervals._rows`: the readable
reference that :mod:`solvers.intervals._compiled` repeats row by row, bit for
bit (``tests/test_intervals_compiled.py``). The entry points
(:func:`hull_intervals_of`, :func:`segment_intervals_of`,
:func:`segment_raw_only`, :func:`_nnls_core`) take validated, broadcast
float64 / bool arrays; the checks and the choice of path are
:mod:`solvers.intervals._api`'s.
"""

from __future__ import annotations

import contextlib

import numpy as np

from solvers.intervals._result import (
    _DEP_TOL,
    _STATUS_DTYPE,
    STATUS_MAX_ITER,
    STATUS_OPTIMAL,
    IntervalResult,
    NNLSResult,
)
from solvers.intervals._rows import _BLOCK, _dot, _matvec, _quad, _rowsum, _score

__all__ = ["hull_intervals_of", "segment_intervals_of", "segment_origin_dist2", "segment_raw_only", "reference_sums"]


@contextlib.contextmanager
def reference_sums(matvec=None, rowsum=None):
    """The numpy reference with other row sums while the block runs: ``matvec(G, x)`` and ``rowsum(x)``.

    ``matvec`` [n, m, m] x [n, m] -> [n, m] and ``rowsum`` [n, m] -> [n]
    replace the fixed-order sums (:mod:`solvers.intervals._rows`) the
    reference's NNLS uses (None: keep that one). For comparing the intervals
    with another summation order (``benchmarks/intervals_speed.py``: numpy's
    einsum and pairwise sums, the arithmetic before the fixed order); the
    compiled path is not affected. Not thread-safe: it swaps module globals.
    """
    global _matvec, _rowsum
    saved = _matvec, _rowsum
    _matvec, _rowsum = matvec or _matvec, rowsum or _rowsum
    try:
        yield
    finally:
        _matvec, _rowsum = saved

def _passive_solve(G: np.ndarray, idx: np.ndarray, b: np.ndarray, P: np.ndarray):
    """Solve ``G[i][P, P] s[P] = b[P]``, ``s[~P] = 0`` for the rows ``i = idx``.

    The passive columns of each row are gathered to the front (``p`` = the
    largest passive-set size in the batch); the remaining slots are filled
    with identity rows and columns (zero right-hand side). The symmetric
    systems are factored as ``L D L^T`` by Gaussian elimination vectorised
    over the batch (batch axis last, so every step is a contiguous vector
    operation), without pivoting since the matrices are positive
    semi-definite. The pivot ``D_k`` is the squared distance of column ``k``
    from the span of the earlier passive columns; a pivot below
    ``_DEP_TOL * G_kk`` marks column ``k`` as (numerically) dependent and its
    coefficient is fixed at 0, i.e. the row is solved on an independent subset
    of its passive columns with the same span. Since ``b = V^T t`` lies in the
    range of ``G`` this is an exact least-squares solution on the span (a
    basic one rather than the minimum-norm one), so duplicate features and
    ``D < K + 1`` need no other fallback. (After a nearly singular leading
    block the pivot of a dependent column may be rounding noise above the
    threshold; the computed ``s`` is then still a least-squares solution, with
    a noise-determined split between the dependent columns.)

    Returns ``(s, dependent)``: the solutions ``[m, n]`` and the mask of
    passive columns found dependent (their ``s`` is 0).
    """
    m, n = b.shape
    p = int(P.sum(axis=1).max()) if m else 0
    s_full = np.zeros((m, n))
    dep_full = np.zeros((m, n), dtype=bool)
    if p == 0:
        return s_full, dep_full
    order = np.argsort(~P, axis=1, kind="stable")[:, :p]  # passive columns first
    Ps = np.take_along_axis(P, order, axis=1)
    Gs = G[idx[:, None, None], order[:, :, None], order[:, None, :]]
    di = np.arange(p)
    scale = np.where(Ps, Gs[:, di, di], 1.0)
    A = np.where(Ps[:, :, None] & Ps[:, None, :], Gs, 0.0)
    A[:, di, di] = scale
    A = np.ascontiguousarray(A.transpose(1, 2, 0))  # (p, p, m)
    scale = np.ascontiguousarray(scale.T)
    r = np.ascontiguousarray(np.where(Ps, np.take_along_axis(b, order, axis=1), 0.0).T)
    dep = np.empty((p, m), dtype=bool)
    d = np.empty((p, m))
    for k in range(p):
        piv = A[k, k]
        good = piv > _DEP_TOL * scale[k]
        dep[k] = ~good
        d[k] = np.where(good, piv, np.inf)
        if k + 1 < p:
            f = A[k + 1 :, k] * np.where(good, 1.0 / np.where(good, piv, 1.0), 0.0)
            A[k + 1 :, k] = f  # the multipliers: column k of L
            A[k + 1 :, k + 1 :] -= f[:, None] * A[k, k + 1 :][None]
            r[k + 1 :] -= f * r[k]
    z = r / d
    s = np.zeros((p, m))
    for k in range(p - 1, -1, -1):
        acc = np.zeros(m)  # from +0, left to right: the padded slots add exact zeros
        for j in range(k + 1, p):
            acc = acc + A[j, k] * s[j]
        s[k] = np.where(dep[k], 0.0, z[k] - acc)
    np.put_along_axis(s_full, order, np.where(Ps, s.T, 0.0), axis=1)
    np.put_along_axis(dep_full, order, Ps & dep.T, axis=1)
    return s_full, dep_full


def _nnls_core(G, b, allowed, max_iter: int, tol: float) -> NNLSResult:
    """Batched Lawson-Hanson NNLS on validated, broadcast arrays."""
    N, n = b.shape
    lam = np.zeros((N, n))
    P = np.zeros((N, n), dtype=bool)
    blocked = np.zeros((N, n), dtype=bool)
    outer = np.ones(N, dtype=bool)  # lam is the LS solution on P: look for a column to add
    active = np.ones(N, dtype=bool)
    status = np.full(N, STATUS_MAX_ITER, dtype=_STATUS_DTYPE)
    n_iter = np.zeros(N, dtype=np.int64)
    # |w| rounding scale: |b| + |G| * sum(lam)
    b_scale = np.abs(b).max(axis=1)
    g_scale = np.abs(np.diagonal(G, axis1=1, axis2=2)).max(axis=1)
    # G @ lam is computed on a working set W of rows (a superset of the
    # active ones, rows W of G held contiguously in Gw) and compacted only
    # when fewer than half of W are still active: no copy of the active rows
    # of G in every iteration. `_matvec` is row-wise, so the numbers do not
    # change. (All sums here run in the fixed orders of `_matvec`, `_rowsum`
    # and `_dot`, which `solvers.intervals._compiled` repeats bit for bit.)
    W, Gw = np.arange(N), G
    for it in range(max_iter + 1):  # the last pass only checks the KKT conditions
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        if 2 * idx.size < W.size:
            keep = active[W]
            W, Gw = W[keep], Gw[keep]
        bi, li, Pi = b[idx], lam[idx], P[idx]
        rows = np.arange(idx.size)
        if W.size == idx.size:
            w = bi - _matvec(Gw, li)
        else:
            w = bi - _matvec(Gw, lam[W])[np.searchsorted(W, idx)]
        thr = tol * (b_scale[idx] + g_scale[idx] * _rowsum(li))
        cand = allowed[idx] & ~Pi & ~blocked[idx]
        wc = np.where(cand, w, -np.inf)
        j = np.argmax(wc, axis=1)
        oi = outer[idx]
        done = oi & ~(wc[rows, j] > thr)
        add = oi & ~done
        Pi[add, j[add]] = True
        status[idx[done]] = STATUS_OPTIMAL
        active[idx[done]] = False
        work = ~done
        if not work.any() or it == max_iter:
            break
        n_iter[idx[work]] += 1
        wi = idx[work]
        Pw, lw, addw, jw = Pi[work], li[work], add[work], j[work]
        s, dep = _passive_solve(G, wi, bi[work], Pw)
        viol = Pw & (s <= 0)
        ok = ~viol.any(axis=1)
        # accepted rows: lam = s, look for the next column
        new_l = np.where(Pw, s, 0.0)
        new_P = Pw.copy()
        new_outer = ok.copy()
        # rejected rows: step from lam towards s until the first coordinate hits 0
        nok = ~ok
        if nok.any():
            lv, sv, vv = lw[nok], s[nok], viol[nok]
            denom = lv - sv
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(vv & (denom > 0), lv / denom, np.where(vv, 0.0, np.inf))
            alpha = np.minimum(ratio.min(axis=1), 1.0)
            stepped = lv + alpha[:, None] * (sv - lv)
            hit = (vv & (ratio <= alpha[:, None])) | (stepped <= 0)
            Pv = Pw[nok] & ~hit
            stepped = np.where(Pv, stepped, 0.0)
            new_l[nok] = stepped
            new_P[nok] = Pv
            # a freshly added column rejected with no progress (alpha == 0) is
            # numerically dependent or its w was rounding noise: block it; lam is
            # unchanged and still the LS solution of the old passive set
            # a freshly added column rejected at once (alpha == 0: lam is
            # unchanged and still the LS solution of the old passive set)
            stall = addw[nok] & (alpha == 0)
            new_outer[np.flatnonzero(nok)[stall]] = True
        # Blocking keeps a column out of the passive set while it cannot help:
        # a fresh column rejected at once (its w > 0 was rounding noise) and a
        # dependent column that left the set (its direction is still spanned).
        # A row unblocks when its span may have changed: an accepted addition
        # or the removal of an independent, not freshly added column.
        fresh = np.zeros_like(Pw)
        fresh[np.flatnonzero(addw), jw[addw]] = True
        removed = Pw & ~new_P
        unblock = (ok & addw) | (removed & ~dep & ~fresh).any(axis=1)
        if unblock.any():
            blocked[wi[unblock]] = False
        newly = removed & (dep | fresh)
        if newly.any():
            blocked[wi] |= newly
        lam[wi] = new_l
        P[wi] = new_P
        outer[wi] = new_outer
    value = _quad(G, lam) - 2.0 * _dot(b, lam) + 1.0
    return NNLSResult(status=status, value=value, solution=lam, n_iter=n_iter)


#: Rows per NNLS batch in :func:`_nnls_blocked`: the working arrays of a
#: batch stay in cache, and a batch's rows leave it as they finish.
_NNLS_BLOCK = 16384


def _nnls_blocked(G, b, allowed, max_iter: int, tol: float) -> NNLSResult:
    """:func:`_nnls_core` on consecutive batches of ``_NNLS_BLOCK`` rows.

    A row's solve depends on that row alone (the passive-set solves and
    products are row-wise: ``tests/test_solve_speed.py`` checks batch =
    alone), so the result is that of one batch, bit for bit.
    """
    N = b.shape[0]
    if N <= _NNLS_BLOCK:
        return _nnls_core(G, b, allowed, max_iter, tol)
    parts = [_nnls_core(G[s:s + _NNLS_BLOCK], b[s:s + _NNLS_BLOCK], allowed[s:s + _NNLS_BLOCK], max_iter, tol)
             for s in range(0, N, _NNLS_BLOCK)]
    return NNLSResult(status=np.concatenate([p.status for p in parts]),
                      value=np.concatenate([p.value for p in parts]),
                      solution=np.concatenate([p.solution for p in parts]),
                      n_iter=np.concatenate([p.n_iter for p in parts]))


def _one_hot(idx: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((idx.size, n))
    out[np.arange(idx.size), idx] = 1.0
    return out


def _cone_extreme(G, a, allowed, vertex_best, vertex_lam, sign: float, max_iter: int):
    """Best point of ``sign * cos`` over the simplex for rows whose best vertex is > 0."""
    lam = vertex_lam.copy()
    status = np.full(a.shape[0], STATUS_OPTIMAL, dtype=_STATUS_DTYPE)
    need = np.flatnonzero(sign * vertex_best > 0)
    if need.size:
        Gn = G if need.size == G.shape[0] else G[need]  # every row: no copy (the kernels are row-wise)
        res = _nnls_blocked(Gn, sign * a[need], allowed[need], max_iter, 1e-12)
        sol = res.solution
        total = _rowsum(sol)
        ok = total > 0
        cand = np.where(ok[:, None], sol / np.where(ok, total, 1.0)[:, None], vertex_lam[need])
        better = sign * _score(Gn, a[need], cand) >= sign * vertex_best[need]
        del Gn
        lam[need] = np.where(better[:, None], cand, vertex_lam[need])
        status[need] = res.status
    return lam, status


def _hull_certificate(G, allowed):
    """A lower bound of the distance from the origin to each row's allowed-feature hull (from ``G`` alone).

    ``max`` of the certificates ``min_i G[k, i] / ||f_k||`` (direction
    ``f_k``) and ``min_k (sum_i G[k, i]) / ||u||`` (direction ``u`` = the sum
    of the allowed features), over allowed indices.
    """
    diag = np.diagonal(G, axis1=1, axis2=2)
    both = allowed[:, :, None] & allowed[:, None, :]
    # certificate 1: direction f_k; dist >= min_i G[k, i] / ||f_k||
    row_min = np.where(allowed[:, None, :], G, np.inf).min(axis=2) / np.sqrt(diag)
    cert = np.where(allowed, row_min, -np.inf).max(axis=1)
    # certificate 2: direction u = sum of the allowed features
    row_sum = _rowsum(np.where(both, G, 0.0))
    total = _rowsum(np.where(allowed, row_sum, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        cert2 = np.where(allowed, row_sum, np.inf).min(axis=1) / np.sqrt(total)
    return np.fmax(cert, np.where(total > 0, cert2, -np.inf))


def _hull_degenerate(G, allowed, tol: float, max_iter: int):
    """Rows whose allowed-feature hull is within ``tol`` of the origin."""
    N, n = allowed.shape
    cert = np.empty(N)
    for s in range(0, N, _BLOCK):  # block by block: the temporaries stay in cache
        e = min(s + _BLOCK, N)
        cert[s:e] = _hull_certificate(G[s:e], allowed[s:e])
    degenerate = np.zeros(N, dtype=bool)
    status = np.full(N, STATUS_OPTIMAL, dtype=_STATUS_DTYPE)
    unsure = np.flatnonzero(~(cert > tol))
    if unsure.size:
        # min ||V lam||^2 + (1 - sum lam)^2 over lam >= 0: its minimiser is a
        # positive multiple of the minimum-norm point of the hull
        Gu = G[unsure] + 1.0
        res = _nnls_blocked(Gu, np.ones((unsure.size, n)), allowed[unsure], max_iter, 1e-12)
        lam = res.solution
        s = _rowsum(lam)
        quad = _quad(G[unsure], lam)
        dist = np.sqrt(np.clip(quad, 0.0, None)) / s
        degenerate[unsure] = dist <= tol
        status[unsure] = res.status
    return degenerate, status


def hull_intervals_of(G, a, allowed, tol: float, max_iter: int) -> IntervalResult:
    """:func:`solvers.intervals.hull_intervals` on checked arrays (the numpy reference)."""
    N, n = a.shape
    vcos = a / np.sqrt(np.diagonal(G, axis1=1, axis2=2))
    i_hi = np.argmax(np.where(allowed, vcos, -np.inf), axis=1)
    i_lo = np.argmin(np.where(allowed, vcos, np.inf), axis=1)
    rows = np.arange(N)
    v_hi, v_lo = vcos[rows, i_hi], vcos[rows, i_lo]
    lam_hi, st_hi = _cone_extreme(G, a, allowed, v_hi, _one_hot(i_hi, n), 1.0, max_iter)
    lam_lo, st_lo = _cone_extreme(G, a, allowed, v_lo, _one_hot(i_lo, n), -1.0, max_iter)
    degenerate, st_deg = _hull_degenerate(G, allowed, tol, max_iter)
    stopped = (st_hi == STATUS_MAX_ITER) | (st_lo == STATUS_MAX_ITER) | (st_deg == STATUS_MAX_ITER)
    status = np.where(stopped, STATUS_MAX_ITER, STATUS_OPTIMAL).astype(_STATUS_DTYPE)
    return IntervalResult(
        status=status,
        lo=_score(G, a, lam_lo),
        hi=_score(G, a, lam_hi),
        lam_lo=lam_lo,
        lam_hi=lam_hi,
        degenerate=degenerate,
    )


def segment_raw_only(G, a) -> IntervalResult:
    """:func:`solvers.intervals.segment_intervals` with no expert (``n == 1``): Raw alone, on checked arrays."""
    N, n = a.shape
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    lam_raw = _one_hot(np.zeros(N, dtype=np.int64), n)
    z = np.zeros(N, dtype=np.int64)
    return IntervalResult(np.full(N, STATUS_OPTIMAL, dtype=_STATUS_DTYPE), raw.copy(), raw.copy(), lam_raw,
                          lam_raw.copy(), np.zeros(N, bool), z, z.copy())


def segment_intervals_of(G, a, allowed, tol: float) -> IntervalResult:
    """:func:`solvers.intervals.segment_intervals` (``n >= 2``) on checked arrays (the numpy reference)."""
    N, n = a.shape
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    # block by block (the [rows, K, 3] temporaries stay in cache); every step is row-wise
    lam_lo, lam_hi = np.empty((N, n)), np.empty((N, n))
    expert_lo, expert_hi = np.empty(N, dtype=np.int64), np.empty(N, dtype=np.int64)
    degenerate = np.empty(N, dtype=bool)
    lo, hi = np.empty(N), np.empty(N)
    for s in range(0, N, _BLOCK):
        e = min(s + _BLOCK, N)
        (lam_lo[s:e], lam_hi[s:e], expert_lo[s:e], expert_hi[s:e], degenerate[s:e], lo[s:e],
         hi[s:e]) = _segment_block(G[s:e], a[s:e], allowed[s:e], raw[s:e], tol)
    return IntervalResult(
        status=np.full(N, STATUS_OPTIMAL, dtype=_STATUS_DTYPE),
        lo=lo,
        hi=hi,
        lam_lo=lam_lo,
        lam_hi=lam_hi,
        degenerate=degenerate,
        expert_lo=expert_lo,
        expert_hi=expert_hi,
    )


def _segment_block(G, a, allowed, raw, tol):
    """:func:`solvers.intervals.segment_intervals` on validated rows.

    Returns ``(lam_lo, lam_hi, expert_lo, expert_hi, degenerate, lo, hi)``.
    """
    N, n = a.shape
    rows = np.arange(N)
    g00 = G[:, 0, 0][:, None]
    lam_raw = _one_hot(np.zeros(N, dtype=np.int64), n)

    g0k = G[:, 0, 1:]
    gkk = np.diagonal(G, axis1=1, axis2=2)[:, 1:]
    a0 = a[:, :1]
    ak = a[:, 1:]
    exp_ok = allowed[:, 1:]

    def seg_score(rho):
        num = (1.0 - rho) * a0 + rho * ak
        quad = (1.0 - rho) ** 2 * g00 + 2.0 * rho * (1.0 - rho) * g0k + rho**2 * gkk
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(quad > 0, num / np.sqrt(np.where(quad > 0, quad, 1.0)), np.nan)

    s1 = g00 * ak - g0k * a0
    s0 = gkk * a0 - g0k * ak
    with np.errstate(divide="ignore", invalid="ignore"):
        rho_s = s1 / (s0 + s1)
    inside = np.isfinite(rho_s) & (rho_s > 0) & (rho_s < 1)
    rho_s = np.where(inside, rho_s, 0.5)
    c_s = seg_score(rho_s)
    inside &= np.isfinite(c_s)
    c0 = np.broadcast_to(raw[:, None], ak.shape)
    c1 = ak / np.sqrt(gkk)
    cands = np.stack([c0, c1, c_s], axis=-1)  # [N, K, 3]
    rhos = np.stack([np.zeros_like(rho_s), np.ones_like(rho_s), rho_s], axis=-1)
    usable = np.stack([np.ones_like(inside), np.ones_like(inside), inside], axis=-1)

    def extreme(sign: float):
        vals = np.where(usable, sign * cands, -np.inf)
        pick = np.argmax(vals, axis=-1)  # first best: Raw, then expert, then interior
        best = np.take_along_axis(vals, pick[..., None], axis=-1)[..., 0]
        rho_best = np.take_along_axis(rhos, pick[..., None], axis=-1)[..., 0]
        best = np.where(exp_ok, best, -np.inf)
        k = np.argmax(best, axis=1)
        improves = best[rows, k] > sign * raw
        expert = np.where(improves, k + 1, 0)
        rho = np.where(improves, rho_best[rows, k], 0.0)
        lam = lam_raw.copy()
        lam[rows, 0] = 1.0 - rho
        lam[rows, expert] += rho
        return lam, expert

    lam_hi, expert_hi = extreme(1.0)
    lam_lo, expert_lo = extreme(-1.0)
    degenerate = (exp_ok & (segment_origin_dist2(G) <= tol**2)).any(axis=1)
    return lam_lo, lam_hi, expert_lo, expert_hi, degenerate, _score(G, a, lam_lo), _score(G, a, lam_hi)


def segment_origin_dist2(G) -> np.ndarray:
    """Squared distance from the origin to each Raw-expert segment, in Gram form.

    For :math:`F(\\rho) = (1-\\rho) f_0 + \\rho f_k` the squared norm
    :math:`Q(\\rho) = (1-\\rho)^2 G_{00} + 2\\rho(1-\\rho) G_{0k} + \\rho^2 G_{kk}`
    is smallest at :math:`\\rho_m = \\mathrm{clip}((G_{00} - G_{0k}) / (G_{00} -
    2 G_{0k} + G_{kk}), 0, 1)`; this returns :math:`Q(\\rho_m)`. The one
    formula behind :func:`solvers.intervals.segment_intervals`' ``degenerate`` flag and the
    oracle's clear segments (``qmsr_oracle.degenerate``), so the two agree.

    Parameters
    ----------
    G : ndarray, shape (N, K+1, K+1)
        Gram of the unit features (index 0 = Raw); not validated.

    Returns
    -------
    ndarray, shape (N, K)
        Column ``k - 1`` for the segment to expert ``k``.

    Examples
    --------
    >>> import numpy as np
    >>> G = np.array([[[1.0, -1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])   # expert 1 = -Raw
    >>> segment_origin_dist2(G).tolist()
    [[0.0, 0.5]]
    """
    G = np.asarray(G, dtype=np.float64)
    g00 = G[:, :1, 0]
    g0k = G[:, 0, 1:]
    gkk = np.diagonal(G, axis1=1, axis2=2)[:, 1:]
    curv = g00 - 2.0 * g0k + gkk
    with np.errstate(divide="ignore", invalid="ignore"):
        rho_m = np.clip(np.where(curv > 0, (g00 - g0k) / curv, 0.0), 0.0, 1.0)
    return (1.0 - rho_m) ** 2 * g00 + 2.0 * rho_m * (1.0 - rho_m) * g0k + rho_m**2 * gkk
