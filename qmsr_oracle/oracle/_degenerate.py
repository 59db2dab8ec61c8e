"""Degenerate candidates: safely realisable inner scores and their isolated points.

A candidate is *degenerate* when its action set comes within
``DEGENERATE_TOL`` of the origin (e.g. an expert equal to ``-Raw``): the
cosine of paper Eq. 10 is undefined there, ill-conditioned near it, and the
reachable scores may be two pieces rather than an interval. The oracle
(:mod:`qmsr_oracle.oracle`) gives such a candidate

* inner scores (:func:`inner_intervals`): reachable and safely realisable,
  the union of its allowed Raw-expert segments that stay clear of the origin
  (an interval containing Raw, realised along a segment), extended by a
  blocked expert's vertex where the exchange argument allows it, plus the
  other blocked vertices as isolated points, searched exactly by
  :func:`best_points`;
* the outer interval ``[-1, 1]``, which holds every reachable score.

The sample is certified when the search on the inner scores reaches the
search on the outer ones (``docs/theory/edge-cases.md``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from solvers.intervals import segment_intervals, segment_origin_dist2
from solvers.topk import solve_top_k_batch

__all__ = ["DEGENERATE_TOL", "InnerIntervals", "best_points", "clear_segments", "inner_intervals"]

#: A candidate whose action set comes within this distance of the origin is
#: *degenerate*. A score computed from the Gram at a fused feature of norm
#: ``r`` carries an absolute error of about ``2.5e-17 / r**2`` (cancellation
#: in ``lam @ G @ lam``; measured against float64 features, D = 256:
#: 2.5e-11 at r = 1e-3, 2.2e-9 at r = 1e-4, 2.4e-7 at r = 1e-5), so away
#: from this distance every score stays well inside ``verify``'s 1e-9 and
#: the oracle's ``SEPARATION_TOL``. With the former 1e-6 a near ``-Raw``
#: expert failed ``verify`` (``tests/test_degenerate.py``).
DEGENERATE_TOL = 1e-3

#: Two DCG@k values of normalised gains (largest 1) closer than this count as
#: equal (sums of at most k products of numbers <= 1; the search's ``_SAME``).
SAME_VALUE = 1e-13

#: Most combinations of isolated vertex points searched per sample (the
#: sample is left to the outer check beyond it).
MAX_COMBOS = 64


@dataclass(frozen=True)
class InnerIntervals:
    """Inner scores of the degenerate rows (:func:`inner_intervals`), one entry per row.

    Attributes
    ----------
    lo, hi : ndarray float64 [nd]
        The inner interval (the clear segments' interval, possibly extended
        to a blocked vertex).
    lam_lo, lam_hi : ndarray float64 [nd, K+1]
        The clear segments' extreme points (the realisation's paths).
    vertex_lo, vertex_hi : ndarray int64 [nd]
        The expert (1..K) whose vertex extends the interval downwards /
        upwards (0: none).
    cut_lo, cut_hi : ndarray float64 [nd]
        The clear segments' interval's ends (a target beyond them is
        realised by the extending vertex).
    points : ndarray bool [nd, K+1]
        Isolated vertices (blocked experts whose vertex score lies outside
        ``[lo, hi]``).
    vcos : ndarray float64 [nd, K+1]
        The vertex scores :math:`a_k / \\sqrt{G_{kk}}`.
    """

    lo: np.ndarray
    hi: np.ndarray
    lam_lo: np.ndarray
    lam_hi: np.ndarray
    vertex_lo: np.ndarray
    vertex_hi: np.ndarray
    cut_lo: np.ndarray
    cut_hi: np.ndarray
    points: np.ndarray
    vcos: np.ndarray


def clear_segments(G, allowed, tol):
    """bool [N, K+1]: Raw and the allowed experts whose Raw-expert segment stays farther than ``tol`` from the origin.

    The distance is :func:`solvers.intervals.segment_origin_dist2`, the
    formula of :func:`solvers.intervals.segment_intervals` (so a segment
    kept here is not flagged degenerate there).
    """
    out = np.array(np.broadcast_to(allowed, G.shape[:2]))
    out[:, 1:] &= segment_origin_dist2(G) > tol**2
    return out


def inner_intervals(G, a, gain, sample_of, mask, rows) -> InnerIntervals:
    """Reachable, safely realisable scores of the degenerate pair rows ``rows``.

    The union of the allowed Raw-expert segments that stay clear of the
    origin (an interval containing Raw, realised along a segment), plus the
    vertex score :math:`p_k` of each allowed expert ``k`` whose segment is
    not clear (:math:`\\lambda = e_k`, a unit feature: reachable and exactly
    scored). A vertex below the interval extends it down only for a
    **zero-gain** candidate (lowering a zero-gain item never lowers DCG); a
    positive-gain candidate's vertex below stays an isolated point, since
    the scores between are not reachable and a target there could rank it
    between two others (the 3-candidate counter-example of
    ``tests/test_degenerate.py``). A vertex above extends the interval up
    only for a candidate of its sample's largest gain (raising it never
    lowers DCG: the exchange argument of ``solvers.topk``); a target
    in the gap is then realised by the vertex itself. Every other vertex
    outside the interval is an isolated point, left to :func:`best_points`.

    Parameters
    ----------
    G : ndarray [N, K+1, K+1]
    a : ndarray [N, K+1]
    gain : ndarray [N]
        Gains (any positive scale; only zero and the sample's largest matter).
    sample_of : ndarray int64 [N]
        Sample of each pair row.
    mask : ndarray bool [K+1]
        The space's allowed vertices.
    rows : ndarray int64 [nd]
        The degenerate pair rows.
    """
    Gd, ad = G[rows], a[rows]
    clear = clear_segments(Gd, mask, DEGENERATE_TOL)
    inner = segment_intervals(Gd, ad, allowed=clear, tol=DEGENERATE_TOL)
    lo, hi = inner.lo.copy(), inner.hi.copy()
    cut_lo, cut_hi = lo.copy(), hi.copy()
    r = np.arange(rows.size)
    vcos = ad / np.sqrt(np.diagonal(Gd, axis1=1, axis2=2))
    blocked = np.array(np.broadcast_to(mask, Gd.shape[:2])) & ~clear  # experts whose segment meets the origin
    g = gain[rows]
    top_gain = np.zeros(sample_of.max() + 1)
    np.maximum.at(top_gain, sample_of, gain)
    k_lo = np.argmin(np.where(blocked, vcos, np.inf), axis=1)
    k_hi = np.argmax(np.where(blocked, vcos, -np.inf), axis=1)
    down = blocked.any(axis=1) & (g == 0) & (vcos[r, k_lo] < lo)
    up = blocked.any(axis=1) & (g > 0) & (g >= top_gain[sample_of[rows]]) & (vcos[r, k_hi] > hi)
    lo[down], hi[up] = vcos[r, k_lo][down], vcos[r, k_hi][up]
    points = blocked & ((vcos < lo[:, None]) | (vcos > hi[:, None]))
    return InnerIntervals(lo=lo, hi=hi, lam_lo=inner.lam_lo, lam_hi=inner.lam_hi,
                          vertex_lo=np.where(down, k_lo, 0), vertex_hi=np.where(up, k_hi, 0),
                          cut_lo=cut_lo, cut_hi=cut_hi, points=points, vcos=vcos)


def best_points(lo, hi, gain, offsets, sample_of, rows, points, vcos, value, order, order_offsets, k):
    """Exact search over the isolated vertex points of the rows ``rows``.

    A candidate with points can take its interval or any one of them; for
    each sample the search runs on every combination (the intervals of the
    chosen ones set to ``[p, p]``), at most ``MAX_COMBOS`` of them, all in
    one batch. A better list replaces ``value`` / ``order`` in place.

    Returns the chosen vertex per pair row (0: the interval).
    """
    chosen = np.zeros(lo.size, dtype=np.int64)
    owner = sample_of[rows]
    for s in np.unique(owner[points.any(axis=1)]):
        mine = np.flatnonzero((owner == s) & points.any(axis=1))
        options = [[0, *np.flatnonzero(points[j])] for j in mine]
        combos = list(itertools.product(*options))
        if len(combos) > MAX_COMBOS:
            continue
        r0, r1 = offsets[s], offsets[s + 1]
        lo_c = np.tile(lo[r0:r1], (len(combos), 1))
        hi_c = np.tile(hi[r0:r1], (len(combos), 1))
        for c, combo in enumerate(combos):
            for j, e in zip(mine, combo):
                if e:
                    lo_c[c, rows[j] - r0] = hi_c[c, rows[j] - r0] = vcos[j, e]
        sub = np.arange(len(combos) + 1, dtype=np.int64) * (r1 - r0)
        res = solve_top_k_batch(lo_c.ravel(), hi_c.ravel(), np.tile(gain[r0:r1], len(combos)), sub, k=k)
        best = int(np.argmax(res.value))
        if res.value[best] > value[s] + SAME_VALUE:
            value[s] = res.value[best]
            order[order_offsets[s]:order_offsets[s + 1]] = res.order[res.order_offsets[best]:res.order_offsets[best + 1]]
            for j, e in zip(mine, combos[best]):
                chosen[rows[j]] = e
    return chosen
