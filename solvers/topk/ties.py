"""The exact top-k search when interval ends tie (``h_x = l_y``).

Then the pairwise search of :mod:`solvers.topk.search` solves a relaxation
(its value bounds the optimum). :func:`_shrink` gives a restriction (every
tight pair becomes a strict domination), and :class:`_TieSearch` follows the
exact chain condition of :mod:`solvers.topk.reachability` with a state
machine, stopping once it reaches the relaxation's value. The state and why
it is exact: ``docs/theory/exact-oracle.md`` ("Ties").
"""

from __future__ import annotations

import math

import numpy as np

from solvers.topk.bounds import _SAME, _bound, _complete, _first, _prunes

__all__ = []


#: Depth down to which the tie search orders children by their bound.
_TIE_SORT_DEPTH = 4


def _shrink(lo: np.ndarray, hi: np.ndarray):
    """Intervals shrunk by a quarter of the smallest positive gap.

    The gap is over the differences ``hi_x - lo_y`` (all ``x, y``) and the
    widths; a tight pair ``hi_x = lo_y`` (``x`` not zero-width) becomes a
    strict domination, and no other order relation changes. Zero-width
    intervals stay as they are.
    """
    diff = np.abs(hi[:, None] - lo[None, :])
    eps = 0.25 * float(np.min(diff[diff > 0])) if np.any(diff > 0) else 0.0
    wide = hi > lo
    lo2, hi2 = lo.copy(), hi.copy()
    lo2[wide] += eps
    hi2[wide] -= eps
    hi2 = np.maximum(hi2, lo2)
    return lo2, hi2


class _TieSearch:
    """Branch and bound following the exact chain condition (ties present)."""

    def __init__(self, lo, hi, cand, gains, pred, fill, m, disc, max_nodes, ub, incumbent=None):
        self.ub = ub - _SAME  # a value this high is optimal (ub bounds the optimum)
        self.incumbent = incumbent
        self.lo, self.hi = lo.tolist(), hi.tolist()
        self.orig = cand.tolist()
        self.g, self.pred, self.fill = gains, pred, fill
        self.m, self.disc, self.max_nodes = m, disc, max_nodes
        self.nc = len(gains)
        self.full = (1 << self.nc) - 1
        self.positive = sum(1 << j for j, gj in enumerate(gains) if gj > 0.0)
        self.lo_desc = np.lexsort((np.arange(lo.size), -lo)).tolist()

    def _step(self, v, f, last, placed, j):
        """Place local ``j`` after state (v, f, last); None if not allowed.

        Returns (v2, f2, pending): the new ceiling and whether an unplaced
        item's lower end equals it (the last item then matters).
        """
        lo, hi = self.lo, self.hi
        y = self.orig[j]
        hy = hi[y]
        if hy < v:
            v2, f2 = hy, False
        else:
            v2, f2 = v, f or last > y
        ly = lo[y]
        if v2 < ly or (v2 == ly and f2):
            return None
        pending = False
        for z in self.lo_desc:
            lz = lo[z]
            if lz < v2:
                break
            if z == y or (placed >> z) & 1:
                continue
            if lz > v2 or f2 or y > z:
                return None  # z can no longer end below the list
            pending = True
        return v2, f2, pending

    def _greedy(self):
        g, disc, orig = self.g, self.disc, self.orig
        mask, placed, val, path = 0, 0, 0.0, []
        v, f, last = math.inf, False, -1
        for pos in range(self.m):
            if not (self.positive & ~mask):
                break
            rem = self.full & ~mask
            r, step = rem, None
            while r:
                low = r & -r
                r ^= low
                j = low.bit_length() - 1
                if self.pred[j] & rem:
                    continue
                step = self._step(v, f, last, placed, j)
                if step is not None:
                    break
            if step is None:  # cannot happen from an alive state; complete instead
                break
            v, f, _ = step
            last = orig[j]
            path.append(j)
            mask |= 1 << j
            placed |= 1 << orig[j]
            val += g[j] * disc[pos]
        return val, _complete(path, mask, self.fill, self.m)

    def run(self):
        g, pred, disc, m, orig = self.g, self.pred, self.disc, self.m, self.orig
        full, positive, max_nodes = self.full, self.positive, self.max_nodes
        step_fn = self._step
        all_slots = (1 << m) - 1
        ub = self.ub
        best_val, best = self._greedy()
        if self.incumbent is not None:
            inc_val = 0.0
            for p, j in enumerate(self.incumbent):
                inc_val += g[j] * disc[p]
            if inc_val > best_val:
                best_val, best = inc_val, list(self.incumbent)
        memo: dict = {}
        path = [0] * m
        nodes = 0
        stopped = False

        def dfs(pos, mask, placed, val, v, f, last, key, checked):
            nonlocal best_val, best, nodes, stopped, done
            nodes += 1
            if nodes > max_nodes:
                stopped = True
                return
            rem = full & ~mask
            rem_pos = positive & rem
            if pos == m or not rem_pos:
                if val > best_val:
                    best_val, best = val, _complete(path[:pos], mask, self.fill, self.m)
                    if best_val >= ub:
                        stopped = done = True
                return
            prev = memo.get(key)
            if prev is not None and prev >= val:
                return
            memo[key] = val
            if not checked and _prunes(g, pred, disc, m, pos, rem, rem_pos, val, best_val, all_slots):
                return
            children = []
            q = rem
            while q:
                low = q & -q
                q ^= low
                j = low.bit_length() - 1
                if pred[j] & rem:
                    continue
                step = step_fn(v, f, last, placed, j)
                if step is None:
                    continue
                rem2 = rem ^ low
                val2 = val + g[j] * disc[pos]
                # near the root, visit children by decreasing bound; deeper,
                # in gain order with the bound checked just before the visit
                if pos < _TIE_SORT_DEPTH:
                    cb = _bound(g, pred, disc, pos + 1, rem2, positive & rem2, val2, all_slots)
                else:
                    cb = -j
                children.append((cb, j, val2, rem2, step))
            children.sort(key=_first, reverse=True)
            sort = pos < _TIE_SORT_DEPTH
            for cb, j, val2, rem2, (v2, f2, pending) in children:
                if sort and cb <= best_val:
                    break
                mask2 = mask | (1 << j)
                y = orig[j]
                path[pos] = j
                dfs(pos + 1, mask2, placed | (1 << y), val2, v2, f2, y, (mask2, y) if pending else mask2, sort)
                if stopped:
                    return

        done = False
        if best_val < ub:
            dfs(0, 0, 0, 0.0, math.inf, False, -1, 0, False)
        return best, nodes, stopped and not done
