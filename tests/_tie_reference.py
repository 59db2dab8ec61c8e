"""An independent reference for the tie worlds (issue 20 §3): the best NDCG@k over every reachable ranking, with
exact ties anywhere (exact arithmetic) or only between candidates at one shared stored feature (what any
floating-point realisation can keep through a re-scoring from the features).

Branch and bound over full rankings, top down; reachability by the greedy of ``tests.test_degenerate._best_ndcg``
(each item takes the largest score it may, ``(v, s)`` standing for ``v - s * eps``), extended by *robust points*:
a candidate at one stored feature (Raw or one expert alone: its fused feature is that feature exactly) scores the
feature's cosine, and ties another candidate exactly only when both sit at bitwise the same feature (the same
bytes), the lower index first. Anywhere else in its interval a candidate's score ties nothing: its interval is
open there.
"""

from __future__ import annotations

import math

import numpy as np


def _options(piece, state, y, robust):
    """The states candidate ``y`` may take after ``state`` (the largest first is enough, see the module notes)."""
    v, lev, prev, cls = state
    lo, hi, points = piece
    out = []
    if not robust:
        cap = lev if y > prev else lev + 1
        if hi < v:
            out.append((hi, 0, y, None))
        elif (cap == 0 and v >= lo) or (cap > 0 and v > lo):
            out.append((v, cap, y, None))
        return out
    for r, c in points:
        if r < v or (r == v and lev == 0 and cls == c and y > prev):
            out.append((r, 0, y, c))
    if lo < hi:  # the open interval (lo, hi): strictly below the ceiling, tied with nothing
        if hi < v:
            out.append((hi, 1, y, None))
        elif lo < v:
            out.append((v, lev + 1, y, None))
    if not out:
        return out
    top = max((o[0], -o[1]) for o in out)
    return [o for o in out if (o[0], -o[1]) == top]  # several only for points of equal value, other bytes


def best_ndcg(pieces, gain, *, k=10, robust=False, floor=-math.inf):
    """The best NDCG@k over the reachable full rankings (NaN without a positive gain; ``-inf`` when no ranking
    beats ``floor``, which only prunes: ``best_ndcg(..., floor=b) > b`` says whether some ranking beats ``b``).

    ``pieces``: per candidate ``(lo, hi, points)``, the closed interval of its reachable scores and its robust
    points ``[(score, key)]`` (``key``: the stored feature's bytes). ``robust=False``: every score of
    ``[lo, hi]`` may tie, ties by index (the search's model); ``robust=True``: ties only between equal keys.
    """
    n = len(pieces)
    m = min(k, n)
    gain = np.asarray(gain, np.float64)
    disc = 1.0 / np.log2(np.arange(m) + 2.0)
    idcg = float(np.sort(gain)[::-1][:m] @ disc)
    if idcg == 0:
        return float("nan")
    best = [floor * idcg if math.isfinite(floor) else -math.inf]
    by_gain = sorted(range(n), key=lambda j: (-gain[j], j))

    def rest_bound(placed, p):
        left = [gain[j] for j in by_gain if not placed >> j & 1]
        return sum(g * d for g, d in zip(left, disc[p:]))

    def dfs(p, placed, state, value):
        if p == n:
            best[0] = max(best[0], value)
            return
        if value + rest_bound(placed, p) <= best[0] + 1e-15:
            return
        for y in by_gain:
            if placed >> y & 1:
                continue
            for nxt in _options(pieces[y], state, y, robust):
                dfs(p + 1, placed | 1 << y, nxt, value + (gain[y] * disc[p] if p < m else 0.0))

    start = best[0]
    dfs(0, 0, (math.inf, 0, -1, None), 0.0)
    return best[0] / idcg if best[0] > start else -math.inf
