"""Per-candidate score intervals over the routing action sets, in Gram form.

For one (sample, candidate) pair the fused feature of paper Eq. 9 is
:math:`F(\\lambda) = \\sum_i \\lambda_i f_i` with the K+1 unit features
:math:`f_0 = \\hat R_c` (Raw) and :math:`f_e = \\hat E_{c,e}` and
:math:`\\lambda = (1 - \\sum_e W_{c,e}, W_{c,1}, \\dots, W_{c,K})` in the
probability simplex. Its score (paper Eq. 10) depends on the features only
through the Gram :math:`G_{ij} = f_i^\\top f_j` and :math:`a_i = f_i^\\top
\\hat T`:

.. math::

    \\cos(\\lambda) = \\frac{a^\\top\\lambda}{\\sqrt{\\lambda^\\top G \\lambda}} .

The reachable scores of a candidate form (up to the degenerate case below)
the interval ``[lo, hi]``:

* ``hi`` is the norm of the projection of :math:`\\hat T` onto the cone
  spanned by the allowed features when some allowed vertex cosine is
  positive, :math:`hi = \\sqrt{1 - \\min_{\\lambda \\ge 0}
  \\|V\\lambda - \\hat T\\|^2}` (a non-negative least squares problem, solved
  in Gram form by :func:`nnls_gram_batch`); otherwise the cosine is
  non-positive on the whole cone, :math:`-\\cos` is quasi-concave there and
  ``hi`` is the best vertex.
* ``lo`` is the same with :math:`-\\hat T`; when every allowed vertex cosine
  is positive, ``cos`` is quasi-concave on the simplex (its super-level sets
  are second-order cones) and ``lo`` is the worst vertex.

The single-expert space (paper Eqs. 7-8: Raw plus one expert with strength
:math:`\\rho \\in [0, 1]`) is the union of the K Raw-expert segments; each has
a closed form (:func:`segment_intervals`) and every segment contains Raw, so
the union is an interval.

If the origin lies in the convex hull of the allowed features the fused
feature vanishes somewhere, the cosine is undefined there and the reachable
set may be two disjoint pieces; such rows are flagged ``degenerate`` (``lo``
and ``hi`` are still the infimum and supremum over the points where the
cosine is defined).

References
----------
.. [1] C. L. Lawson and R. J. Hanson, *Solving Least Squares Problems*,
   Prentice-Hall, 1974, ch. 23 (the active-set NNLS algorithm, also behind
   ``scipy.optimize.nnls``).

Examples
--------
>>> import numpy as np
>>> G = np.array([[1.0, 0.0], [0.0, 1.0]])      # Raw and one orthogonal expert
>>> a = np.array([0.6, 0.0])                     # text: cos 0.6 with Raw, 0 with the expert
>>> res = hull_intervals(G, a)
>>> float(res.lo[0]), float(res.hi[0])
(0.0, 0.6)
>>> res = hull_intervals(G, np.array([0.6, 0.8]))
>>> round(float(res.hi[0]), 12), np.round(res.lam_hi[0], 6)
(1.0, array([0.428571, 0.571429]))
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solvers._validate import check_int, check_real

__all__ = [
    "IntervalResult",
    "NNLSResult",
    "STATUS_MAX_ITER",
    "STATUS_OPTIMAL",
    "hull_intervals",
    "nnls_gram_batch",
    "score_of",
    "segment_intervals",
    "segment_origin_dist2",
]

#: Row status: solved to the KKT tolerance.
STATUS_OPTIMAL = "optimal"
#: Row status: an NNLS sub-problem of the row stopped at ``max_iter``
#: (its point is feasible, the value is an upper bound on the minimum).
STATUS_MAX_ITER = "max_iter"

# dtype of the status arrays (the longest status fits)
_STATUS_DTYPE = "<U8"

# A passive column whose squared distance from the span of the other passive
# columns is below this fraction of its squared norm is treated as dependent
# (its coefficient is fixed at 0 for that solve). The Gram form resolves
# squared distances only to about n * eps ~ 1e-15, so 1e-12 sits safely above
# the rounding floor; see `_passive_solve`.
_DEP_TOL = 1e-12


@dataclass(frozen=True)
class NNLSResult:
    """Result of :func:`nnls_gram_batch`.

    Attributes
    ----------
    status : ndarray of str, shape (N,)
        :data:`STATUS_OPTIMAL` or :data:`STATUS_MAX_ITER` per row.
    value : ndarray, shape (N,)
        :math:`\\lambda^\\top G\\lambda - 2 b^\\top\\lambda + 1` at ``solution``.
    solution : ndarray, shape (N, n)
        The minimiser :math:`\\lambda \\ge 0`.
    n_iter : ndarray of int, shape (N,)
        Active-set iterations used by each row.
    """

    status: np.ndarray
    value: np.ndarray
    solution: np.ndarray
    n_iter: np.ndarray


@dataclass(frozen=True)
class IntervalResult:
    """Score interval of each (sample, candidate) row over an action set.

    Attributes
    ----------
    status : ndarray of str, shape (N,)
        :data:`STATUS_OPTIMAL`, or :data:`STATUS_MAX_ITER` where an NNLS
        sub-problem did not certify optimality.
    lo, hi : ndarray, shape (N,)
        Smallest and largest reachable score; ``hi == score_of(G, a, lam_hi)``
        and ``lo == score_of(G, a, lam_lo)`` exactly.
    lam_lo, lam_hi : ndarray, shape (N, K+1)
        Points of the probability simplex attaining ``lo`` and ``hi``.
    degenerate : ndarray of bool, shape (N,)
        The origin is within ``tol`` of the action set's feature hull (the
        cosine is undefined somewhere; the reachable set may not be an
        interval).
    expert_lo, expert_hi : ndarray of int, shape (N,), or None
        Single-expert space only: the expert (1..K) whose segment attains
        ``lo`` / ``hi``, or 0 when Raw itself is the extreme.
    """

    status: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lam_lo: np.ndarray
    lam_hi: np.ndarray
    degenerate: np.ndarray
    expert_lo: np.ndarray | None = None
    expert_hi: np.ndarray | None = None


# ----------------------------------------------------------------------------
# input validation


def _validate_gram_batch(G, a, a_name: str, extra=(), compiled: bool = False):
    """Validate and broadcast ``G`` ([n, n] or [N, n, n]), ``a`` ([n] or [N, n]).

    ``extra`` holds more ``(array, name)`` pairs with shape [n] or [N, n];
    all are broadcast to a common number of rows ``N``. ``compiled``: check
    ``G`` in one compiled pass (:func:`solvers._intervals_compiled.gram_checks`,
    the same verdicts and messages as :func:`_gram_checks`).
    """
    G = np.asarray(G, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    if G.ndim not in (2, 3) or G.shape[-1] != G.shape[-2] or G.shape[-1] == 0:
        raise ValueError(f"`G` must have shape (n, n) or (N, n, n) with n >= 1; found {G.shape}")
    n = G.shape[-1]
    vecs = [(a, a_name)] + [(np.asarray(x, dtype=np.float64), name) for x, name in extra]
    N = G.shape[0] if G.ndim == 3 else 1
    first = "G" if G.ndim == 3 else None
    for x, name in vecs:
        if x.ndim not in (1, 2) or x.shape[-1] != n:
            raise ValueError(f"`{name}` must have shape ({n},) or (N, {n}); found {x.shape}")
        if x.ndim == 2:
            if first is None:
                N, first = x.shape[0], name
            elif x.shape[0] != N:
                raise ValueError(
                    f"`{first}` and `{name}` must have the same number of rows; found {N} and {x.shape[0]}"
                )
    G = np.broadcast_to(G if G.ndim == 3 else G[None], (N, n, n))
    out = []
    for x, name in vecs:
        x = np.broadcast_to(x if x.ndim == 2 else x[None], (N, n))
        bad = ~np.isfinite(x).all(axis=1)
        if bad.any():
            raise ValueError(f"`{name}` must be finite; row {int(np.argmax(bad))} is not")
        out.append(x)
    finite, asym, diag_pos, scale = (_compiled().gram_checks_of if compiled else _gram_checks)(G)
    bad = ~finite
    if bad.any():
        raise ValueError(f"`G` must be finite; row {int(np.argmax(bad))} is not")
    bad = ~diag_pos
    if bad.any():
        r = int(np.argmax(bad))
        raise ValueError(f"`G` must have a positive diagonal; row {r} has min {float(np.diagonal(G[r]).min())!r}")
    bad = asym > 1e-6 * scale  # catches transposed or wrong inputs, tolerates float32 rounding
    if bad.any():
        r = int(np.argmax(bad))
        raise ValueError(f"`G` must be symmetric; row {r} has |G - G.T| max {float(asym[r])!r}")
    return (G, *out)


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


def _compiled():
    """:mod:`solvers._intervals_compiled`, imported on first use (numba is not imported before)."""
    from solvers import _intervals_compiled

    return _intervals_compiled


#: Rows from which ``_impl="auto"`` runs the compiled kernels (numba imported and
#: the cached machine code loaded on first use: ~0.8 s in a fresh process,
#: ``benchmarks/intervals_speed.py``; a 256-sample chunk of ``paper-test`` has
#: ~21,000 rows). Smaller batches (tests, tiny caches) keep the numpy
#: reference and stay free of numba, as ``solvers.realise`` does. The two give
#: the same bits, so the choice changes no number.
COMPILED_MIN_ROWS = 1 << 14


def _use_compiled(impl: str, G, a) -> bool:
    """Whether ``_impl`` (``"auto"``, ``"compiled"`` or ``"numpy"``) runs the numba kernels for these rows."""
    if impl == "auto":
        rows = max(np.shape(G)[0] if np.ndim(G) == 3 else 1, np.shape(a)[0] if np.ndim(a) == 2 else 1)
        return rows >= COMPILED_MIN_ROWS
    if impl not in ("compiled", "numpy"):
        raise ValueError(f"`_impl` must be 'auto', 'compiled' or 'numpy'; found {impl!r}")
    return impl == "compiled"


def _allowed_batch(allowed, N: int, n: int, *, raw_required: bool) -> np.ndarray:
    if allowed is None:
        return np.ones((N, n), dtype=bool)
    allowed = np.asarray(allowed)
    if allowed.dtype != bool:
        raise TypeError(f"`allowed` must be a boolean mask; found dtype {allowed.dtype}")
    if allowed.shape not in ((n,), (N, n)):
        raise ValueError(f"`allowed` must have shape ({n},) or ({N}, {n}); found {allowed.shape}")
    allowed = np.broadcast_to(allowed, (N, n))
    if raw_required:
        bad = ~allowed[:, 0]
        if bad.any():
            raise ValueError(f"`allowed` must allow vertex 0 (Raw); row {int(np.argmax(bad))} does not")
    else:
        bad = ~allowed.any(axis=1)
        if bad.any():
            raise ValueError(f"`allowed` must allow at least one column; row {int(np.argmax(bad))} allows none")
    return allowed


def _nnls_gram_batch_iv(G, b, allowed, max_iter, tol):
    G, b = _validate_gram_batch(G, b, "b")
    N, n = b.shape
    allowed = _allowed_batch(allowed, N, n, raw_required=False)
    return G, b, allowed, _check_max_iter(max_iter, n), _check_tol(tol)


def _check_tol(tol) -> float:
    return check_real(tol, "tol", low=0.0)


def _check_max_iter(max_iter, n) -> int:
    """``max_iter`` as an int (``None``: 10 n, Lawson-Hanson's usual bound)."""
    return check_int(10 * n if max_iter is None else max_iter, "max_iter", low=1)


def _hull_intervals_iv(G, a, allowed, tol, max_iter, checked=False, compiled=False):
    G, a = (G, a) if checked else _validate_gram_batch(G, a, "a", compiled=compiled)
    N, n = a.shape
    allowed = _allowed_batch(allowed, N, n, raw_required=True)
    return G, a, allowed, _check_tol(tol), _check_max_iter(max_iter, n)


def _segment_intervals_iv(G, a, allowed, tol, checked=False, compiled=False):
    G, a = (G, a) if checked else _validate_gram_batch(G, a, "a", compiled=compiled)
    N, n = a.shape
    allowed = _allowed_batch(allowed, N, n, raw_required=True)
    return G, a, allowed, _check_tol(tol)


def _score_of_iv(G, a, lam):
    return _validate_gram_batch(G, a, "a", extra=((lam, "lam"),))


# ----------------------------------------------------------------------------
# kernels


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
    the rows, the order :mod:`solvers._intervals_compiled` repeats (numpy's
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


def _score_auto(G: np.ndarray, a: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """:func:`_score` by the compiled row kernel from :data:`COMPILED_MIN_ROWS` rows (the same bits)."""
    if lam.shape[0] >= COMPILED_MIN_ROWS:
        return _compiled().score_rows(*(np.ascontiguousarray(x, dtype=np.float64) for x in (G, a, lam)))
    return _score(G, a, lam)


def _bilinear_auto(G: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`_bilinear` by the compiled row kernel from :data:`COMPILED_MIN_ROWS` rows (the same bits)."""
    if x.shape[0] >= COMPILED_MIN_ROWS:
        return _compiled().bilinear_rows(*(np.ascontiguousarray(v, dtype=np.float64) for v in (G, x, y)))
    return _bilinear(G, x, y)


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
    # and `_dot`, which `solvers._intervals_compiled` repeats bit for bit.)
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


def nnls_gram_batch(G, b, *, allowed=None, max_iter=None, tol=1e-12) -> NNLSResult:
    """Batched non-negative least squares in Gram form (Lawson-Hanson).

    For every row solves

    .. math::

        \\min_{\\lambda \\ge 0,\\ \\lambda_i = 0\\ (i \\notin \\mathcal{A})}
        \\lambda^\\top G \\lambda - 2 b^\\top \\lambda + 1
        \\;=\\; \\|V\\lambda - t\\|_2^2

    (for features ``V`` with ``V.T @ V = G`` and a unit ``t`` with
    ``V.T @ t = b``: the projection of ``t`` onto the cone of the features,
    paper Eqs. 9-10). The active-set method of Lawson and Hanson [1]_ runs on
    all rows at once: one iteration adds the column with the largest
    :math:`w = b - G\\lambda` (rows in the outer loop) or takes the interior
    step of the inner loop, and solves all passive-set subsystems together
    (:func:`_passive_solve`, an ``L D L^T`` elimination over the batch).
    Numerically dependent passive columns (duplicate features, ``D < n``)
    get coefficient 0 in that solve; a column rejected right after its
    addition, or dropped as dependent, is blocked for the row until its
    passive set's span may have changed (an accepted addition or the removal
    of an independent column), which rules out cycling between columns of the
    same span.

    Parameters
    ----------
    G : ndarray, shape (n, n) or (N, n, n)
        Gram matrices (symmetric positive semi-definite, positive diagonal).
        For a singular ``G`` the problem is bounded only when ``b`` lies in
        its range (as ``b = V^T t`` does).
    b : ndarray, shape (n,) or (N, n)
        Linear terms.
    allowed : ndarray of bool, shape (n,) or (N, n), optional
        Columns allowed to be non-zero (default: all).
    max_iter : int, optional
        Batched iterations (outer additions plus inner steps); default ``10 n``.
    tol : float, default 1e-12
        KKT tolerance: a row stops when every allowed, non-passive column has
        :math:`w_j \\le` ``tol`` :math:`(\\|b\\|_\\infty + \\max_i G_{ii}
        \\|\\lambda\\|_1)`, the scale of the rounding error in ``w``.

    Returns
    -------
    NNLSResult

    Examples
    --------
    >>> import numpy as np
    >>> G = np.array([[1.0, 0.5], [0.5, 1.0]])
    >>> res = nnls_gram_batch(G, np.array([[1.0, 0.5], [0.5, -1.0]]))
    >>> np.round(res.solution, 6) + 0.0
    array([[1. , 0. ],
           [0.5, 0. ]])
    >>> np.round(res.value, 6)
    array([0.  , 0.75])
    """
    G, b, allowed, max_iter, tol = _nnls_gram_batch_iv(G, b, allowed, max_iter, tol)
    return _nnls_core(G, b, allowed, max_iter, tol)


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


def hull_intervals(G, a, *, allowed=None, tol=1e-6, max_iter=None, _checked=False,
                   _impl="auto") -> IntervalResult:
    """Score interval over the unrestricted space or a subset of vertices.

    With the allowed vertices :math:`\\mathcal{A} \\ni 0` (Raw) and
    :math:`c_i = a_i / \\sqrt{G_{ii}}` the vertex cosines,

    .. math::

        hi = \\begin{cases}
            \\sqrt{1 - \\min_{\\lambda \\ge 0} \\|V\\lambda - \\hat T\\|^2}
            & \\max_{\\mathcal{A}} c_i > 0 \\\\
            \\max_{\\mathcal{A}} c_i & \\text{otherwise}
        \\end{cases}
        \\qquad
        lo = \\begin{cases}
            \\min_{\\mathcal{A}} c_i & \\min_{\\mathcal{A}} c_i > 0 \\\\
            -\\sqrt{1 - \\min_{\\lambda \\ge 0} \\|V\\lambda + \\hat T\\|^2}
            & \\text{otherwise}
        \\end{cases}

    over :math:`\\lambda` supported on :math:`\\mathcal{A}` (paper Eqs. 9-10).
    The NNLS minimiser normalised to sum 1 attains the bound; ``hi`` and
    ``lo`` are reported as the score of that point, which equals the
    formula at the optimum.

    Parameters
    ----------
    G : ndarray, shape (K+1, K+1) or (N, K+1, K+1)
        Gram of the unit features (index 0 = Raw).
    a : ndarray, shape (K+1,) or (N, K+1)
        Dot products of the features with the unit text feature.
    allowed : ndarray of bool, shape (K+1,) or (N, K+1), optional
        Allowed vertices; vertex 0 (Raw) must be allowed. Default: all.
    tol : float, default 1e-6
        A row is ``degenerate`` when the distance from the origin to the hull
        of its allowed features is at most ``tol``. The Gram form resolves
        distances only down to about ``sqrt(eps) ~ 1.5e-8``, so keep
        ``tol`` well above that.
    max_iter : int, optional
        Passed to the NNLS solves (default ``10 (K+1)``).
    _checked : bool, default False
        Internal (the oracle's several spaces): ``G`` [N, n, n] and ``a``
        [N, n] are float64 arrays that already passed these checks, which
        are then skipped (the same numbers).
    _impl : {"auto", "compiled", "numpy"}, default "auto"
        Internal: the per-row numba kernel
        (:func:`solvers._intervals_compiled.hull_rows`) or the numpy
        reference below, the same numbers bit for bit
        (``tests/test_intervals_compiled.py``); ``"auto"``: compiled from
        :data:`COMPILED_MIN_ROWS` rows.

    Returns
    -------
    IntervalResult
        ``expert_lo`` and ``expert_hi`` are None.

    Notes
    -----
    Degeneracy is decided cheaply where possible: a direction ``u`` with
    :math:`u^\\top f_i \\ge m > 0` for every allowed vertex proves the hull at
    distance :math:`\\ge m / \\|u\\|` from the origin; ``u`` = each allowed
    feature and ``u`` = their sum are tried (from ``G`` alone). Only the rows
    without such a certificate above ``tol`` solve the minimum-norm-point
    problem, as the NNLS :math:`\\min_{\\lambda \\ge 0} \\|V\\lambda\\|^2 +
    (1 - \\mathbf 1^\\top\\lambda)^2` (Gram :math:`G + \\mathbf 1\\mathbf 1^\\top`,
    linear term :math:`\\mathbf 1`), whose minimiser is a positive multiple
    of the hull's minimum-norm point for any weight of the sum-to-one row,
    so weight 1 keeps it well conditioned. All NNLS solves use ``tol=1e-12``.

    Examples
    --------
    >>> import numpy as np
    >>> G = np.array([[1.0, -1.0], [-1.0, 1.0]])   # expert = -Raw
    >>> res = hull_intervals(G, np.array([0.3, -0.3]))
    >>> float(res.lo[0]), float(res.hi[0]), bool(res.degenerate[0])
    (-0.3, 0.3, True)
    """
    compiled = _use_compiled(_impl, G, a)
    G, a, allowed, tol, max_iter = _hull_intervals_iv(G, a, allowed, tol, max_iter, _checked, compiled)
    if compiled:
        return _compiled().hull_intervals_of(G, a, allowed, tol, max_iter)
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


def segment_intervals(G, a, *, allowed=None, tol=1e-6, _checked=False, _impl="auto") -> IntervalResult:
    """Score interval over the single-expert space (paper Eqs. 7-8).

    The action set is the union of the segments
    :math:`F(\\rho) = (1-\\rho)\\hat R + \\rho \\hat E_k`,
    :math:`\\rho \\in [0, 1]`, over the allowed experts ``k``. Along one
    segment the score :math:`N(\\rho)/\\sqrt{Q(\\rho)}` (``N`` linear, ``Q``
    quadratic) has a single stationary point, the direction of the
    unconstrained least-squares solution ``s`` of the 2x2 Gram system
    (the projection onto the plane of Raw and the expert):

    .. math::

        \\rho^* = \\frac{s_1}{s_0 + s_1},\\qquad
        s_0 \\propto G_{kk} a_0 - G_{0k} a_k,\\quad
        s_1 \\propto G_{00} a_k - G_{0k} a_0 .

    The segment's maximum and minimum are among the scores at
    :math:`\\rho \\in \\{0, 1, \\rho^*\\}` (:math:`\\rho^*` only when inside
    ``(0, 1)``): this is the 2-variable cone projection (interior LS solution
    when both coefficients are positive, else the best vertex) and its
    counterpart with :math:`-\\hat T`. ``hi`` / ``lo`` are the best / worst
    over the allowed segments; every segment contains Raw, so the union of
    their intervals is an interval.

    Parameters
    ----------
    G : ndarray, shape (K+1, K+1) or (N, K+1, K+1)
        Gram of the unit features (index 0 = Raw).
    a : ndarray, shape (K+1,) or (N, K+1)
        Dot products of the features with the unit text feature.
    allowed : ndarray of bool, shape (K+1,) or (N, K+1), optional
        Allowed experts (vertex 0, Raw, must be allowed). Default: all.
    tol : float, default 1e-6
        A row is ``degenerate`` when some allowed segment passes within
        ``tol`` of the origin (for unit features: :math:`G_{0k} \\le -1 +
        2\\,tol^2`, e.g. an expert equal to ``-Raw``).
    _checked, _impl
        Internal, as in :func:`hull_intervals`
        (:func:`solvers._intervals_compiled.segment_rows`).

    Returns
    -------
    IntervalResult
        ``lam_hi`` / ``lam_lo`` have at most two non-zeros (index 0 and
        ``expert_hi`` / ``expert_lo``); the expert is 0 when no segment beats
        (undercuts) Raw strictly.

    Examples
    --------
    >>> import numpy as np
    >>> G = np.array([[1.0, 0.0, 0.6], [0.0, 1.0, 0.0], [0.6, 0.0, 1.0]])
    >>> res = segment_intervals(G, np.array([0.6, 0.8, 0.0]))
    >>> round(float(res.hi[0]), 12), int(res.expert_hi[0]), np.round(res.lam_hi[0], 6)
    (1.0, 1, array([0.428571, 0.571429, 0.      ]))
    >>> round(float(res.lo[0]), 12), int(res.expert_lo[0])
    (0.0, 2)
    """
    compiled = _use_compiled(_impl, G, a)
    G, a, allowed, tol = _segment_intervals_iv(G, a, allowed, tol, _checked, compiled)
    N, n = a.shape
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    if n == 1:
        lam_raw = _one_hot(np.zeros(N, dtype=np.int64), n)
        z = np.zeros(N, dtype=np.int64)
        return IntervalResult(np.full(N, STATUS_OPTIMAL, dtype=_STATUS_DTYPE), raw.copy(), raw.copy(), lam_raw, lam_raw.copy(),
                              np.zeros(N, bool), z, z.copy())
    if compiled:
        return _compiled().segment_intervals_of(G, a, allowed, tol)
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
    """:func:`segment_intervals` on validated rows: ``(lam_lo, lam_hi, expert_lo, expert_hi, degenerate, lo, hi)``."""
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
    formula behind :func:`segment_intervals`' ``degenerate`` flag and the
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


def score_of(G, a, lam) -> np.ndarray:
    """Batched score of routing actions (paper Eq. 10) in Gram form.

    .. math::

        \\cos(\\lambda) = \\frac{a^\\top\\lambda}{\\sqrt{\\lambda^\\top G\\lambda}}

    Parameters
    ----------
    G : ndarray, shape (n, n) or (N, n, n)
        Gram of the unit features.
    a : ndarray, shape (n,) or (N, n)
        Dot products with the unit text feature.
    lam : ndarray, shape (n,) or (N, n)
        Convex-combination vectors (any finite values are accepted).

    Returns
    -------
    ndarray, shape (N,)
        The cosines; NaN where the fused feature vanishes
        (:math:`\\lambda^\\top G \\lambda \\le 0`).

    Examples
    --------
    >>> import numpy as np
    >>> score_of(np.eye(2), np.array([0.6, 0.8]), np.array([[1.0, 0.0], [0.5, 0.5]])).round(6)
    array([0.6     , 0.989949])
    """
    G, a, lam = _score_of_iv(G, a, lam)
    return _score(G, a, lam)
