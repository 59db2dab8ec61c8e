""":func:`~solvers.topk.separation_targets` over many samples at once, for the common case.

Issue 12 §2: the oracle's realisation called ``separation_targets`` once per
sample (a Python loop over 6,377 samples on ``paper-test``). When a sample's
list has no tight pair (every :math:`h_{a_p} - l_y > 0` for ``y`` below
``a_p``) no step is forced, every step weight is 1 and the construction of
``separation_targets`` reduces to

.. math::

    \\delta^\\star = \\min\\Big(\\min_{p<q<m} \\frac{h_{a_p} - l_{a_q}}{q - p},\\
        \\min_{p<m} \\frac{h_{a_p} - U}{m - p}\\Big),\\qquad
    U = \\max_{j \\text{ unlisted}} l_j,

    L_p = \\max\\big(\\max_{p<q<m} l_{a_q} + \\delta (q - p),\\ U + \\delta (m - p)\\big),

with :math:`\\delta = \\text{fraction}\\cdot\\delta^\\star` (0 when
:math:`\\delta^\\star = \\infty`), and the same top-down clipping. Rounding
is monotone, so ``min_j fl((h - l_j) / s) = fl((h - max_j l_j) / s)`` and
``max_j fl(l_j + c) = fl(max_j l_j + c)``: the unlisted items enter through
``U`` alone and every number equals the per-sample function's, bit for bit.

Samples this does not cover are returned as not done, for the per-sample
function: a tight or unreachable list (some difference ``<= 0``: forced
steps or the error message), an empty list, and any sample where a value
compared by ``min``/``max`` is a zero (``max(-0.0, 0.0)`` depends on the
operand order and numpy's SIMD loops order them differently from Python's
``max``, so signed zeros are left to the original code).
"""

from __future__ import annotations

import numpy as np

from solvers.ragged import ragged_rows

__all__ = ["separation_batch"]


