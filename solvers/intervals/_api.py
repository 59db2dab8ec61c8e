"""The public entry points of :mod:`solvers.intervals`: input checks, then the numpy reference or the compiled twin.

Each public function validates its input (one ``_<fn>_iv`` helper each),
chooses the path (``compiled``: True, False or None, by the number of rows
from :data:`solvers._jit.COMPILED_MIN_SIZE`, entry ``"intervals"``) and
runs :mod:`solvers.intervals._reference` or :mod:`solvers.intervals._compiled`
on the checked arrays. The two give the same bits, so the choice changes no
number.
"""

from __future__ import annotations

import numpy as np

from solvers._jit import use_compiled
from solvers._validate import check_int, check_real
from solvers.intervals import _reference
from solvers.intervals._reference import _nnls_core
from solvers.intervals._result import IntervalResult, NNLSResult
from solvers.intervals._rows import _bilinear, _gram_checks, _score

__all__ = ["hull_intervals", "nnls_gram_batch", "score_of", "segment_intervals"]


def _compiled():
    """:mod:`solvers.intervals._compiled`, imported on first use (it imports numba: start-up cost)."""
    from solvers.intervals import _compiled  # numba: imported when a compiled path first runs

    return _compiled


def _use_compiled(compiled, G, a) -> bool:
    """Whether ``compiled`` (True, False or None: by the rows of ``G`` and ``a``) runs the numba kernels."""
    rows = max(np.shape(G)[0] if np.ndim(G) == 3 else 1, np.shape(a)[0] if np.ndim(a) == 2 else 1)
    return use_compiled(compiled, "intervals", rows)


# ----------------------------------------------------------------------------
# input validation


def validate_gram_batch(G, a, a_name: str, extra=(), compiled: bool = False):
    """Validate and broadcast ``G`` ([n, n] or [N, n, n]), ``a`` ([n] or [N, n]).

    ``extra`` holds more ``(array, name)`` pairs with shape [n] or [N, n];
    all are broadcast to a common number of rows ``N``. ``compiled``: check
    ``G`` in one compiled pass (:func:`solvers.intervals._compiled.gram_checks`,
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
    G, b = validate_gram_batch(G, b, "b")
    N, n = b.shape
    allowed = _allowed_batch(allowed, N, n, raw_required=False)
    return G, b, allowed, _check_max_iter(max_iter, n), _check_tol(tol)


def _check_tol(tol) -> float:
    return check_real(tol, "tol", low=0.0)


def _check_max_iter(max_iter, n) -> int:
    """``max_iter`` as an int (``None``: 10 n, Lawson-Hanson's usual bound)."""
    return check_int(10 * n if max_iter is None else max_iter, "max_iter", low=1)


def _hull_intervals_iv(G, a, allowed, tol, max_iter, checked=False, compiled=False):
    G, a = (G, a) if checked else validate_gram_batch(G, a, "a", compiled=compiled)
    N, n = a.shape
    allowed = _allowed_batch(allowed, N, n, raw_required=True)
    return G, a, allowed, _check_tol(tol), _check_max_iter(max_iter, n)


def _segment_intervals_iv(G, a, allowed, tol, checked=False, compiled=False):
    G, a = (G, a) if checked else validate_gram_batch(G, a, "a", compiled=compiled)
    N, n = a.shape
    allowed = _allowed_batch(allowed, N, n, raw_required=True)
    return G, a, allowed, _check_tol(tol)


def _score_of_iv(G, a, lam):
    return validate_gram_batch(G, a, "a", extra=((lam, "lam"),))


# ----------------------------------------------------------------------------
# the public entry points


def hull_intervals(G, a, *, allowed=None, tol=1e-6, max_iter=None, _checked=False,
                   compiled: bool | None = None) -> IntervalResult:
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
    compiled : bool or None, default None
        True: the per-row numba kernel
        (:func:`solvers.intervals._compiled.hull_rows`); False: the numpy
        reference (:func:`solvers.intervals._reference.hull_intervals_of`),
        the same numbers bit for bit (``tests/test_intervals_compiled.py``);
        None: compiled from the ``"intervals"`` threshold of
        :data:`solvers._jit.COMPILED_MIN_SIZE` (16,384 rows).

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
    compiled = _use_compiled(compiled, G, a)
    G, a, allowed, tol, max_iter = _hull_intervals_iv(G, a, allowed, tol, max_iter, _checked, compiled)
    if compiled:
        return _compiled().hull_intervals_of(G, a, allowed, tol, max_iter)
    return _reference.hull_intervals_of(G, a, allowed, tol, max_iter)


def segment_intervals(G, a, *, allowed=None, tol=1e-6, _checked=False,
                      compiled: bool | None = None) -> IntervalResult:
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
    _checked, compiled
        As in :func:`hull_intervals`
        (:func:`solvers.intervals._compiled.segment_rows`).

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
    compiled = _use_compiled(compiled, G, a)
    G, a, allowed, tol = _segment_intervals_iv(G, a, allowed, tol, _checked, compiled)
    if a.shape[1] == 1:  # Raw alone: both paths
        return _reference.segment_raw_only(G, a)
    if compiled:
        return _compiled().segment_intervals_of(G, a, allowed, tol)
    return _reference.segment_intervals_of(G, a, allowed, tol)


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


# ----------------------------------------------------------------------------
# checked rows (realisation and the oracle's final scores)


def score_rows(G: np.ndarray, a: np.ndarray, lam: np.ndarray, *, compiled: bool | None = None) -> np.ndarray:
    """:func:`score_of` on checked arrays (``G`` [N, n, n], ``a`` and ``lam`` [N, n]), without the checks.

    ``compiled``: the compiled row kernel (None: from the ``"intervals"``
    threshold of :data:`solvers._jit.COMPILED_MIN_SIZE`, in rows), else the
    reference :func:`solvers.intervals._rows._score`; the same bits.
    """
    if use_compiled(compiled, "intervals", lam.shape[0]):
        return _compiled().score_rows(*(np.ascontiguousarray(x, dtype=np.float64) for x in (G, a, lam)))
    return _score(G, a, lam)


def bilinear_rows(G: np.ndarray, x: np.ndarray, y: np.ndarray, *, compiled: bool | None = None) -> np.ndarray:
    """Row-wise ``y @ G @ x`` in the fixed order of :func:`solvers.intervals._rows._bilinear` (``compiled`` as in
    :func:`score_rows`; the same bits)."""
    if use_compiled(compiled, "intervals", x.shape[0]):
        return _compiled().bilinear_rows(*(np.ascontiguousarray(v, dtype=np.float64) for v in (G, x, y)))
    return _bilinear(G, x, y)
