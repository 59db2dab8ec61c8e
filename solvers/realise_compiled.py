"""Compiled bisection of :func:`solvers.realise.hit_scores` (numba; imported only when a compiled path runs).

Row by row, the operations of ``solvers.realise._hit_core``'s vectorised
loop in the same order (``x ** 2`` written ``x * x``, which numpy's square
is), so the results are the same bits; no fast-math (:data:`solvers._jit.NJIT_ROWS`).
"""

from __future__ import annotations

import numba
import numpy as np

from solvers._jit import NJIT_ROWS


@numba.njit(**NJIT_ROWS)
def bisect_rows(sign, tg, r0, r1, p00, p01, p11, best_t, best_err, max_iter, tol):
    """Bisect every row in place: ``best_t`` / ``best_err`` enter as the better endpoint and leave as the hit."""
    for i in range(tg.size):
        t_lo, t_hi = 0.0, 1.0
        cur_t, cur_err = best_t[i], best_err[i]
        for _ in range(max_iter):
            mid = 0.5 * (t_lo + t_hi)
            collapsed = (mid <= t_lo) or (mid >= t_hi)
            om = 1.0 - mid
            quad = p00[i] * (om * om) + 2.0 * p01[i] * mid * om + p11[i] * (mid * mid)
            if quad > 0:
                score = (om * r0[i] + mid * r1[i]) / np.sqrt(quad)
            else:
                score = np.nan
            g = sign[i] * (score - tg[i])
            err = abs(score - tg[i])
            if err < cur_err:
                cur_t, cur_err = mid, err
            if g >= 0:
                t_hi = mid
            else:
                t_lo = mid
            if err <= tol or collapsed:
                break
        best_t[i] = cur_t
        best_err[i] = cur_err