def separation_batch(lo, hi, preferred, offsets, order, order_offsets, samples, *, k: int = 10,
                     fraction: float = 0.5):
    """Targets of ``separation_targets(lo_s, hi_s, order_s, preferred=pref_s, k=k)`` for many samples.

    Parameters
    ----------
    lo, hi, preferred : ndarray float64 [n_rows]
        Score boxes and preferred scores of every row (validated: finite,
        ``lo <= hi``).
    offsets : ndarray int64 [n+1]
        Sample ``s`` owns rows ``offsets[s]:offsets[s+1]``.
    order, order_offsets : ndarray int64
        Sample ``s``'s list (local indices, ``min(k, n_s)`` of them) is
        ``order[order_offsets[s]:order_offsets[s+1]]``.
    samples : ndarray int64 [S]
        The samples to do.

    Returns
    -------
    done : ndarray bool [S]
        The sample was handled here (no tight pair, no zero compared).
    targets : ndarray float64 [n_rows]
        ``preferred`` with the rows of the done samples replaced by their
        targets (``SeparationResult.solution``).
    margin : ndarray float64 [S]
        ``SeparationResult.max_margin`` of the done samples (NaN elsewhere).
    """
    samples = np.asarray(samples, dtype=np.int64)
    targets = np.array(preferred, dtype=np.float64, copy=True)
    S = samples.size
    margin = np.full(S, np.nan)
    if S == 0:
        return np.zeros(0, dtype=bool), targets, margin
    start = offsets[samples]
    n_s = offsets[samples + 1] - start
    m_s = order_offsets[samples + 1] - order_offsets[samples]
    M = int(m_s.max())
    ok = (m_s > 0) & (m_s == np.minimum(k, n_s))
    if M == 0:
        return np.zeros(S, dtype=bool), targets, margin
    pos = np.arange(M)
    valid = pos[None, :] < m_s[:, None]
    o_idx = np.where(valid, order_offsets[samples][:, None] + pos[None, :], 0)
    rows_a = np.where(valid, start[:, None] + order[np.minimum(o_idx, max(order.size - 1, 0))], 0)
    lo_a, hi_a, pref_a = lo[rows_a], hi[rows_a], preferred[rows_a]
    # unlisted rows of these samples and their largest lo
    sub_rows, sub_off = ragged_rows(offsets, samples)
    listed = np.zeros(lo.size, dtype=bool)
    listed[rows_a[valid]] = True
    un_mask = ~listed[sub_rows]
    has_un = n_s > m_s
    lo_un = np.where(un_mask, lo[sub_rows], -np.inf)
    U = np.full(S, -np.inf)
    nonempty = n_s > 0
    if sub_rows.size:
        U[nonempty] = np.maximum.reduceat(lo_un, sub_off[:-1][nonempty])
    zero = np.zeros(S, dtype=bool)
    if sub_rows.size:
        z = (lo[sub_rows] == 0) | (hi[sub_rows] == 0) | (preferred[sub_rows] == 0)
        zero[nonempty] = np.logical_or.reduceat(z, sub_off[:-1][nonempty])
    # the ratios of the free margin; a difference <= 0 (tight or unreachable) leaves the sample out
    gap = pos[None, :] - pos[:, None]  # q - p
    pair = valid[:, :, None] & valid[:, None, :] & (gap > 0)[None]
    with np.errstate(invalid="ignore", divide="ignore"):
        hl = hi_a[:, :, None] - lo_a[:, None, :]
        hu = hi_a - U[:, None]
        ok &= ~np.any(pair & ~(hl > 0), axis=(1, 2))
        un_ok = valid & has_un[:, None]
        ok &= ~np.any(un_ok & ~(hu > 0), axis=1)
        r_ll = np.where(pair, hl / gap.astype(np.float64)[None], np.inf).min(axis=(1, 2))
        steps_u = (m_s[:, None] - pos[None, :]).astype(np.float64)  # m - p
        r_u = np.where(un_ok, hu / steps_u, np.inf).min(axis=1)
    free = np.minimum(r_ll, r_u)
    zero |= free == 0
    delta = np.where(np.isfinite(free), fraction * free, 0.0)
    # L[p] = max(max_{q>p} lo_{a_q} + delta (q - p), U + delta (m - p))
    low = np.where(pair, lo_a[:, None, :] + delta[:, None, None] * gap.astype(np.float64)[None], -np.inf)
    L = low.max(axis=2)
    L = np.where(un_ok, np.maximum(L, U[:, None] + delta[:, None] * steps_u), L)
    zero |= np.any(valid & (L == 0), axis=1)
    # top down
    t_a = np.zeros((S, M))
    prev = np.full(S, np.inf)
    for p in range(M):
        v = valid[:, p]
        li, hi_i, pi, Lp = lo_a[:, p], hi_a[:, p], pref_a[:, p], L[:, p]
        bottom = np.minimum(np.maximum(li, Lp), hi_i)
        if p == 0:
            top = np.maximum(hi_i, bottom)
        else:
            cap = prev - delta
            zero |= v & (cap == 0)
            top = np.maximum(np.minimum(hi_i, cap), bottom)
        t = np.minimum(np.maximum(pi, bottom), top)
        zero |= v & ((bottom == 0) | (top == 0) | (t == 0))
        t_a[:, p] = t
        prev = np.where(v, t, prev)
    done = ok & ~zero
    # unlisted rows: clip(pref, lo, max(min(hi, prev - delta), lo))
    cap_s = prev - delta
    sample_of = np.repeat(np.arange(S), n_s)
    rows_u = sub_rows[un_mask]
    s_u = sample_of[un_mask]
    cap_u = np.maximum(np.minimum(hi[rows_u], cap_s[s_u]), lo[rows_u])
    t_u = np.clip(preferred[rows_u], lo[rows_u], cap_u)
    bad_u = (cap_s[s_u] == 0) | (cap_u == 0) | (t_u == 0)
    if bad_u.any():
        done &= ~(np.bincount(s_u, weights=bad_u, minlength=S) > 0)
    keep_u = done[s_u]
    targets[rows_u[keep_u]] = t_u[keep_u]
    keep_a = valid & done[:, None]
    targets[rows_a[keep_a]] = t_a[keep_a]
    margin[done] = free[done]
    return done, targets, margin
