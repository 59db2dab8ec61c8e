"""Compiled per-row kernels behind :func:`solvers.intervals.segment_intervals` and ``hull_intervals``.

The numpy code of :mod:`solvers.intervals._reference` is the readable
reference: it works on whole blocks of rows, one element-wise operation at a
time (its sums in the orders of :mod:`solvers.intervals._rows`). The
kernels here run the same algorithms one row at a time with numba
(:data:`solvers._jit.NJIT_INTERVALS`: compiled once, then loaded from
``__pycache__``, also by loky/Dask workers), with the same floating-point
operations in the same order, so they give the reference's numbers bit for
bit:

* no ``fastmath`` and no fused multiply-add (LLVM contracts ``a * b + c``
  only when asked to; numba does not ask);
* every sum runs in the reference's fixed order (``_dot``, ``_bilinear``,
  ``_matvec``, ``_rowsum``: left to right; the triangular solve's sums from
  ``+0``), ``x ** 2`` is written ``x * x`` (numpy squares), ``argmax`` /
  ``argmin`` keep the first best;
* ``error_model="numpy"``: a division by zero gives ``inf``/``NaN`` as in
  numpy, where the reference's ``np.where`` then discards it.

Issue 12 (the floor goal): the interval stage of the exact solve on
``paper-test`` took 1.3 s (``single``) and 2.8 s (``unrestricted``) in numpy;
``benchmarks/intervals_speed.py`` measures these kernels against it.

This module imports numba: import it lazily (``qmsr-oracle --help`` must not
pay for it, ``tests/test_startup.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from solvers._jit import NJIT_INTERVALS
from solvers.intervals._result import _DEP_TOL, _STATUS_DTYPE, STATUS_MAX_ITER, STATUS_OPTIMAL, IntervalResult

__all__ = ["bilinear_rows", "gram_checks_of", "hull_intervals_of", "score_rows", "segment_intervals_of"]

# status codes of the kernels (:func:`_status` turns them into strings)
OPTIMAL = 0
MAX_ITER = 1


# ----------------------------------------------------------------------------
# validation (solvers.intervals._rows._gram_row_checks and the diagonal checks)


@njit(**NJIT_INTERVALS)
def gram_checks(G, finite, asym, diag_pos, scale):
    """Per row of ``G`` [N, n, n]: all finite, ``max |G - G^T|``, diagonal > 0, ``max |diag|``."""
    N, n = G.shape[0], G.shape[1]
    for r in range(N):
        g = G[r]
        fin = True
        m = 0.0
        for i in range(n):
            for j in range(n):
                v = g[i, j]
                if not np.isfinite(v):
                    fin = False
                d = abs(v - g[j, i])
                if d > m:
                    m = d
        pos = True
        sc = 0.0
        for i in range(n):
            v = g[i, i]
            if not (v > 0):
                pos = False
            if abs(v) > sc:
                sc = abs(v)
        finite[r] = fin
        asym[r] = m
        diag_pos[r] = pos
        scale[r] = sc


# ----------------------------------------------------------------------------
# row kernels shared by both spaces


@njit(**NJIT_INTERVALS)
def _dot(a, lam, n):
    out = a[0] * lam[0]
    for i in range(1, n):
        out = out + a[i] * lam[i]
    return out


@njit(**NJIT_INTERVALS)
def _bilinear(g, x, y, n):
    """``y @ g @ x``: ``sum_i y_i (sum_j g_ij x_j)``, both sums left to right, from +0 outside."""
    acc = 0.0
    for i in range(n):
        inner = g[i, 0] * x[0]
        for j in range(1, n):
            inner = inner + g[i, j] * x[j]
        acc = acc + y[i] * inner
    return acc


@njit(**NJIT_INTERVALS)
def _score(g, a, lam, n):
    num = _dot(a, lam, n)
    quad = _bilinear(g, lam, lam, n)
    if quad > 0:
        return num / np.sqrt(quad)
    return np.nan


@njit(**NJIT_INTERVALS)
def score_rows(G, a, lam):
    """:func:`solvers.intervals._rows._score` of every row (the same bits)."""
    N, n = lam.shape
    out = np.empty(N)
    for r in range(N):
        out[r] = _score(G[r], a[r], lam[r], n)
    return out


@njit(**NJIT_INTERVALS)
def bilinear_rows(G, x, y):
    """:func:`solvers.intervals._rows._bilinear` of every row (the same bits)."""
    N, n = x.shape
    out = np.empty(N)
    for r in range(N):
        out[r] = _bilinear(G[r], x[r], y[r], n)
    return out


@njit(**NJIT_INTERVALS)
def _rowsum(x, n):
    out = x[0]
    for i in range(1, n):
        out = out + x[i]
    return out


# ----------------------------------------------------------------------------
# single: the Raw-expert segments (solvers.intervals._reference._segment_block)


@njit(**NJIT_INTERVALS)
def _seg_score(rho, a0, ak, g00, g0k, gkk):
    num = (1.0 - rho) * a0 + rho * ak
    q = 1.0 - rho
    quad = q * q * g00 + 2.0 * rho * (1.0 - rho) * g0k + rho * rho * gkk
    if quad > 0:
        return num / np.sqrt(quad)
    return np.nan


@njit(**NJIT_INTERVALS)
def _origin_dist2(g00, g0k, gkk):
    """:func:`solvers.intervals.segment_origin_dist2` for one segment."""
    curv = g00 - 2.0 * g0k + gkk
    rho = (g00 - g0k) / curv if curv > 0 else 0.0
    rho = min(max(rho, 0.0), 1.0)
    q = 1.0 - rho
    return q * q * g00 + 2.0 * rho * (1.0 - rho) * g0k + rho * rho * gkk


@njit(**NJIT_INTERVALS)
def _seg_extreme(sign, raw, c1, cs, rs, ins, allowed, n, lam):
    """``extreme(sign)`` of ``_segment_block``: fills ``lam``, returns the expert (0: Raw)."""
    best_k = -np.inf
    k_best = 0
    rho_k = 0.0
    for k in range(1, n):
        # the segment's first best of (Raw, expert, interior)
        v = sign * raw
        rho = 0.0
        v1 = sign * c1[k]
        if v1 > v:
            v = v1
            rho = 1.0
        if ins[k]:
            v2 = sign * cs[k]
            if v2 > v:
                v = v2
                rho = rs[k]
        if not allowed[k]:
            v = -np.inf
        if k == 1 or v > best_k:
            best_k = v
            k_best = k
            rho_k = rho
    expert = 0
    rho = 0.0
    if best_k > sign * raw:
        expert = k_best
        rho = rho_k
    for i in range(n):
        lam[i] = 0.0
    lam[0] = 1.0 - rho
    lam[expert] += rho
    return expert


@njit(**NJIT_INTERVALS)
def _segment_score(g, a, lam, n, k):
    """:func:`_score` of a segment point ``lam`` (zero except at 0 and ``k``), the inner sums over two columns.

    ``_bilinear``'s inner sum ``g_i0 x_0 + g_i1 x_1 + ...`` adds terms ``g_ij * 0 = ±0`` (``g`` is finite),
    and adding ``±0`` to a non-zero value (``inf`` and NaN included) returns it unchanged, so
    ``g_i0 x_0 + g_ik x_k`` is the same value except perhaps for the sign of an exact zero; the outer sum
    runs over every ``i`` as in ``_bilinear`` (so ``0 * inf`` is NaN there too). Hence ``quad`` is
    ``_bilinear``'s bit for bit up to the sign of a zero, which ``quad > 0`` cannot see. The numerator is the
    full :func:`_dot` (the sign of a zero numerator is the score's).
    """
    num = _dot(a, lam, n)
    x0 = lam[0]
    acc = 0.0
    if k == 0:
        for i in range(n):
            acc = acc + lam[i] * (g[i, 0] * x0)
    else:
        xk = lam[k]
        for i in range(n):
            acc = acc + lam[i] * (g[i, 0] * x0 + g[i, k] * xk)
    if acc > 0:
        return num / np.sqrt(acc)
    return np.nan


@njit(**NJIT_INTERVALS)
def segment_rows(G, a, allowed, tol2, lam_lo, lam_hi, expert_lo, expert_hi, degenerate, lo, hi):
    """:func:`solvers.intervals.segment_intervals` on validated rows (``n >= 2``), into the outputs."""
    N, n = a.shape
    c1 = np.empty(n)
    cs = np.empty(n)
    rs = np.empty(n)
    ins = np.zeros(n, dtype=np.bool_)
    for r in range(N):
        g = G[r]
        ar = a[r]
        al = allowed[r]
        g00 = g[0, 0]
        a0 = ar[0]
        raw = a0 / np.sqrt(g00)
        deg = False
        for k in range(1, n):
            g0k = g[0, k]
            gkk = g[k, k]
            ak = ar[k]
            s1 = g00 * ak - g0k * a0
            s0 = gkk * a0 - g0k * ak
            rho_s = s1 / (s0 + s1)
            inside = np.isfinite(rho_s) and rho_s > 0 and rho_s < 1
            if not inside:
                rho_s = 0.5
            c_s = _seg_score(rho_s, a0, ak, g00, g0k, gkk)
            ins[k] = inside and np.isfinite(c_s)
            cs[k] = c_s
            rs[k] = rho_s
            c1[k] = ak / np.sqrt(gkk)
            if al[k] and _origin_dist2(g00, g0k, gkk) <= tol2:
                deg = True
        e_hi = _seg_extreme(1.0, raw, c1, cs, rs, ins, al, n, lam_hi[r])
        e_lo = _seg_extreme(-1.0, raw, c1, cs, rs, ins, al, n, lam_lo[r])
        expert_hi[r] = e_hi
        expert_lo[r] = e_lo
        degenerate[r] = deg
        lo[r] = _segment_score(g, ar, lam_lo[r], n, e_lo)
        hi[r] = _segment_score(g, ar, lam_hi[r], n, e_hi)


# ----------------------------------------------------------------------------
# unrestricted: Lawson-Hanson NNLS in Gram form (solvers.intervals._reference._nnls_core)


@njit(**NJIT_INTERVALS)
def _passive_solve(g, b, P, n, dep_tol, s_full, dep_full, order, A, r, d, sl, dl):
    """``_passive_solve`` for one row: ``L D L^T`` on the passive columns, dependent ones fixed at 0."""
    p = 0
    for i in range(n):
        s_full[i] = 0.0
        dep_full[i] = False
        if P[i]:
            order[p] = i
            p += 1
    if p == 0:
        return
    for i in range(p):
        for j in range(p):
            A[i, j] = g[order[i], order[j]]
        r[i] = b[order[i]]
    for k in range(p):
        piv = A[k, k]
        good = piv > dep_tol * g[order[k], order[k]]
        dl[k] = not good
        d[k] = piv if good else np.inf
        if k + 1 < p:
            mult = 1.0 / piv if good else 0.0
            for i in range(k + 1, p):
                A[i, k] = A[i, k] * mult
            for i in range(k + 1, p):
                f = A[i, k]
                for j in range(k + 1, p):
                    A[i, j] -= f * A[k, j]
            rk = r[k]
            for i in range(k + 1, p):
                r[i] -= A[i, k] * rk
    for k in range(p - 1, -1, -1):
        acc = 0.0
        for j in range(k + 1, p):
            acc = acc + A[j, k] * sl[j]
        z = r[k] / d[k]
        sl[k] = 0.0 if dl[k] else z - acc
    for i in range(p):
        s_full[order[i]] = sl[i]
        dep_full[order[i]] = dl[i]


@njit(**NJIT_INTERVALS)
def _nnls_row(g, b, allowed, n, max_iter, tol, dep_tol, lam, P, blocked, w, s, dep, new_l, new_P, order, A, r, d,
              sl, dl):
    """``_nnls_core`` for one row: ``lam`` (filled) is the solution; returns the status code."""
    status = MAX_ITER
    b_scale = 0.0
    g_scale = 0.0
    for i in range(n):
        lam[i] = 0.0
        P[i] = False
        blocked[i] = False
        if abs(b[i]) > b_scale:
            b_scale = abs(b[i])
        if abs(g[i, i]) > g_scale:
            g_scale = abs(g[i, i])
    outer = True
    for it in range(max_iter + 1):
        for i in range(n):
            t = g[i, 0] * lam[0]
            for j in range(1, n):
                t = t + g[i, j] * lam[j]
            w[i] = b[i] - t
        thr = tol * (b_scale + g_scale * _rowsum(lam, n))
        jbest = 0
        best = -np.inf
        for c in range(n):
            v = w[c] if (allowed[c] and not P[c] and not blocked[c]) else -np.inf
            if c == 0 or v > best:
                best = v
                jbest = c
        add = False
        if outer:
            if not (best > thr):
                status = OPTIMAL
                break
            add = True
            P[jbest] = True
        if it == max_iter:
            break
        _passive_solve(g, b, P, n, dep_tol, s, dep, order, A, r, d, sl, dl)
        ok = True
        for c in range(n):
            if P[c] and s[c] <= 0:
                ok = False
        if ok:
            for c in range(n):
                new_l[c] = s[c] if P[c] else 0.0
                new_P[c] = P[c]
            new_outer = True
        else:
            amin = np.inf
            for c in range(n):
                viol = P[c] and s[c] <= 0
                denom = lam[c] - s[c]
                if viol and denom > 0:
                    ratio = lam[c] / denom
                elif viol:
                    ratio = 0.0
                else:
                    ratio = np.inf
                if ratio < amin:
                    amin = ratio
                w[c] = ratio  # w is recomputed at the next pass
            alpha = min(amin, 1.0)
            for c in range(n):
                viol = P[c] and s[c] <= 0
                stepped = lam[c] + alpha * (s[c] - lam[c])
                hit = (viol and w[c] <= alpha) or stepped <= 0
                new_P[c] = P[c] and not hit
                new_l[c] = stepped if new_P[c] else 0.0
            new_outer = add and alpha == 0
        unblock = ok and add
        for c in range(n):
            removed = P[c] and not new_P[c]
            fresh = add and c == jbest
            if removed and not dep[c] and not fresh:
                unblock = True
        if unblock:
            for c in range(n):
                blocked[c] = False
        for c in range(n):
            removed = P[c] and not new_P[c]
            fresh = add and c == jbest
            if removed and (dep[c] or fresh):
                blocked[c] = True
            lam[c] = new_l[c]
            P[c] = new_P[c]
        outer = new_outer
    return status


@njit(**NJIT_INTERVALS)
def hull_rows(G, a, allowed, tol, max_iter, dep_tol, lam_lo, lam_hi, degenerate, status, lo, hi):
    """:func:`solvers.intervals.hull_intervals` on validated rows, into the outputs (``status``: codes)."""
    N, n = a.shape
    # work arrays, reused by every row
    vcos = np.empty(n)
    sol = np.empty(n)
    cand = np.empty(n)
    bb = np.empty(n)
    gu = np.empty((n, n))
    P = np.zeros(n, dtype=np.bool_)
    blocked = np.zeros(n, dtype=np.bool_)
    w = np.empty(n)
    s = np.empty(n)
    dep = np.zeros(n, dtype=np.bool_)
    new_l = np.empty(n)
    new_P = np.zeros(n, dtype=np.bool_)
    order = np.zeros(n, dtype=np.int64)
    A = np.empty((n, n))
    rr = np.empty(n)
    d = np.empty(n)
    sl = np.empty(n)
    dl = np.zeros(n, dtype=np.bool_)
    row_sum = np.empty(n)
    for r in range(N):
        g = G[r]
        ar = a[r]
        al = allowed[r]
        for i in range(n):
            vcos[i] = ar[i] / np.sqrt(g[i, i])
        i_hi = 0
        i_lo = 0
        v_hi = -np.inf
        v_lo = np.inf
        for i in range(n):
            vh = vcos[i] if al[i] else -np.inf
            vl = vcos[i] if al[i] else np.inf
            if i == 0 or vh > v_hi:
                v_hi = vh
                i_hi = i
            if i == 0 or vl < v_lo:
                v_lo = vl
                i_lo = i
        st = OPTIMAL
        # _cone_extreme for hi (sign +1) and lo (sign -1)
        for e in range(2):
            sign = 1.0 if e == 0 else -1.0
            vbest = v_hi if e == 0 else v_lo
            ivert = i_hi if e == 0 else i_lo
            out = lam_hi[r] if e == 0 else lam_lo[r]
            for i in range(n):
                out[i] = 0.0
            out[ivert] = 1.0
            if sign * vbest > 0:
                for i in range(n):
                    bb[i] = sign * ar[i]
                code = _nnls_row(g, bb, al, n, max_iter, 1e-12, dep_tol, sol, P, blocked, w, s, dep, new_l,
                                 new_P, order, A, rr, d, sl, dl)
                if code == MAX_ITER:
                    st = MAX_ITER
                total = _rowsum(sol, n)
                if total > 0:
                    for i in range(n):
                        cand[i] = sol[i] / total
                    if sign * _score(g, ar, cand, n) >= sign * vbest:
                        for i in range(n):
                            out[i] = cand[i]
        # _hull_degenerate: the certificates, then the min-norm NNLS where they do not decide
        cert = -np.inf
        total = 0.0
        for k in range(n):
            m = np.inf
            acc = 0.0
            for i in range(n):
                if al[i] and g[k, i] < m:
                    m = g[k, i]
                x = g[k, i] if (al[k] and al[i]) else 0.0
                acc = x if i == 0 else acc + x
            row_sum[k] = acc
            m = m / np.sqrt(g[k, k])
            if al[k] and m > cert:
                cert = m
            x = acc if al[k] else 0.0
            total = x if k == 0 else total + x
        if total > 0:
            m = np.inf
            for k in range(n):
                if al[k] and row_sum[k] < m:
                    m = row_sum[k]
            cert2 = m / np.sqrt(total)
            if cert2 > cert or cert != cert:
                cert = cert2
        deg = False
        if not (cert > tol):
            for i in range(n):
                bb[i] = 1.0
                for j in range(n):
                    gu[i, j] = g[i, j] + 1.0
            code = _nnls_row(gu, bb, al, n, max_iter, 1e-12, dep_tol, sol, P, blocked, w, s, dep, new_l, new_P,
                             order, A, rr, d, sl, dl)
            if code == MAX_ITER:
                st = MAX_ITER
            ssum = _rowsum(sol, n)
            quad = _bilinear(g, sol, sol, n)
            dist = np.sqrt(max(quad, 0.0)) / ssum
            deg = dist <= tol
        degenerate[r] = deg
        status[r] = st
        lo[r] = _score(g, ar, lam_lo[r], n)
        hi[r] = _score(g, ar, lam_hi[r], n)


# ----------------------------------------------------------------------------
# entry points (validated, broadcast float64 / bool arrays in; results out)


def gram_checks_of(G):
    """``(finite, asym, diag_pos, scale)`` per row of ``G`` [N, n, n], as ``intervals._rows._gram_checks``."""
    N = G.shape[0]
    finite, diag_pos = np.empty(N, dtype=bool), np.empty(N, dtype=bool)
    asym, scale = np.empty(N), np.empty(N)
    gram_checks(G, finite, asym, diag_pos, scale)
    return finite, asym, diag_pos, scale


def _rows(a, allowed):
    """``a`` and ``allowed`` C-contiguous (a broadcast mask has stride 0): one compiled specialisation serves
    every caller (``G`` is passed as it comes; a broadcast single Gram compiles a second one)."""
    return np.ascontiguousarray(a), np.ascontiguousarray(allowed)


def _status(codes):
    return np.where(codes == MAX_ITER, STATUS_MAX_ITER, STATUS_OPTIMAL).astype(_STATUS_DTYPE)


def segment_intervals_of(G, a, allowed, tol: float) -> IntervalResult:
    """:func:`solvers.intervals.segment_intervals` (``n >= 2``) on checked arrays."""
    a, allowed = _rows(a, allowed)
    N, n = a.shape
    lam_lo, lam_hi = np.empty((N, n)), np.empty((N, n))
    expert_lo, expert_hi = np.empty(N, dtype=np.int64), np.empty(N, dtype=np.int64)
    degenerate = np.empty(N, dtype=bool)
    lo, hi = np.empty(N), np.empty(N)
    segment_rows(G, a, allowed, tol**2, lam_lo, lam_hi, expert_lo, expert_hi, degenerate, lo, hi)
    return IntervalResult(status=np.full(N, STATUS_OPTIMAL, dtype=_STATUS_DTYPE), lo=lo, hi=hi, lam_lo=lam_lo,
                          lam_hi=lam_hi, degenerate=degenerate, expert_lo=expert_lo, expert_hi=expert_hi)


def hull_intervals_of(G, a, allowed, tol: float, max_iter: int) -> IntervalResult:
    """:func:`solvers.intervals.hull_intervals` on checked arrays."""
    a, allowed = _rows(a, allowed)
    N, n = a.shape
    lam_lo, lam_hi = np.empty((N, n)), np.empty((N, n))
    degenerate = np.empty(N, dtype=bool)
    codes = np.empty(N, dtype=np.int8)
    lo, hi = np.empty(N), np.empty(N)
    max_iter = min(int(max_iter), 1 << 62)  # an int64 loop bound; no row runs that long
    hull_rows(G, a, allowed, tol, max_iter, _DEP_TOL, lam_lo, lam_hi, degenerate, codes, lo, hi)
    return IntervalResult(status=_status(codes), lo=lo, hi=hi, lam_lo=lam_lo, lam_hi=lam_hi, degenerate=degenerate)
