"""Target scores that realise a reachable top list with a common margin.

The construction of the reachability theorem's sufficiency proof
(``docs/theory/exact-oracle.md``): unforced steps get a common margin
:math:`\\delta`, steps forced by a tight pair get equal scores, and the
preferred scores (Raw) are kept wherever they fit.
"""

from __future__ import annotations

import math

import numpy as np

from solvers._validate import as_vector, check_int, score_box
from solvers.topk.reachability import _chain
from solvers.topk.results import SeparationResult

__all__ = ["separation_targets"]


def _separation_targets_iv(lo, hi, order, preferred, k, fraction):
    lo, hi = score_box(lo, hi)
    n = lo.size
    k = check_int(k, "k", low=1)
    try:
        o = np.asarray(order)
    except (TypeError, ValueError):
        raise TypeError(f"`order` must be a 1-D integer array; found {type(order).__name__}") from None
    if o.ndim != 1 or not (np.issubdtype(o.dtype, np.integer) or o.size == 0):
        raise ValueError(f"`order` must be a 1-D integer array; found dtype {o.dtype}, shape {o.shape}")
    o = o.astype(np.int64)
    if o.size != min(k, n):
        raise ValueError(f"`order` must have min(k, n) = {min(k, n)} entries; found {o.size}")
    bad = np.flatnonzero((o < 0) | (o >= n))
    if bad.size:
        raise ValueError(f"`order` entries must be in [0, {n}); found {o[bad[0]]} at row {bad[0]}")
    if np.unique(o).size != o.size:
        raise ValueError("`order` must not repeat an index")
    if preferred is None:
        pref = 0.5 * (lo + hi)
    else:
        pref = as_vector(preferred, "preferred", n)
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float, np.floating, np.integer)):
        raise TypeError(f"`fraction` must be a real number; found {type(fraction).__name__}")
    if not 0.0 < float(fraction) <= 1.0:
        raise ValueError(f"`fraction` must be in (0, 1]; found {fraction}")
    return lo, hi, o, pref, k, float(fraction)


def separation_targets(lo, hi, order, *, preferred=None, k: int = 10, fraction: float = 0.5) -> SeparationResult:
    """Target scores realising ``order`` as the top list, with a common margin.

    With ``a = order`` (``m = min(k, n)`` entries) and every unlisted item at
    position ``m``, a step is *forced* when it lies inside a tight pair
    (:math:`h_{a_p} = l_y` for ``y`` later; all items between then score
    exactly :math:`h_{a_p}`), and :math:`S_{xy}` counts the unforced steps
    from ``x`` down to ``y``. The widest common margin of the unforced steps
    is

    .. math::

        \\delta^\\star_{\\text{free}} = \\min_{x \\text{ above } y,\\ S_{xy} > 0}
            \\frac{h_x - l_y}{S_{xy}},

    which is :math:`\\min_{p<q} (h_{a_p} - l_{a_q}) / (q - p)` (unlisted: the
    largest :math:`l_j`) when nothing is tied. With
    :math:`\\delta = \\text{fraction} \\cdot \\delta^\\star_{\\text{free}}`
    the targets are assigned top down,

    .. math::

        t_{a_p} = \\mathrm{clip}\\big(\\pi_{a_p},\\ [\\max(l_{a_p}, L_p),\\
            \\min(h_{a_p}, t_{a_{p-1}} - \\delta w_{p-1})]\\big), \\quad
        L_p = \\max_{y \\text{ below } a_p} (l_y + \\delta S_{a_p y}),

    and :math:`t_j = \\mathrm{clip}(\\pi_j, [l_j, \\min(h_j, t_{a_{m-1}} -
    \\delta w_j)])` for unlisted ``j``, where :math:`\\pi` is ``preferred`` and ``w``
    a step's weight (0 forced, 1 otherwise). The slack ``1 - fraction`` lets
    ``preferred`` (the Raw scores) stay wherever it already fits.

    Parameters
    ----------
    lo, hi : array_like, shape (n,)
    order : array_like of int, shape (min(k, n),)
        A reachable top list (e.g. :attr:`TopKResult.order`).
    preferred : array_like, shape (n,), optional
        Scores to keep where feasible; default the interval midpoints.
    k : int, default 10
    fraction : float in (0, 1], default 0.5

    Returns
    -------
    SeparationResult
        ``solution`` (targets), ``value`` (:math:`\\delta`), ``max_margin``
        (:math:`\\delta^\\star` over all steps: 0 when a step is forced),
        ``free_margin``, ``n_forced`` and ``status``.

    Raises
    ------
    ValueError
        When ``order`` is not reachable (the theorem of the module notes).
    """
    lo, hi, a, pref, k, fraction = _separation_targets_iv(lo, hi, order, preferred, k, fraction)
    n, m = lo.size, a.size
    if m == 0:
        return SeparationResult("separated", 0.0, pref.copy(), math.inf, math.inf, 0)
    un, hl, hu, forced, fu, error = _chain(lo, hi, a)
    if error is not None:
        raise ValueError(f"`order` is not reachable: {error}")
    upper = np.triu(np.ones((m, m), dtype=bool), 1)
    w = (~forced).astype(np.float64)
    cum = np.zeros(m)
    np.cumsum(w, out=cum[1:])  # cum[q] - cum[p] = S between a_p and a_q
    s_ll = cum[None, :] - cum[:, None]
    s_lu = (cum[-1] - cum)[:, None] + (~fu).astype(np.float64)[None, :]
    ratios = []
    sel = upper & (s_ll > 0)
    if np.any(sel):
        ratios.append(np.min(hl[sel] / s_ll[sel]))
    if un.size and np.any(s_lu > 0):
        sel_u = s_lu > 0
        ratios.append(np.min(hu[sel_u] / s_lu[sel_u]))
    free = float(min(ratios)) if ratios else math.inf
    n_forced = int(forced.sum() + fu.sum())
    max_margin = 0.0 if n_forced else free
    delta = fraction * free if math.isfinite(free) else 0.0
    t = pref.copy()
    # L[p] = max over items y below a_p of lo_y + delta * S(a_p, y)
    low_l = np.where(upper, lo[a][None, :] + delta * s_ll, -np.inf)
    L = low_l.max(axis=1) if m > 1 else np.full(1, -np.inf)
    if un.size:
        L = np.maximum(L, np.max(lo[un][None, :] + delta * s_lu, axis=1))
    prev = math.inf
    for p in range(m):
        i = a[p]
        # bottom <= top in exact arithmetic; on a rounding clash keep the
        # lower bound (it holds the exact tie values) and stay in the box
        bottom = min(max(lo[i], L[p]), hi[i])
        top = max(min(hi[i], prev - delta * w[p - 1]) if p else hi[i], bottom)
        t[i] = min(max(pref[i], bottom), top)
        prev = t[i]
    if un.size:
        cap = np.maximum(np.minimum(hi[un], prev - delta * (~fu)), lo[un])
        t[un] = np.clip(pref[un], lo[un], cap)
    realised = np.lexsort((np.arange(n), -t))[:m]
    if not np.array_equal(realised, a):
        status = "not_separated"
    else:
        status = "tied" if n_forced else "separated"
    return SeparationResult(status, delta, t, max_margin, free, n_forced)
