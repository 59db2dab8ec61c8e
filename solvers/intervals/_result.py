"""The results and constants of :mod:`solvers.intervals`, shared by the numpy reference and the compiled twin."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["IntervalResult", "NNLSResult", "STATUS_MAX_ITER", "STATUS_OPTIMAL"]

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
