"""Exact top-k search over interval scores, its references, and target scores.

The combinatorial core of the oracle. A sample has ``n`` candidates;
candidate ``i`` can reach any score :math:`t_i \\in [l_i, h_i]` independently
of the others (the interval of its action set, paper Eqs. 9-10) and has gain
:math:`g_i \\ge 0` (its IoU). A score vector ranks the candidates by score,
descending, ties broken by candidate index (earlier first), i.e. by the key
:math:`(-t_i, i)`. With discounts :math:`d_p = 1 / \\log_2(p + 2)` the
search solves

.. math::

    \\max_{t \\in \\prod_i [l_i, h_i]} \\ \\mathrm{DCG@k}(t)
    = \\max_{a \\in \\mathcal R} \\sum_{p=0}^{m-1} g_{a_p} d_p ,
    \\qquad m = \\min(k, n),

where :math:`\\mathcal R` is the set of *reachable* top lists
:math:`a = (a_0, \\dots, a_{m-1})`: those that are the first ``m`` entries of
the ranking of some ``t`` in the box. Dividing by IDCG@k gives the exact
NDCG@k oracle value of the sample (the metric of the paper's Sec.
"Implementation details"; the paper's oracle optimises the LambdaNDCG@10
surrogate of Eq. 15 instead, whose value is a lower bound of this one).

Reachability
------------
Write :math:`U` for the unlisted items and put every :math:`j \\in U` at
position ``m``. Call a pair (earlier ``x`` at position ``p``, later ``y`` at
position ``q > p``) *tight* when :math:`h_x = l_y`.

**Theorem.** ``a`` is reachable iff for every earlier ``x = a_p`` and later
``y`` (``y = a_q``, ``q > p``, or ``y`` unlisted):

1. :math:`h_x > l_y`, or
2. :math:`h_x = l_y` and the indices increase along the list from ``x`` to
   ``y``: :math:`a_p < a_{p+1} < \\dots < a_{m-1} < y` when ``y`` is unlisted,
   :math:`a_p < a_{p+1} < \\dots < a_q` otherwise.

*Necessity.* :math:`h_x < l_y` gives :math:`t_x < t_y`: ``y`` ranks first.
If :math:`h_x = l_y = c`, every item ``r`` ranked between them has
:math:`c \\ge t_x \\ge t_r \\ge t_y \\ge c`, so all of them score exactly
``c`` and are ordered by index: the indices increase.

*Sufficiency.* Call a step (between consecutive list positions ``r`` and
``r + 1``, or between ``a_{m-1}`` and an unlisted ``j``) *forced* when it lies
inside a tight pair, and give it weight :math:`w = 0`; every other step has
:math:`w = 1`. Let :math:`S_{xy}` be the number of unforced steps from ``x``
down to ``y``. A tight pair has :math:`S_{xy} = 0`; a pair with
:math:`h_x > l_y` and :math:`S_{xy} > 0` bounds the common margin

.. math::

    \\delta^\\star = \\min_{x \\text{ above } y,\\ S_{xy} > 0}
        \\frac{h_x - l_y}{S_{xy}} > 0 .

For :math:`0 < \\delta \\le \\delta^\\star` put, top down,
:math:`t_{a_p} = \\min_{r \\le p} (h_{a_r} - \\delta S_{a_r a_p})` and
:math:`t_j = l_j` for unlisted ``j``. Each :math:`t_{a_p} \\le h_{a_p}`
(``r = p``) and :math:`t_{a_p} \\ge l_{a_p}` by the definition of
:math:`\\delta^\\star`; consecutive scores drop by at least :math:`\\delta` across an
unforced step and are equal across a forced one, where the index increases
by condition 2, so the key :math:`(-t, i)` orders the list as ``a``, and every
unlisted ``j`` ends below :math:`a_{m-1}` the same way. This is the
construction of :func:`separation_targets` (with Raw kept where it fits).

*No ties.* When no listed item's upper end equals another item's lower end,
condition 2 never applies, and the theorem reads: every listed item can rank
above every later or unlisted item, where ``x`` *can rank above* ``y`` iff
:math:`h_x > l_y`, or :math:`h_x = l_y` and :math:`x < y`. Equivalently, with
``y`` *dominating* ``x`` iff :math:`l_y > h_x`, or :math:`l_y = h_x` and
:math:`y < x` (a strict partial order: irreflexive, antisymmetric and
transitive), ``a`` is reachable iff each listed item's dominators are all
listed before it. Domination is necessary in every case; with ties the
pairwise condition alone is *not* sufficient: for
``[l, h] = [0, 1], [1, 2], [0.5, 1.5]`` (items 0, 1, 2) the list ``(0, 2)``
passes every pairwise test, but ``t_0 <= 1 <= t_1`` forces item 2 between
them to score exactly 1, and the tie-break then ranks it after item 1.

Search
------
:func:`solve_top_k` is a depth-first branch and bound over positions, with
the rules below. *Why they compose:* let :math:`L^\\star` be the optimal
list that is lexicographically largest in the per-position keys
:math:`(g_{a_p}, -\\mathrm{rank}(a_p))` (rank: place in the gain order).
Rules of the first kind (bound, pull-up, sinking zeros, obligations,
useless zeros) drop a prefix only when every completion of it is beaten
strictly by some reachable list (or by the incumbent), so no prefix of an
optimal list is lost. Rules of the second kind (exchange, last position,
canonical order) keep, at each prefix of :math:`L^\\star`, its next item:
otherwise the move in the rule's argument gives a list at least as good
and lexicographically larger. Their choice depends on the set placed and
the last item only, so the memo drops a set reached again with an equal
value only when the last item is the same too (then both continue alike),
and with a strictly lower value in any case. By induction over the
positions, :math:`L^\\star` or a list as good is found.

* *Pruning.* An item with at least ``m`` dominators never enters the top
  ``m``; the dominators of the remaining *candidates* are candidates
  (domination is transitive), so the search runs over them only, as Python
  ``int`` bitmasks in gain order.
* *Bound.* The release-time relaxation: an item with ``r`` unplaced
  dominators cannot sit before position ``pos + r``; gains by decreasing
  size on the earliest free slot at or after their release solve it
  exactly (:func:`_bound`). Children are visited by decreasing bound.
* *Memo.* The future of a state depends only on the set placed (its size is
  the position): a set reached again with a lower prefix value (or an equal
  one and the same last item) is pruned.
* *Exchange rule.* Let ``y`` be an available item (every dominator placed)
  with :math:`g_y \\ge g_u` for every unplaced ``u``: placing ``y`` now is
  optimal. In an optimal completion move ``y`` to the current position
  ``s``, shifting the items in between (or, when ``y`` is not listed, all
  later items, the last one dropping out) down by one. No precedence breaks
  (``y``'s dominators are placed, the others only move down), and the value
  changes by :math:`\\sum_r (g_y - g_{a_r})(d_r - d_{r+1}) \\ge 0` (when the
  last item drops out, by :math:`g_y d_s - g_{a_{m-1}} d_{m-1} -
  \\sum_{r=s}^{m-2} g_{a_r}(d_r - d_{r+1}) \\ge 0`). At the last position
  the available item of largest gain is always the best.
* *Pull-up rule.* Moving a positive item ``y`` placed at ``s`` up to an
  earlier position ``r`` after its last dominator, shifting the items in
  between down, changes the value by
  :math:`\\sum_{r \\le q < s} (g_y - g_{a_q})(d_q - d_{q+1})`; when that is
  positive the prefix is beaten strictly and dropped. (With ``r = s - 1``:
  adjacent items are in decreasing gain order unless the first dominates
  the second.)
* *Zero-gain rules.* A zero-gain item that dominates no unplaced
  positive-gain item is never branched on: in an optimal completion, move
  such an item ``z`` together with the listed items it dominates (all of
  zero gain) to the end of the list, keeping their order; the items that
  move up keep their dominators before them (one dominated by a moved item
  would be dominated by ``z``), and only positive gains move up. Likewise a
  zero-gain item placed before a positive one must dominate it or an item
  in between: otherwise sinking it below the positive item is strictly
  better. Once no positive gain is left, the list is completed by the
  remaining items sorted by :math:`(-l_i, i)` (the ranking of the scores
  :math:`t_j = l_j`, reachable below any reachable prefix).
* *Obligations.* When a positive item ``x`` that dominates no positive or
  useful zero-gain item is placed while an item ``y`` of larger gain is
  available, ``y`` must be listed later: otherwise putting ``y`` in ``x``'s
  place is strictly better (``x`` leaves the list, which only zero-gain
  filler items it dominates could object to, and those are refilled). A
  prefix owing more items than there are free positions is dropped.
* *Canonical order.* Adjacent items of equal gain (zero gains included)
  where the first does not dominate the second are taken in gain-order
  rank order (swapping them changes nothing but the canonical key).

*Ties.* When some candidate's :math:`h` equals another item's :math:`l`, the
pairwise search above solves a relaxation, whose value bounds the optimum.
If its list satisfies the exact chain condition (checked with the theorem)
it is optimal. Otherwise the same search on the intervals shrunk by a
quarter of the smallest positive gap (tight pairs become strict
dominations; every list reachable there is reachable here) gives a
reachable list, optimal when it reaches the bound. Otherwise an exact
search follows the chains from that incumbent with a state machine,
stopping as soon as it reaches the relaxation's value (within ``1e-13``).
Its state: the
highest score the last placed item can take is :math:`(v, f)` with
:math:`v` the least upper end of the placed set and ``f`` a flag "strictly
below ``v``" (set by a step to a smaller index at the same ceiling); item
``y`` can come next iff the new ceiling reaches :math:`l_y`, and the state
is alive iff every unplaced ``z`` can still end below the last item ``x``:
:math:`v > l_z`, or :math:`v = l_z`, ``f`` unset and :math:`x < z`. The
future then depends on the last item too while some unplaced :math:`l_z`
equals ``v``, and the memo key includes it. The exchange, pull-up,
zero-gain, obligation and canonical rules are not used there (moving items
changes which steps are tight); bound and memo are.

Performance
-----------
Pure Python on ``int`` bitmasks. CPU time per sample on seeded realistic
instances (``tests/test_exact_ranking.py::realistic_instance``: n about 84,
up to 200; widths 0.005-0.05; 1-2 relevant items, a few partial, about 12 %
tiny overlaps; 2000 samples), all certified, on a shared 2-core Xeon (the
ranges span its load): mean 0.21-0.38 ms, median 0.18-0.32, max 1.0-1.6;
17 nodes on average (max 196). Most of it is numpy preprocessing. Wide
intervals (widths 0.05-0.3, 500 samples): mean 2.2-3.6 ms, median 0.9-1.5,
max 32-55 ms; 212 nodes on average (max 4525). n = 200 with 40 % tiny
positive gains: mean 39 ms, max 0.25 s.

Many exact ties (interval ends rounded to a grid) can need the exact tie
search, which has few rules and can be slow: narrow instances rounded to a
0.005 grid cost 0.5-0.7 ms on average, but wide ones rounded to 0.02 cost
75-80 ms on average with 4 of 60 not certified within ``max_nodes = 1e5``
(one not within 3e6 nodes, 10 s), and are then returned with status
``"node_limit"``. Interval ends from the NNLS are continuous; they tie only
for duplicated or frozen candidates.

References: :func:`milp_top_k` (``scipy.optimize.milp`` / HiGHS, with
score variables and big-M ordering constraints for the ties) and
:func:`brute_force_top_k` (every permutation, the theorem's condition).

Examples
--------
>>> import numpy as np
>>> lo = np.array([0.5, 0.0, 0.0])
>>> hi = np.array([0.6, 0.4, 0.55])
>>> res = solve_top_k(lo, hi, np.array([0.0, 1.0, 0.6]), k=2)
>>> res.status, res.order.tolist(), round(res.value, 6)
('optimal', [0, 1], 0.63093)
>>> sep = separation_targets(lo, hi, res.order, k=2)
>>> bool(sep.solution[0] > sep.solution[1] > sep.solution[2])
True
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import lru_cache
from numbers import Integral

import numpy as np

__all__ = [
    "SeparationResult",
    "TopKBatchResult",
    "TopKResult",
    "brute_force_top_k",
    "milp_top_k",
    "separation_targets",
    "solve_top_k",
    "solve_top_k_batch",
]

#: Largest ``n`` :func:`brute_force_top_k` accepts (8! = 40320 permutations).
BRUTE_FORCE_MAX_N = 8

#: A move of the list counts as strictly better only above this gain
#: (rounding of a sum of a few products of numbers <= 1 is far below it).
_STRICT = 1e-12

#: A list within this of an upper bound of the optimum counts as optimal
#: (the bound and the list's value are sums of at most k products <= 1).
_SAME = 1e-13

#: Depth down to which the tie search orders children by their bound.
_TIE_SORT_DEPTH = 4


# --------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TopKResult:
    """Best reachable top-k list of one sample.

    Attributes
    ----------
    status : str
        ``"optimal"`` (certified), or ``"node_limit"`` (the search stopped at
        ``max_nodes``; ``order`` is the best list found, reachable, and
        ``value`` a lower bound of the optimum).
    value : float
        DCG@k of ``order``: :math:`\\sum_p g_{a_p} / \\log_2(p + 2)`.
    order : ndarray of int64, shape (min(k, n),)
        The top list, candidate indices of the sample.
    n_nodes : int
        Search nodes visited (:func:`milp_top_k`: 1; :func:`brute_force_top_k`:
        permutations checked).
    """

    status: str
    value: float
    order: np.ndarray
    n_nodes: int

    @property
    def solution(self) -> np.ndarray:
        """Alias of ``order`` (the family's common field name)."""
        return self.order


@dataclass(frozen=True, eq=False)
class TopKBatchResult:
    """Best reachable top-k lists of many samples (ragged).

    Attributes
    ----------
    status : ndarray of str, shape (n_samples,)
        Per-sample :attr:`TopKResult.status`.
    value : ndarray of float64, shape (n_samples,)
        Per-sample best DCG@k.
    order_offsets : ndarray of int64, shape (n_samples + 1,)
        Sample ``s`` owns ``order[order_offsets[s]:order_offsets[s + 1]]``.
    order : ndarray of int64
        Concatenated top lists, indices local to each sample.
    n_nodes : ndarray of int64, shape (n_samples,)
    """

    status: np.ndarray
    value: np.ndarray
    order_offsets: np.ndarray
    order: np.ndarray
    n_nodes: np.ndarray

    @property
    def solution(self) -> np.ndarray:
        """Alias of ``order``."""
        return self.order


@dataclass(frozen=True, eq=False)
class SeparationResult:
    """Target scores realising a top list with a common margin.

    Attributes
    ----------
    status : str
        ``"separated"`` (every step has margin ``value`` or more),
        ``"tied"`` (some steps are forced to equal scores by a tight pair,
        see the module notes; the index tie-break orders them), or
        ``"not_separated"`` (floating point could not represent the margin:
        the realised order of ``solution`` differs from ``order``).
    value : float
        The margin :math:`\\delta` used on every unforced step
        (``fraction * free_margin``; 0 when no step constrains it).
    solution : ndarray of float64, shape (n,)
        Target scores, :math:`l_i \\le t_i \\le h_i`.
    max_margin : float
        The widest common margin over *all* steps, :math:`\\delta^\\star`:
        0 when a step is forced to a tie, ``inf`` when nothing needs
        separating (``n <= 1``).
    free_margin : float
        The widest common margin over the unforced steps (equal to
        ``max_margin`` when nothing is tied).
    n_forced : int
        Number of forced (tied) steps, unlisted items' steps included.
    """

    status: str
    value: float
    solution: np.ndarray
    max_margin: float
    free_margin: float
    n_forced: int


# --------------------------------------------------------------------------
# shared pieces
# --------------------------------------------------------------------------


def _discounts(m: int) -> np.ndarray:
    return 1.0 / np.log2(np.arange(m, dtype=np.float64) + 2.0)


def _dcg(gain: np.ndarray, order: np.ndarray) -> float:
    """DCG of ``order``, summed in position order (the same in every solver)."""
    d = _discounts(order.size)
    total = 0.0
    for p in range(order.size):
        total += float(gain[order[p]]) * float(d[p])
    return total


def _dominance(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``D[y, x]``: ``y`` dominates ``x`` (must rank above it in every ranking)."""
    idx = np.arange(lo.size)
    return (lo[:, None] > hi[None, :]) | ((lo[:, None] == hi[None, :]) & (idx[:, None] < idx[None, :]))


def _as_vector(x, name: str, n: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be a 1-D array of real numbers; found {type(x).__name__}") from None
    if arr.ndim != 1:
        raise ValueError(f"`{name}` must be 1-D; found shape {arr.shape}")
    if n is not None and arr.size != n:
        raise ValueError(f"`{name}` must have the length of `lo` ({n}); found {arr.size}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"`{name}` must be finite; found {arr[bad[0]]} at row {bad[0]}")
    return arr


def _check_int(x, name: str, *, low: int) -> int:
    if isinstance(x, bool) or not isinstance(x, Integral):
        raise TypeError(f"`{name}` must be an integer; found {type(x).__name__}")
    if x < low:
        raise ValueError(f"`{name}` must be >= {low}; found {x}")
    return int(x)


def _intervals_iv(lo, hi, gain=None):
    lo = _as_vector(lo, "lo")
    hi = _as_vector(hi, "hi", lo.size)
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        r = bad[0]
        raise ValueError(f"`lo` must be <= `hi`; found lo={lo[r]} > hi={hi[r]} at row {r}")
    if gain is None:
        return lo, hi
    gain = _as_vector(gain, "gain", lo.size)
    bad = np.flatnonzero(gain < 0)
    if bad.size:
        raise ValueError(f"`gain` must be >= 0; found {gain[bad[0]]} at row {bad[0]}")
    return lo, hi, gain


def _masks_from_bool(rows: np.ndarray) -> list[int]:
    """Bitmask (Python int, bit j = column j) of each row of a 2-D bool array."""
    if rows.shape[1] == 0:
        return [0] * rows.shape[0]
    if rows.shape[1] <= 62:
        return (rows.astype(np.int64) @ (np.int64(1) << np.arange(rows.shape[1], dtype=np.int64))).tolist()
    packed = np.packbits(rows, axis=1, bitorder="little")
    return [int.from_bytes(r.tobytes(), "little") for r in packed]


# --------------------------------------------------------------------------
# the search
# --------------------------------------------------------------------------


def _solve_one(lo: np.ndarray, hi: np.ndarray, gain: np.ndarray, k: int, max_nodes: int, *, shrink=True):
    """(status, order, n_nodes) for validated float64 inputs."""
    n = lo.size
    m = min(k, n)
    if m == 0:
        return "optimal", np.zeros(0, dtype=np.int64), 0
    lo_sorted = np.sort(lo)
    right = np.searchsorted(lo_sorted, hi, side="right")
    # strict dominators (lo_y > hi_x) are at most the dominators, and a
    # dominator's strict dominators are strict dominators of x: the items
    # with fewer than m strict dominators hold every candidate and all of
    # their dominators
    sup = np.flatnonzero(n - right < m)
    dom = _dominance(lo[sup], hi[sup])
    keep = dom.sum(axis=0) < m
    cand = sup[keep]
    dom = dom[np.ix_(keep, keep)]
    # local index = rank by gain (descending, ties by index)
    rank = np.lexsort((cand, -gain[cand]))
    cand = cand[rank]
    dc = dom[np.ix_(rank, rank)]
    pred = _masks_from_bool(np.ascontiguousarray(dc.T))  # pred[x]: dominators of x
    gains = gain[cand].tolist()
    disc = _discounts(m).tolist()
    fill = np.lexsort((cand, -lo[cand])).tolist()  # local indices by (-lo, index)
    # a tie: some candidate's upper end equals another item's lower end
    n_equal = right[cand] - np.searchsorted(lo_sorted, hi[cand], side="left")
    succ = _masks_from_bool(dc)  # succ[y]: items y dominates
    local, nodes, stopped = _Search(gains, pred, succ, fill, m, disc, max_nodes).run()
    order = cand[np.asarray(local, dtype=np.int64)].astype(np.int64)
    if np.any(n_equal - (lo[cand] == hi[cand]) > 0) and _chain(lo, hi, order)[-1] is not None:
        # ties: the pairwise search solved a relaxation (its value bounds the
        # optimum) and its list breaks a tight pair
        ub = math.inf if stopped else _dcg(gain, order)
        incumbent = None
        if shrink:
            # a restriction: intervals shrunk by less than any gap forbid
            # every tight pair; its lists are reachable here
            _, lower, more = _solve_one(*_shrink(lo, hi), gain, k, max(max_nodes - nodes, 1), shrink=False)
            nodes += more
            if _dcg(gain, lower) >= ub - _SAME:  # ub is finite: the relaxation was certified
                return "optimal", lower, nodes
            where = {int(c): j for j, c in enumerate(cand)}
            incumbent = [where[int(c)] for c in lower]
        # search the exact chains
        tie = _TieSearch(lo, hi, cand, gains, pred, fill, m, disc, max(max_nodes - nodes, 1), ub, incumbent)
        local, more, stopped = tie.run()
        nodes += more
        order = cand[np.asarray(local, dtype=np.int64)].astype(np.int64)
    return ("node_limit" if stopped else "optimal"), order, nodes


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


class _Search:
    """Branch and bound without ties: precedence = dominators placed first."""

    def __init__(self, gains, pred, succ, fill, m, disc, max_nodes):
        self.g, self.pred, self.succ, self.fill = gains, pred, succ, fill
        self.m, self.disc, self.max_nodes = m, disc, max_nodes
        self.nc = len(gains)
        self.full = (1 << self.nc) - 1
        self.positive = sum(1 << j for j, gj in enumerate(gains) if gj > 0.0)

    def _complete(self, prefix, mask):
        out = list(prefix)
        for j in self.fill:
            if len(out) == self.m:
                break
            if not (mask >> j) & 1:
                out.append(j)
        return out

    def _greedy(self):
        """Available item of largest gain at each step (the incumbent)."""
        g, pred, disc = self.g, self.pred, self.disc
        mask, val, path = 0, 0.0, []
        for pos in range(self.m):
            if not (self.positive & ~mask):
                break
            rem = self.full & ~mask
            r = rem
            while r:
                low = r & -r
                j = low.bit_length() - 1
                if not pred[j] & rem:
                    break
                r ^= low
            path.append(j)
            mask |= 1 << j
            val += g[j] * disc[pos]
        return val, self._complete(path, mask)

    def run(self):
        g, pred, succ, disc, m, nc = self.g, self.pred, self.succ, self.disc, self.m, self.nc
        full, positive, max_nodes = self.full, self.positive, self.max_nodes
        # zero-gain items dominating no positive item are never branched on
        relevant = positive | sum(1 << j for j in range(nc) if not (positive >> j) & 1 and succ[j] & positive)
        # items of strictly larger gain (a prefix of the gain order)
        higher, start = [0] * nc, 0
        for j in range(nc):
            while g[start] > g[j]:
                start += 1
            higher[j] = (1 << start) - 1
        # a positive item that dominates no relevant item can only leave the
        # list without breaking it: it creates obligations (see the notes)
        loose = [bool(g[j] > 0.0 and not succ[j] & relevant) for j in range(nc)]
        all_slots = (1 << m) - 1
        last_pos = m - 1
        ddisc = [disc[r] - disc[r + 1] for r in range(m - 1)]
        best_val, best = -math.inf, None
        memo: dict[int, float] = {}
        memo_last: dict[tuple[int, int], float] = {}
        path = [0] * m
        where = [0] * nc  # position of each placed item
        nodes = 0
        stopped = False

        def dfs(pos, mask, val, pending, owe, avail):
            nonlocal best_val, best, nodes, stopped
            nodes += 1
            if nodes > max_nodes:
                stopped = True
                return
            rem = full & ~mask
            rem_pos = positive & rem
            if pos == m or not rem_pos:
                if val > best_val:
                    best_val, best = val, self._complete(path[:pos], mask)
                return
            if pos:
                x = path[pos - 1]
                g_x, x_bit = g[x], 1 << x
            else:
                x, g_x, x_bit = nc, -1.0, 0
            # memo: a set reached before with a strictly better value, or
            # with as good a value and the same last item (the rules then
            # treat both alike), has nothing better below it
            here = memo.get(mask)
            if here is not None and here > val + _SAME:
                return
            key = (mask, x)
            prev = memo_last.get(key)
            if prev is not None and prev >= val:
                return
            memo_last[key] = val
            if here is None or val > here:
                memo[mask] = val
            top = g[(rem & -rem).bit_length() - 1]
            children = []
            q = avail
            while q:
                low = q & -q
                q ^= low
                j = low.bit_length() - 1
                pj = pred[j]
                gj = g[j]
                if gj > 0.0:
                    if pending & ~pj:
                        continue  # a zero placed earlier would sink below j: strictly better
                    # pull-up: moving j up to position r (after its last dominator)
                    # changes the value by sum_{r'>=r} (g_j - g_{a_r'}) (d_r' - d_r'+1)
                    first = 0
                    d = pj
                    while d:
                        lowd = d & -d
                        d ^= lowd
                        w = where[lowd.bit_length() - 1] + 1
                        if w > first:
                            first = w
                    acc = 0.0
                    r = pos - 1
                    while r >= first:
                        acc += (gj - g[path[r]]) * ddisc[r]
                        if acc > _STRICT:
                            break
                        r -= 1
                    if acc > _STRICT or (gj == g_x and j < x and not pj & x_bit):
                        continue  # (equal gains: adjacent independent items in index order)
                    owe2 = (owe | (avail & higher[j])) if loose[j] else owe
                    owe2 &= ~low
                    if owe2 and owe2.bit_count() > last_pos - pos:
                        continue  # an item passed over for j could no longer be listed
                    child = (j, val + gj * disc[pos], 0, owe2)
                    if gj >= top or pos == last_pos:
                        children = [child]  # exchange rule: the only branch
                        break
                    children.append(child)
                elif succ[j] & rem_pos:
                    if (owe and owe.bit_count() > last_pos - pos) or (g_x == 0.0 and j < x and not pj & x_bit):
                        continue  # (adjacent independent zeros in index order)
                    children.append((j, val, (pending & ~pj) | low, owe))
                    if pos == last_pos:
                        break  # nothing positive fits the last slot: any item ends it
            # children by decreasing bound: good lists early, and the rest pruned
            scored = []
            for c in children:
                rem2 = rem & ~(1 << c[0])
                scored.append((_bound(g, pred, disc, pos + 1, rem2, positive & rem2, c[1], all_slots), c))
            if len(scored) > 1:
                scored.sort(key=_first, reverse=True)
            for cb, (j, v2, p2, o2) in scored:
                if cb <= best_val:
                    break
                path[pos] = j
                where[j] = pos
                dfs(pos + 1, mask | (1 << j), v2, p2, o2, _unlock(j, avail, rem & ~(1 << j)))
                if stopped:
                    return

        relevant_succ = [succ[j] & relevant for j in range(nc)]

        def _unlock(j, avail, rem2):
            """Available relevant items once ``j`` is placed."""
            out = avail & ~(1 << j)
            q = relevant_succ[j] & rem2
            while q:
                low = q & -q
                q ^= low
                if not pred[low.bit_length() - 1] & rem2:
                    out |= low
            return out

        avail0 = sum(1 << j for j in range(nc) if (relevant >> j) & 1 and not pred[j])
        dfs(0, 0, 0.0, 0, 0, avail0)
        if best is None:  # stopped before the first leaf
            best_val, best = self._greedy()
        return best, nodes, stopped


def _first(item):
    return item[0]


def _bound(g, pred, disc, pos, rem, rem_pos, val, all_slots):
    """Admissible bound on the value of any completion of a state.

    The release-time relaxation: an unplaced item with ``r`` unplaced
    dominators cannot sit before position ``pos + r``. Giving each positive
    item, by decreasing gain, the earliest free slot at or after its release
    solves that relaxation exactly (exchange argument: in an optimal
    assignment the largest gain can take the earliest slot it may use,
    swapping with the occupant, who may use the later slot, at no loss since
    the discounts decrease; then recurse on the other items and slots).
    """
    free = all_slots >> pos << pos
    b, q = val, rem_pos
    while q and free:
        low = q & -q
        q ^= low
        j = low.bit_length() - 1
        release = pos + (pred[j] & rem).bit_count()
        f = free >> release
        if f:
            slot = release + (f & -f).bit_length() - 1
            free ^= 1 << slot
            b += g[j] * disc[slot]
    return b


def _prunes(g, pred, disc, m, pos, rem, rem_pos, val, best_val, all_slots):
    """Whether no completion of the state can beat ``best_val``.

    First the cheap bound (largest remaining gains on the remaining slots,
    precedence ignored), then :func:`_bound`.
    """
    b, r, q = val, pos, rem_pos
    while q and r < m:
        low = q & -q
        b += g[low.bit_length() - 1] * disc[r]
        r += 1
        q ^= low
    return b <= best_val or _bound(g, pred, disc, pos, rem, rem_pos, val, all_slots) <= best_val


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

    def _complete(self, prefix, mask):
        out = list(prefix)
        for j in self.fill:
            if len(out) == self.m:
                break
            if not (mask >> j) & 1:
                out.append(j)
        return out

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
        return val, self._complete(path, mask)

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
                    best_val, best = val, self._complete(path[:pos], mask)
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


def _solve_top_k_iv(lo, hi, gain, k, max_nodes):
    lo, hi, gain = _intervals_iv(lo, hi, gain)
    k = _check_int(k, "k", low=1)
    max_nodes = _check_int(max_nodes, "max_nodes", low=1)
    return lo, hi, gain, k, max_nodes


def solve_top_k(lo, hi, gain, *, k: int = 10, max_nodes: int = 10_000_000) -> TopKResult:
    """Best DCG@k over the rankings the score intervals allow (exact).

    .. math::

        \\max_{t_i \\in [l_i, h_i]} \\sum_{p=0}^{\\min(k,n)-1}
        \\frac{g_{a_p(t)}}{\\log_2(p + 2)},

    with :math:`a(t)` the ranking of ``t`` (descending, ties by index).
    Branch and bound with pruning, memo and the exchange rules of the
    module notes; certified optimal unless ``max_nodes`` is reached.

    Parameters
    ----------
    lo, hi : array_like, shape (n,)
        Score interval of each candidate, ``lo <= hi``, finite.
    gain : array_like, shape (n,)
        Gains (IoU), ``>= 0``, finite.
    k : int, default 10
        Cut-off of DCG@k.
    max_nodes : int, default 10_000_000
        Search nodes after which the best list found so far is returned
        with status ``"node_limit"``.

    Returns
    -------
    TopKResult
        ``status``, ``value`` (DCG@k of ``order``), ``order`` (the top list,
        length ``min(k, n)``) and ``n_nodes``.

    Examples
    --------
    Item 1 (gain 1.0) needs item 0 (gain 0) above it. Greedy by gain puts
    item 2 (gain 0.6) first and reaches DCG 0.6; the optimum lists item 0
    then item 1, :math:`1 / \\log_2 3 \\approx 0.631`:

    >>> import numpy as np
    >>> res = solve_top_k([0.5, 0.0, 0.0], [0.6, 0.4, 0.55], [0.0, 1.0, 0.6], k=2)
    >>> res.order.tolist(), round(res.value, 4)
    ([0, 1], 0.6309)
    """
    lo, hi, gain, k, max_nodes = _solve_top_k_iv(lo, hi, gain, k, max_nodes)
    status, order, nodes = _solve_one(lo, hi, gain, k, max_nodes)
    return TopKResult(status=status, value=_dcg(gain, order), order=order, n_nodes=nodes)


# --------------------------------------------------------------------------
# batch
# --------------------------------------------------------------------------


def _solve_chunk(lo, hi, gain, offsets, k, max_nodes):
    out = []
    for s in range(offsets.size - 1):
        r0, r1 = offsets[s], offsets[s + 1]
        g = gain[r0:r1]
        status, order, nodes = _solve_one(lo[r0:r1], hi[r0:r1], g, k, max_nodes)
        out.append((status, _dcg(g, order), order, nodes))
    return out


def _solve_top_k_batch_iv(lo, hi, gain, offsets, k, n_jobs, max_nodes):
    lo, hi, gain = _intervals_iv(lo, hi, gain)
    try:
        off = np.asarray(offsets)
    except (TypeError, ValueError):
        raise TypeError(f"`offsets` must be a 1-D integer array; found {type(offsets).__name__}") from None
    if off.ndim != 1 or off.size == 0 or not np.issubdtype(off.dtype, np.integer):
        raise ValueError(f"`offsets` must be a non-empty 1-D integer array; found dtype {off.dtype}, shape {off.shape}")
    off = off.astype(np.int64)
    if off[0] != 0 or off[-1] != lo.size:
        raise ValueError(f"`offsets` must start at 0 and end at len(lo) = {lo.size}; found {off[0]} and {off[-1]}")
    bad = np.flatnonzero(np.diff(off) < 0)
    if bad.size:
        raise ValueError(f"`offsets` must be non-decreasing; found {off[bad[0]]} > {off[bad[0] + 1]} at row {bad[0]}")
    k = _check_int(k, "k", low=1)
    max_nodes = _check_int(max_nodes, "max_nodes", low=1)
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, Integral) or n_jobs == 0:
        raise ValueError(f"`n_jobs` must be a non-zero integer (joblib's convention); found {n_jobs!r}")
    return lo, hi, gain, off, k, int(n_jobs), max_nodes


def solve_top_k_batch(lo, hi, gain, offsets, *, k: int = 10, n_jobs: int = 1, progress: bool = False,
                      max_nodes: int = 10_000_000) -> TopKBatchResult:
    """:func:`solve_top_k` on every sample of a ragged batch.

    Parameters
    ----------
    lo, hi, gain : array_like, shape (n_pairs,)
        Concatenated per-candidate intervals and gains.
    offsets : array_like of int, shape (n_samples + 1,)
        Sample ``s`` owns rows ``offsets[s]:offsets[s + 1]``; starts at 0,
        non-decreasing, ends at ``n_pairs``.
    k : int, default 10
    n_jobs : int, default 1
        joblib workers over contiguous chunks of samples (``-1``: all
        cores). The result does not depend on it.
    progress : bool, default False
        A tqdm bar on stderr (per chunk).
    max_nodes : int, default 10_000_000
        Per-sample node limit.

    Returns
    -------
    TopKBatchResult
        Per-sample ``status``, ``value`` and ``n_nodes``; the top lists in
        ``order`` (local indices) split by ``order_offsets``.
    """
    lo, hi, gain, off, k, n_jobs, max_nodes = _solve_top_k_batch_iv(lo, hi, gain, offsets, k, n_jobs, max_nodes)
    n_samples = off.size - 1
    from tqdm.auto import tqdm

    if n_jobs == 1:
        bounds = np.linspace(0, n_samples, min(n_samples, 100) + 1).round().astype(np.int64)
    else:
        from joblib import cpu_count

        workers = cpu_count() if n_jobs < 0 else n_jobs
        bounds = np.linspace(0, n_samples, min(n_samples, 8 * workers) + 1).round().astype(np.int64)
    chunks = []
    for c0, c1 in zip(bounds[:-1], bounds[1:]):
        r0, r1 = off[c0], off[c1]
        chunks.append((lo[r0:r1], hi[r0:r1], gain[r0:r1], off[c0:c1 + 1] - r0))
    bar = tqdm(total=len(chunks), desc="top-k search", unit="chunk", disable=not progress, leave=False)
    results = []
    if n_jobs == 1:
        for c in chunks:
            results.append(_solve_chunk(*c, k, max_nodes))
            bar.update(1)
    else:
        from joblib import Parallel, delayed

        par = Parallel(n_jobs=n_jobs, return_as="generator")
        for res in par(delayed(_solve_chunk)(*c, k, max_nodes) for c in chunks):
            results.append(res)
            bar.update(1)
    bar.close()
    flat = [r for chunk in results for r in chunk]
    lengths = np.array([r[2].size for r in flat], dtype=np.int64)
    order_offsets = np.zeros(n_samples + 1, dtype=np.int64)
    np.cumsum(lengths, out=order_offsets[1:])
    order = np.concatenate([r[2] for r in flat]).astype(np.int64) if flat else np.zeros(0, dtype=np.int64)
    return TopKBatchResult(
        status=np.array([r[0] for r in flat], dtype="<U10"),
        value=np.array([r[1] for r in flat], dtype=np.float64),
        order_offsets=order_offsets,
        order=order,
        n_nodes=np.array([r[3] for r in flat], dtype=np.int64),
    )


# --------------------------------------------------------------------------
# references
# --------------------------------------------------------------------------


def _milp_top_k_iv(lo, hi, gain, k):
    lo, hi, gain = _intervals_iv(lo, hi, gain)
    k = _check_int(k, "k", low=1)
    return lo, hi, gain, k


def milp_top_k(lo, hi, gain, *, k: int = 10) -> TopKResult:
    """Reference: the top-k problem as a MILP solved by HiGHS.

    Binaries :math:`x_{ip} = 1` iff item ``i`` is at position ``p < m``:

    .. math::

        \\max \\sum_{i,p} g_i d_p x_{ip} \\quad \\text{s.t.}\\quad
        \\sum_i x_{ip} = 1,\\quad \\sum_p x_{ip} \\le 1,\\quad
        x_{ip} \\le \\sum_{p' < p} x_{yp'} \\ \\ \\forall\\, y \\text{ dominating } i .

    Exact when no item's upper end equals another's lower end. Otherwise the
    items whose interval contains such a tie value get score variables
    :math:`t_i \\in [l_i, h_i]` and, for each ordered pair, a binary
    :math:`z_{ij} \\ge x_{ip} - \\sum_{p' < p} x_{jp'}` (``i`` listed above
    ``j``) with :math:`t_i - t_j \\ge \\eta [i > j] - M (1 - z_{ij})`, where
    :math:`\\eta` is half the smallest positive gap :math:`h_x - l_y` over ``n`` (so
    "strictly above" and ":math:`\\ge \\eta` above" coincide) and
    :math:`M = \\max h - \\min l + \\eta`. This needs :math:`\\eta` well above HiGHS's
    feasibility tolerance (1e-7): use it on well-spaced (e.g. integer)
    endpoints.

    Returns
    -------
    TopKResult
        ``status`` ``"optimal"`` or HiGHS's message; ``value`` recomputed from
        the list; ``n_nodes`` 1.
    """
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_array

    lo, hi, gain, k = _milp_top_k_iv(lo, hi, gain, k)
    n = lo.size
    m = min(k, n)
    if m == 0:
        return TopKResult(status="optimal", value=0.0, order=np.zeros(0, dtype=np.int64), n_nodes=1)
    d = _discounts(m)
    nx = n * m

    def xv(i, p):
        return i * m + p

    # tie-relevant items: intervals containing a value hi_x == lo_y (x != y)
    eq = hi[:, None] == lo[None, :]
    np.fill_diagonal(eq, False)
    tie_vals = np.unique(hi[np.any(eq, axis=1)])
    tied = np.flatnonzero(np.any((lo[:, None] <= tie_vals[None, :]) & (tie_vals[None, :] <= hi[:, None]), axis=1))
    nt = tied.size
    pairs = [(a, b) for a in range(nt) for b in range(nt) if a != b]
    n_var = nx + nt + len(pairs)
    rows, cols, vals, lb, ub = [], [], [], [], []

    def add(entries, low, high):
        r = len(lb)
        for c, v in entries:
            rows.append(r)
            cols.append(c)
            vals.append(v)
        lb.append(low)
        ub.append(high)

    for p in range(m):
        add([(xv(i, p), 1.0) for i in range(n)], 1.0, 1.0)
    for i in range(n):
        add([(xv(i, p), 1.0) for p in range(m)], -np.inf, 1.0)
    dom = _dominance(lo, hi)
    for y, i in zip(*np.nonzero(dom)):
        for p in range(m):
            add([(xv(i, p), 1.0)] + [(xv(y, q), -1.0) for q in range(p)], -np.inf, 0.0)
    if nt:
        diffs = hi[:, None] - lo[None, :]
        gap = np.min(np.abs(diffs[diffs != 0])) if np.any(diffs != 0) else 1.0
        eta = gap / (2.0 * n)
        big_m = float(hi.max() - lo.min()) + eta
        for c, (a, b) in enumerate(pairs):
            i, j = tied[a], tied[b]
            zc = nx + nt + c
            for p in range(m):
                add([(xv(i, p), 1.0), (zc, -1.0)] + [(xv(j, q), -1.0) for q in range(p)], -np.inf, 0.0)
            add([(nx + a, 1.0), (nx + b, -1.0), (zc, -big_m)], eta * float(i > j) - big_m, np.inf)
    c_obj = np.zeros(n_var)
    c_obj[:nx] = -(gain[:, None] * d[None, :]).ravel()
    integrality = np.ones(n_var)
    integrality[nx:nx + nt] = 0
    var_lo = np.zeros(n_var)
    var_hi = np.ones(n_var)
    var_lo[nx:nx + nt] = lo[tied]
    var_hi[nx:nx + nt] = hi[tied]
    a_mat = coo_array((vals, (rows, cols)), shape=(len(lb), n_var)).tocsr()
    res = milp(c_obj, integrality=integrality, bounds=Bounds(var_lo, var_hi),
               constraints=LinearConstraint(a_mat, lb, ub), options={"mip_rel_gap": 0.0})
    if res.x is None:
        raise RuntimeError(f"HiGHS returned no solution: {res.message}")
    x = res.x[:nx].reshape(n, m)
    order = np.argmax(x, axis=0).astype(np.int64)
    status = "optimal" if res.status == 0 else str(res.message)
    return TopKResult(status=status, value=_dcg(gain, order), order=order, n_nodes=1)


@lru_cache(maxsize=BRUTE_FORCE_MAX_N + 1)
def _permutations(n: int) -> np.ndarray:
    return np.array(list(itertools.permutations(range(n))), dtype=np.int64).reshape(-1, n)


def _reachable_permutations(lo: np.ndarray, hi: np.ndarray, perms: np.ndarray) -> np.ndarray:
    """Which full rankings (rows of ``perms``) some score vector realises.

    The theorem's condition for every pair of positions ``p < q``:
    ``hi[a_p] > lo[a_q]``, or equality with increasing indices from p to q.
    """
    n = perms.shape[1]
    lo_p, hi_p = lo[perms], hi[perms]
    down = perms[:, :-1] > perms[:, 1:]  # step r -> r+1 goes to a smaller index
    n_down = np.zeros((perms.shape[0], n), dtype=np.int64)
    np.cumsum(down, axis=1, out=n_down[:, 1:])
    ok = np.ones(perms.shape[0], dtype=bool)
    for p in range(n):
        for q in range(p + 1, n):
            increasing = n_down[:, q] == n_down[:, p]
            ok &= (hi_p[:, p] > lo_p[:, q]) | ((hi_p[:, p] == lo_p[:, q]) & increasing)
    return ok


def _brute_force_top_k_iv(lo, hi, gain, k):
    lo, hi, gain = _intervals_iv(lo, hi, gain)
    k = _check_int(k, "k", low=1)
    if lo.size > BRUTE_FORCE_MAX_N:
        raise ValueError(f"`lo` must have at most {BRUTE_FORCE_MAX_N} items for brute force; found {lo.size}")
    return lo, hi, gain, k


def brute_force_top_k(lo, hi, gain, *, k: int = 10) -> TopKResult:
    """Reference for ``n <= 8``: every permutation of all ``n`` items.

    A permutation is kept when some score vector realises it as the full
    ranking, tested directly with the theorem's pairwise condition over all
    position pairs ``p < q`` (``hi > lo``, or equality with increasing
    indices in between); the best DCG@k of the kept permutations' first
    ``min(k, n)`` entries is returned (the first maximiser in
    lexicographic order).
    """
    lo, hi, gain, k = _brute_force_top_k_iv(lo, hi, gain, k)
    n = lo.size
    m = min(k, n)
    if m == 0:
        return TopKResult(status="optimal", value=0.0, order=np.zeros(0, dtype=np.int64), n_nodes=1)
    perms = _permutations(n)
    ok = _reachable_permutations(lo, hi, perms)
    values = gain[perms[:, :m]] @ _discounts(m)
    values[~ok] = -np.inf
    best = int(np.argmax(values))
    order = perms[best, :m].copy()
    return TopKResult(status="optimal", value=_dcg(gain, order), order=order, n_nodes=int(perms.shape[0]))


# --------------------------------------------------------------------------
# target scores
# --------------------------------------------------------------------------


def _chain(lo: np.ndarray, hi: np.ndarray, a: np.ndarray):
    """The step structure of the top list ``a`` (the theorem of the notes).

    Returns ``(un, hl, hu, forced, fu, error)``: the unlisted items,
    ``hl[p, q] = hi[a_p] - lo[a_q]``, ``hu[p, j] = hi[a_p] - lo[un_j]``,
    ``forced[r]`` (step ``r -> r+1`` lies inside a tight pair), ``fu[j]``
    (unlisted ``un_j``'s step below ``a_{m-1}`` does), and ``error``: None
    when ``a`` is reachable, else why not (one line).
    """
    n, m = lo.size, a.size
    listed = np.zeros(n, dtype=bool)
    listed[a] = True
    un = np.flatnonzero(~listed)
    forced = np.zeros(m - 1, dtype=bool)
    hl = hi[a][:, None] - lo[a][None, :]
    hu = hi[a][:, None] - lo[un][None, :]
    fu = np.zeros(un.size, dtype=bool)
    upper = np.triu(np.ones((m, m), dtype=bool), 1)
    bad = np.argwhere(upper & (hl < 0))
    if bad.size:
        p, q = bad[0]
        return un, hl, hu, forced, fu, (f"item {a[q]} (lo={lo[a[q]]}) cannot rank below item {a[p]} "
                                        f"(hi={hi[a[p]]})")
    if un.size and np.any(hu < 0):
        p, j = np.argwhere(hu < 0)[0]
        return un, hl, hu, forced, fu, (f"unlisted item {un[j]} (lo={lo[un[j]]}) cannot rank below item "
                                        f"{a[p]} (hi={hi[a[p]]})")
    for p, q in np.argwhere(upper & (hl == 0)):
        forced[p:q] = True
    tight_u = hu == 0
    if np.any(tight_u):
        fu = np.any(tight_u, axis=0)
        forced[np.argmax(np.any(tight_u, axis=1)):] = True
    drop = np.flatnonzero(forced & (a[:-1] > a[1:]))
    if drop.size:
        r = drop[0]
        return un, hl, hu, forced, fu, (f"items {a[r]} and {a[r + 1]} are forced to tie (a tight pair spans "
                                        f"them), so index order puts {a[r + 1]} first")
    late = np.flatnonzero(fu & (un < a[-1]))
    if late.size:
        j = un[late[0]]
        return un, hl, hu, forced, fu, (f"unlisted item {j} is forced to tie with item {a[-1]}, so index "
                                        f"order puts {j} first")
    return un, hl, hu, forced, fu, None


def _separation_targets_iv(lo, hi, order, preferred, k, fraction):
    lo, hi = _intervals_iv(lo, hi)
    n = lo.size
    k = _check_int(k, "k", low=1)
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
        pref = _as_vector(preferred, "preferred", n)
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
