"""cvxpy + Clarabel reference solutions for the convex sub-problems.

These are slow, independent references for the fast batched kernels in
:mod:`solvers.projections` and :mod:`solvers.intervals`; tests compare the
*objective values* (weights are not unique when features are duplicated or
linearly dependent).

All problems are stated on the sufficient statistics of one candidate
(paper Eqs. 9-10): the Gram ``G`` of its unit features and the dot products
``a`` (or ``b``) with the unit text feature. A factor ``V`` with
:math:`V^\\top V = G` comes from the eigendecomposition of ``G`` with the
eigenvalues clipped at 0, so singular Grams (duplicate features, feature
dimension ``D < K + 1``) work; :math:`\\|V\\lambda\\| = \\|F(\\lambda)\\|` for
every :math:`\\lambda`.

Clarabel runs with tight tolerances (:data:`CLARABEL_SETTINGS`); the status
returned is cvxpy's (``"optimal"`` or ``"optimal_inaccurate"`` when Clarabel
stops at its reduced tolerances).

Examples
--------
>>> import numpy as np
>>> res = cvx_project_capped_simplex(np.array([2.0, 0.0]))
>>> res.status, round(float(res.value), 8)
('optimal', 1.0)
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CLARABEL_SETTINGS",
    "ConvexCheckResult",
    "cvx_max_score",
    "cvx_min_norm_hull",
    "cvx_nnls_gram",
    "cvx_project_capped_simplex",
    "gram_factor",
]

#: Clarabel options used by every reference: gap and feasibility tolerances
#: near machine precision (Clarabel falls back to its ``reduced_tol_*`` and
#: reports ``optimal_inaccurate`` when it cannot reach them).
CLARABEL_SETTINGS = {
    "tol_gap_abs": 1e-12,
    "tol_gap_rel": 1e-12,
    "tol_feas": 1e-12,
    "tol_ktratio": 1e-10,
    "max_iter": 500,
}


@dataclass(frozen=True)
class ConvexCheckResult:
    """Result of a cvxpy + Clarabel reference solve.

    Attributes
    ----------
    status : str
        cvxpy's status string (``"optimal"``, ``"optimal_inaccurate"``, ...).
    value : float or ndarray
        Optimal objective value (one per row for the stacked projection).
    solution : ndarray
        Optimal point (weights ``w`` or coefficients ``lam``); not unique in
        general, compare ``value`` instead.
    """

    status: str
    value: float | np.ndarray
    solution: np.ndarray


def gram_factor(G: np.ndarray) -> np.ndarray:
    """Square factor ``V`` with ``V.T @ V == G`` (eigenvalues clipped at 0).

    .. math::

        G = Q \\operatorname{diag}(\\mu) Q^\\top,\\qquad
        V = \\operatorname{diag}(\\sqrt{\\max(\\mu, 0)})\\, Q^\\top .

    Parameters
    ----------
    G : ndarray, shape (n, n)
        Symmetric positive semi-definite matrix.

    Returns
    -------
    ndarray, shape (n, n)
    """
    G = _square_symmetric(G, "G")
    mu, Q = np.linalg.eigh(0.5 * (G + G.T))
    return np.sqrt(np.clip(mu, 0.0, None))[:, None] * Q.T


def _square_symmetric(G, name: str) -> np.ndarray:
    G = np.asarray(G, dtype=np.float64)
    if G.ndim != 2 or G.shape[0] != G.shape[1]:
        raise ValueError(f"`{name}` must be a square matrix (n, n); found shape {G.shape}")
    if not np.all(np.isfinite(G)):
        raise ValueError(f"`{name}` must be finite")
    return G


def _vector(x, name: str, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (n,):
        raise ValueError(f"`{name}` must have shape ({n},); found {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"`{name}` must be finite")
    return x


def _allowed_mask(allowed, n: int) -> np.ndarray:
    if allowed is None:
        return np.ones(n, dtype=bool)
    allowed = np.asarray(allowed)
    if allowed.dtype != bool:
        raise TypeError(f"`allowed` must be a boolean mask; found dtype {allowed.dtype}")
    if allowed.shape != (n,):
        raise ValueError(f"`allowed` must have shape ({n},); found {allowed.shape}")
    if not allowed.any():
        raise ValueError("`allowed` must allow at least one vertex; found none")
    return allowed


def _solve(problem, variable) -> tuple[str, np.ndarray]:
    import cvxpy as cp  # start-up: cvxpy (seconds to import) only when a reference solve runs

    with warnings.catch_warnings():
        # "Solution may be inaccurate": reported through the status instead
        warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
        problem.solve(solver=cp.CLARABEL, **CLARABEL_SETTINGS)
    sol = variable.value
    if sol is None:
        sol = np.full(variable.shape, np.nan)
    return str(problem.status), np.asarray(sol, dtype=np.float64)


def _gram_problem_iv(G, b, allowed, b_name: str):
    G = _square_symmetric(G, "G")
    n = G.shape[0]
    b = _vector(b, b_name, n)
    allowed = _allowed_mask(allowed, n)
    return G, b, allowed


def _cvx_project_capped_simplex_iv(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim not in (1, 2) or x.shape[-1] == 0:
        raise ValueError(f"`x` must have shape (K,) or (M, K) with K >= 1; found {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("`x` must be finite")
    return x


def cvx_project_capped_simplex(x) -> ConvexCheckResult:
    """Reference Euclidean projection onto the capped simplex (paper Eq. 9).

    .. math::

        \\min_w \\|w - x\\|_2^2 \\quad \\text{s.t.}\\quad w \\ge 0,\\
        \\textstyle\\sum_e w_e \\le 1 .

    Parameters
    ----------
    x : ndarray, shape (K,) or (M, K)
        Point(s) to project. ``M`` rows are independent problems solved as one
        stacked (separable) conic program; use rows of similar scale, since
        Clarabel's gap tolerance applies to the summed objective. Rows with
        :math:`\\max_e |x_e| < 1` are rescaled to unit size internally.

    Returns
    -------
    ConvexCheckResult
        ``value``: the squared distance per row (0-d array for a 1-D ``x``),
        ``solution``: the projection, same shape as ``x``.

    Examples
    --------
    >>> import numpy as np
    >>> res = cvx_project_capped_simplex(np.array([[0.5, 0.5, 0.5], [-1.0, 0.2, 0.3]]))
    >>> np.round(res.solution, 6) + 0.0
    array([[0.333333, 0.333333, 0.333333],
           [0.      , 0.2     , 0.3     ]])
    """
    import cvxpy as cp  # start-up: cvxpy (seconds to import) only when a reference solve runs

    x = _cvx_project_capped_simplex_iv(x)
    x2 = np.atleast_2d(x)
    # Rows with max|x| = c < 1 are solved in the scaled variable u = w / c
    # (min ||u - x/c||^2, u >= 0, sum u <= 1/c: same minimiser, an O(1)
    # problem for Clarabel). Since w = 0 is feasible, the minimiser has
    # ||w - x|| <= ||x||, so sum u <= 2 K; the bound 1/c can therefore be
    # replaced by min(1/c, 2 K + 1) without changing the minimiser (Clarabel
    # fails on bounds ~1e12). The quadratic is expanded (constant ||x||^2
    # dropped) so huge rows stay well scaled too.
    k = x2.shape[1]
    c = np.abs(x2).max(axis=1)
    c = np.where((c > 0) & (c < 1), c, 1.0)
    y = x2 / c[:, None]
    u = cp.Variable(x2.shape)
    problem = cp.Problem(
        cp.Minimize(cp.sum_squares(u) - 2 * cp.sum(cp.multiply(y, u))),
        [u >= 0, cp.sum(u, axis=1) <= np.minimum(1.0 / c, 2.0 * k + 1.0)],
    )
    status, sol = _solve(problem, u)
    sol = sol * c[:, None]
    value = np.sum((sol - x2) ** 2, axis=1)
    if x.ndim == 1:
        return ConvexCheckResult(status=status, value=value[0], solution=sol[0])
    return ConvexCheckResult(status=status, value=value, solution=sol)


def cvx_nnls_gram(G, b, *, allowed=None) -> ConvexCheckResult:
    """Reference non-negative least squares in Gram form.

    .. math::

        \\min_{\\lambda \\ge 0,\\ \\lambda_i = 0\\ (i \\notin \\mathcal{A})}
        \\lambda^\\top G \\lambda - 2 b^\\top \\lambda + 1
        = \\|V\\lambda - t\\|_2^2 \\quad (V^\\top t = b,\\ \\|t\\| = 1),

    with the quadratic written as :math:`\\|V\\lambda\\|^2` for the clipped
    eigen-factor ``V`` (:func:`gram_factor`).

    Parameters
    ----------
    G : ndarray, shape (n, n)
        Gram matrix (positive semi-definite).
    b : ndarray, shape (n,)
        Linear term.
    allowed : ndarray of bool, shape (n,), optional
        Coefficients allowed to be non-zero (default: all).

    Returns
    -------
    ConvexCheckResult
        ``value`` = the optimal objective, ``solution`` = :math:`\\lambda`.

    Examples
    --------
    >>> import numpy as np
    >>> res = cvx_nnls_gram(np.eye(2), np.array([0.6, -0.8]))
    >>> round(float(res.value), 8), np.round(res.solution, 6) + 0.0
    (0.64, array([0.6, 0. ]))
    """
    import cvxpy as cp  # start-up: cvxpy (seconds to import) only when a reference solve runs

    G, b, allowed = _gram_problem_iv(G, b, allowed, "b")
    V = gram_factor(G)
    lam = cp.Variable(G.shape[0])
    cons = [lam >= 0]
    if not allowed.all():
        cons.append(lam[np.flatnonzero(~allowed)] == 0)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(V @ lam) - 2 * b @ lam + 1), cons)
    status, sol = _solve(problem, lam)
    return ConvexCheckResult(status=status, value=float(problem.value), solution=sol)


def cvx_max_score(G, a, *, allowed=None) -> ConvexCheckResult:
    """Reference largest score over the cone of the allowed features (SOCP).

    .. math::

        \\max_{\\lambda} a^\\top \\lambda \\quad \\text{s.t.}\\quad
        \\|V\\lambda\\|_2 \\le 1,\\ \\lambda \\ge 0,\\
        \\lambda_i = 0\\ (i \\notin \\mathcal{A}) .

    Where some allowed vertex cosine :math:`a_i / \\sqrt{G_{ii}}` is positive
    the value is the largest score :math:`\\max \\cos(F(\\lambda), T)` over the
    probability simplex (paper Eq. 10), i.e. the norm of the projection of
    ``T`` onto the cone; elsewhere the value is 0 (attained at
    :math:`\\lambda = 0`) and says nothing about the score.

    Parameters
    ----------
    G : ndarray, shape (n, n)
        Gram matrix of the features.
    a : ndarray, shape (n,)
        Dot products of the features with the unit text feature.
    allowed : ndarray of bool, shape (n,), optional
        Allowed vertices (default: all).

    Returns
    -------
    ConvexCheckResult
        ``value`` = the optimum, ``solution`` = the maximiser in the cone.

    Examples
    --------
    >>> import numpy as np
    >>> res = cvx_max_score(np.eye(2), np.array([0.6, 0.8]))
    >>> round(float(res.value), 8)
    1.0
    """
    import cvxpy as cp  # start-up: cvxpy (seconds to import) only when a reference solve runs

    G, a, allowed = _gram_problem_iv(G, a, allowed, "a")
    V = gram_factor(G)
    lam = cp.Variable(G.shape[0])
    cons = [cp.norm(V @ lam, 2) <= 1, lam >= 0]
    if not allowed.all():
        cons.append(lam[np.flatnonzero(~allowed)] == 0)
    problem = cp.Problem(cp.Maximize(a @ lam), cons)
    status, sol = _solve(problem, lam)
    return ConvexCheckResult(status=status, value=float(problem.value), solution=sol)


def cvx_min_norm_hull(G, *, allowed=None) -> ConvexCheckResult:
    """Reference distance from the origin to the convex hull of the features.

    .. math::

        \\min_{\\lambda \\ge 0,\\ \\mathbf 1^\\top\\lambda = 1,\\
        \\lambda_i = 0\\ (i \\notin \\mathcal{A})} \\|V\\lambda\\|_2 ,

    which is 0 iff the origin lies in the hull of the allowed vertices (then
    the fused feature of paper Eq. 9 vanishes somewhere on the action set and
    its cosine is undefined there).

    Parameters
    ----------
    G : ndarray, shape (n, n)
        Gram matrix of the features.
    allowed : ndarray of bool, shape (n,), optional
        Allowed vertices (default: all).

    Returns
    -------
    ConvexCheckResult
        ``value`` = the distance (not squared), ``solution`` = the minimiser.

    Examples
    --------
    >>> import numpy as np
    >>> res = cvx_min_norm_hull(np.array([[1.0, 0.0], [0.0, 1.0]]))
    >>> round(float(res.value), 6)
    0.707107
    """
    import cvxpy as cp  # start-up: cvxpy (seconds to import) only when a reference solve runs

    G = _square_symmetric(G, "G")
    allowed = _allowed_mask(allowed, G.shape[0])
    V = gram_factor(G)
    lam = cp.Variable(G.shape[0])
    cons = [lam >= 0, cp.sum(lam) == 1]
    if not allowed.all():
        cons.append(lam[np.flatnonzero(~allowed)] == 0)
    problem = cp.Problem(cp.Minimize(cp.norm(V @ lam, 2)), cons)
    status, sol = _solve(problem, lam)
    return ConvexCheckResult(status=status, value=float(problem.value), solution=sol)
