"""Routing weights that realise prescribed target scores.

The oracle's target scores are realised by walking from one routing action
to another (typically from Raw, :math:`\\lambda = e_0`, to the argmax or
argmin point of the candidate's score interval, see
:func:`solvers.intervals.hull_intervals`) until the score of paper Eq. 10
equals the target. Along the segment

.. math::

    \\lambda(t) = (1 - t)\\,\\lambda_{\\mathrm{from}} + t\\,\\lambda_{\\mathrm{to}},
    \\qquad t \\in [0, 1],

the score :math:`\\cos(\\lambda(t)) = N(t)/\\sqrt{Q(t)}` (``N`` linear, ``Q``
quadratic in ``t``, both from the Gram form) is continuous wherever the
fused feature does not vanish, so bisection on ``t`` finds a root of
:math:`\\cos(\\lambda(t)) - \\mathrm{target}` whenever the target lies between
the two endpoint scores. The probability simplex is convex, so every
:math:`\\lambda(t)` is a valid action when both endpoints are.

Examples
--------
>>> import numpy as np
>>> G = np.eye(2)
>>> a = np.array([0.6, 0.8])
>>> res = hit_scores(G, a, np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([0.7]))
>>> round(float(res.value[0]), 12), str(res.status[0])
(0.7, 'hit')
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._validate import check_int, check_real
from ._jit import use_compiled
from .intervals import bilinear_rows, dot_rows, score_rows, validate_gram_batch

__all__ = [
    "RealiseResult",
    "STATUS_ENDPOINT",
    "STATUS_HIT",
    "STATUS_MAX_ITER",
    "hit_points",
    "hit_scores",
]

#: Row status: bisection reached ``|score - target| <= tol``.
STATUS_HIT = "hit"
#: Row status: no point within ``tol`` of the target was found within
#: ``max_iter`` halvings (e.g. the segment passes through the origin, where
#: the score jumps); the closest evaluated point is returned.
STATUS_MAX_ITER = "max_iter"
#: Row status: the target equals an endpoint score (within ``tol``); that
#: endpoint is returned exactly (``t`` is 0 or 1).
STATUS_ENDPOINT = "endpoint"


@dataclass(frozen=True)
class RealiseResult:
    """Result of :func:`hit_scores`.

    Attributes
    ----------
    status : ndarray of str, shape (N,)
        :data:`STATUS_HIT`, :data:`STATUS_ENDPOINT` or :data:`STATUS_MAX_ITER`.
    value : ndarray, shape (N,)
        Achieved score :math:`\\cos(\\lambda(t))`, computed from ``solution``
        exactly as :func:`solvers.intervals.score_of` does.
    solution : ndarray, shape (N, K+1)
        :math:`\\lambda(t)`.
    t : ndarray, shape (N,)
        Position on the segment (0 = ``lam_from``, 1 = ``lam_to``).
    """

    status: np.ndarray
    value: np.ndarray
    solution: np.ndarray
    t: np.ndarray


def _hit_scores_iv(G, a, lam_from, lam_to, target, max_iter, tol):
    G, a, lam_from, lam_to = validate_gram_batch(
        G, a, "a", extra=((lam_from, "lam_from"), (lam_to, "lam_to"))
    )
    N = a.shape[0]
    target = np.asarray(target, dtype=np.float64)
    if target.ndim > 1 or (target.ndim == 1 and target.shape[0] not in (1, N)):
        raise ValueError(f"`target` must be a scalar or have shape ({N},); found {target.shape}")
    target = np.broadcast_to(target, (N,))
    bad = ~np.isfinite(target)
    if bad.any():
        raise ValueError(f"`target` must be finite; row {int(np.argmax(bad))} is not")
    max_iter = check_int(max_iter, "max_iter", low=1)
    tol = check_real(tol, "tol", low=0.0)
    return G, a, lam_from, lam_to, target, max_iter, tol


def _segment_scalars(G, a, lam_from, lam_to, target, tol, compiled=None):
    """The segment's scalars and endpoint scores; the endpoint and target checks of :func:`hit_scores`.

    ``N(t) = n0 + t (n1 - n0)`` and ``Q(t) = q00 (1-t)^2 + 2 q01 t (1-t) +
    q11 t^2`` (fixed-order sums: a row's numbers depend on that row only);
    the endpoint scores are ``n / sqrt(q)`` exactly as ``_score`` computes
    them (NaN where ``q <= 0``).
    """
    n0 = dot_rows(a, lam_from)
    n1 = dot_rows(a, lam_to)
    q00 = bilinear_rows(G, lam_from, lam_from, compiled=compiled)  # (_quad's numbers)
    q11 = bilinear_rows(G, lam_to, lam_to, compiled=compiled)
    s_from = _ratio(n0, q00)
    s_to = _ratio(n1, q11)
    for s, name in ((s_from, "lam_from"), (s_to, "lam_to")):
        bad = np.isnan(s)
        if bad.any():
            raise ValueError(f"`{name}` must give a non-zero fused feature; row {int(np.argmax(bad))} gives 0")
    lo = np.minimum(s_from, s_to) - tol
    hi = np.maximum(s_from, s_to) + tol
    bad = (target < lo) | (target > hi)
    if bad.any():
        r = int(np.argmax(bad))
        raise ValueError(
            f"`target` must lie between the endpoint scores; row {r} has target {float(target[r])!r} "
            f"outside [{float(s_from[r])!r}, {float(s_to[r])!r}]"
        )
    return n0, n1, q00, q11, s_from, s_to


def _ratio(num, quad):
    """``num / sqrt(quad)`` where ``quad > 0``, else NaN (the arithmetic of ``intervals._rows._score``)."""
    out = np.full(num.shape, np.nan)
    ok = quad > 0
    out[ok] = num[ok] / np.sqrt(quad[ok])
    return out


def hit_scores(G, a, lam_from, lam_to, target, *, max_iter=200, tol=1e-13,
               compiled: bool | None = None) -> RealiseResult:
    """Find points on segments of actions whose scores equal given targets.

    For every row, bisection on :math:`t \\in [0, 1]` for

    .. math::

        \\cos(\\lambda(t)) = \\frac{a^\\top\\lambda(t)}
        {\\sqrt{\\lambda(t)^\\top G\\,\\lambda(t)}} = \\mathrm{target},\\qquad
        \\lambda(t) = (1-t)\\lambda_{\\mathrm{from}} + t\\lambda_{\\mathrm{to}}

    (paper Eq. 10), given that the target lies between the endpoint scores
    (either orientation). The score along the segment is evaluated from the
    scalars :math:`a^\\top\\lambda_{\\mathrm{from}}`,
    :math:`a^\\top\\lambda_{\\mathrm{to}}` and the three quadratic forms, so
    an iteration costs O(1) per row.

    Parameters
    ----------
    G : ndarray, shape (n, n) or (N, n, n)
        Gram of the unit features.
    a : ndarray, shape (n,) or (N, n)
        Dot products with the unit text feature.
    lam_from, lam_to : ndarray, shape (n,) or (N, n)
        Segment endpoints (points of the probability simplex for routing
        actions; any vectors with non-zero fused features are accepted).
    target : float or ndarray, shape (N,)
        Scores to hit; each must lie in the closed interval spanned by the
        two endpoint scores, widened by ``tol``.
    max_iter : int, default 200
        Bisection halvings per row.
    tol : float, default 1e-13
        Stop a row when :math:`|\\cos(\\lambda(t)) - \\mathrm{target}| \\le`
        ``tol``; a target within ``tol`` of an endpoint score returns that
        endpoint exactly.
    compiled : bool or None, default None
        True: the compiled bisection and row kernels
        (:mod:`solvers.realise_compiled`, :mod:`solvers.intervals._compiled`);
        False: the numpy loop; None: by the batch's size
        (:data:`solvers._jit.COMPILED_MIN_SIZE`). The same bits either way
        (``tests/test_realise_compiled.py``).

    Returns
    -------
    RealiseResult

    Raises
    ------
    ValueError
        If a target is outside the endpoint scores or an endpoint's fused
        feature is 0.

    Examples
    --------
    >>> import numpy as np
    >>> G = np.array([[1.0, 0.5], [0.5, 1.0]])
    >>> a = np.array([0.2, 0.7])
    >>> e0, e1 = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    >>> res = hit_scores(G, a, e1, e0, np.array([0.5]))      # decreasing orientation
    >>> round(float(res.value[0]), 12), bool(0 < res.t[0] < 1)
    (0.5, True)
    >>> res = hit_scores(G, a, e0, e1, np.array([0.2]))      # target = start score
    >>> str(res.status[0]), float(res.t[0])
    ('endpoint', 0.0)
    """
    G, a, lam_from, lam_to, target, max_iter, tol = _hit_scores_iv(G, a, lam_from, lam_to, target, max_iter, tol)
    t, lam, status = _hit_core(G, a, lam_from, lam_to, target, max_iter, tol, compiled)
    return RealiseResult(status=status, value=score_rows(G, a, lam, compiled=compiled), solution=lam, t=t)


def hit_points(G, a, lam_from, lam_to, target, *, max_iter=200, tol=1e-13,
               compiled: bool | None = None) -> np.ndarray:
    """:func:`hit_scores`' ``solution`` for inputs already validated (the oracle's fast path).

    ``G`` [N, n, n] and ``a`` [N, n] must be float64 arrays that passed the
    checks of :func:`solvers.intervals.hull_intervals` (finite, symmetric,
    positive diagonal); the endpoints and targets are still checked (a
    target outside the endpoint scores raises as in :func:`hit_scores`).
    The same numbers as ``hit_scores(...).solution``, bit for bit, without
    re-validating ``G`` and without scoring the result (``compiled`` as there).
    """
    N = a.shape[0]
    target = np.broadcast_to(np.asarray(target, dtype=np.float64), (N,))
    return _hit_core(G, a, np.asarray(lam_from, dtype=np.float64), np.asarray(lam_to, dtype=np.float64),
                     target, max_iter, tol, compiled)[1]


def _hit_core(G, a, lam_from, lam_to, target, max_iter, tol, compiled=None):
    """Bisection of :func:`hit_scores` on checked arrays: ``(t, lam, status)``.

    ``compiled``: the bisection runs :func:`solvers.realise_compiled.bisect_rows`
    (None: from the ``"realise"`` threshold of :data:`solvers._jit.COMPILED_MIN_SIZE`,
    in bisected rows) or the vectorised numpy loop below; the quadratic forms
    and scores likewise (threshold ``"intervals"``). The same bits either way.
    """
    N = a.shape[0]
    n0, n1, q00, q11, s_from, s_to = _segment_scalars(G, a, lam_from, lam_to, target, tol, compiled)
    q01 = bilinear_rows(G, lam_from, lam_to, compiled=compiled)

    status = np.full(N, STATUS_MAX_ITER, dtype="<U8")
    t = np.zeros(N)
    at_from = np.abs(s_from - target) <= tol
    at_to = ~at_from & (np.abs(s_to - target) <= tol)
    status[at_from | at_to] = STATUS_ENDPOINT
    t[at_to] = 1.0

    rows = np.flatnonzero(~(at_from | at_to))
    if rows.size:
        sign = np.where(s_to[rows] >= s_from[rows], 1.0, -1.0)  # sign * (cos - target) rises with t
        tg, r0, r1 = target[rows], n0[rows], n1[rows]
        p00, p01, p11 = q00[rows], q01[rows], q11[rows]
        t_lo = np.zeros(rows.size)
        t_hi = np.ones(rows.size)
        best_t = np.where(np.abs(s_from[rows] - tg) <= np.abs(s_to[rows] - tg), 0.0, 1.0)
        best_err = np.minimum(np.abs(s_from[rows] - tg), np.abs(s_to[rows] - tg))
        if use_compiled(compiled, "realise", rows.size):  # the same operations row by row, compiled: the same bits
            from solvers.realise_compiled import bisect_rows  # numba: imported when the compiled loop first runs

            bisect_rows(sign, tg, r0, r1, p00, p01, p11, best_t, best_err, int(max_iter), float(tol))
            t[rows] = best_t
            status[rows] = np.where(best_err <= tol, STATUS_HIT, STATUS_MAX_ITER)
            return _hit_end(t, lam_from, lam_to, at_from, at_to, status)
        # bisection on the rows still live only (a finished row leaves the
        # arrays; every operation is element-wise, so the numbers are those
        # of the whole-batch loop)
        idx = np.arange(rows.size)
        cur_t, cur_err = best_t.copy(), best_err.copy()
        for _ in range(max_iter):
            if idx.size == 0:
                break
            mid = 0.5 * (t_lo + t_hi)
            collapsed = (mid <= t_lo) | (mid >= t_hi)  # no float left between the ends
            quad = p00 * (1.0 - mid) ** 2 + 2.0 * p01 * mid * (1.0 - mid) + p11 * mid**2
            with np.errstate(divide="ignore", invalid="ignore"):
                score = ((1.0 - mid) * r0 + mid * r1) / np.sqrt(quad)
            score = np.where(quad > 0, score, np.nan)
            g = sign * (score - tg)
            err = np.abs(score - tg)
            closer = err < cur_err
            cur_t = np.where(closer, mid, cur_t)
            cur_err = np.where(closer, err, cur_err)
            up = g >= 0
            t_hi = np.where(up, mid, t_hi)
            t_lo = np.where(~up, mid, t_lo)
            done = (err <= tol) | collapsed
            if done.any():
                best_t[idx[done]] = cur_t[done]
                best_err[idx[done]] = cur_err[done]
                keep = ~done
                idx = idx[keep]
                t_lo, t_hi, cur_t, cur_err = t_lo[keep], t_hi[keep], cur_t[keep], cur_err[keep]
                sign, tg, r0, r1, p00, p01, p11 = (x[keep] for x in (sign, tg, r0, r1, p00, p01, p11))
        best_t[idx] = cur_t
        best_err[idx] = cur_err
        t[rows] = best_t
        status[rows] = np.where(best_err <= tol, STATUS_HIT, STATUS_MAX_ITER)
    return _hit_end(t, lam_from, lam_to, at_from, at_to, status)


def _hit_end(t, lam_from, lam_to, at_from, at_to, status):
    lam = (1.0 - t)[:, None] * lam_from + t[:, None] * lam_to
    lam[at_from] = lam_from[at_from]
    lam[at_to] = lam_to[at_to]
    return t, lam, status
