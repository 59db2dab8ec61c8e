"""Oracle runs: the best ranking an action space allows, and weights reaching it.

For a sample with candidates c and IoU gains :math:`Y_c`, the oracle of a
space :math:`\\mathcal W` solves

.. math::

    \\max_{W_c \\in \\mathcal W\\ \\forall c} \\ \\mathrm{NDCG@10}\\big(
    (\\cos(F_c(W_c), T))_c ;\\ Y\\big),

(paper Sec. "Privileged Ranking Oracle", Eq. 9-11). Each candidate's weights
are its own and the action set is connected, so the scores a candidate can
reach form an interval ``[lo_c, hi_c]`` (``solvers.intervals``), and the
oracle is a combinatorial search over the top-10 lists those intervals
allow (``solvers.topk``), certified optimal. The optimum is then
realised: target scores with the widest common separation
(``separation_targets``), Raw kept wherever it already satisfies its
constraints, and weights hitting each target by bisection along the path from
Raw to the interval's extreme point (``solvers.realise``).

Degenerate candidates (the origin within ``DEGENERATE_TOL`` of the action
set, e.g. an expert equal to ``-Raw``: the cosine is undefined there and the
reachable scores may be two pieces) get inner scores, reachable and safely
realisable (the Raw-expert segments clear of the origin, and the other
experts' vertices, searched exactly as isolated points), and the outer
interval ``[-1, 1]``; their sample is certified when both searches agree,
else it keeps Raw, gets a NaN bound and is counted in ``n_degenerate``. The
same check guards intervals whose NNLS hit its iteration limit, and a search
stopped at its node limit is never reported as certified (``n_uncertified``).
The behaviour on every edge case is listed in ``docs/edge-cases.md``.

The ``surrogate`` solver is the paper's method (LambdaNDCG@10, Eq. 15): its
value is a lower bound of the exact optimum.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np

from qmsr_oracle import metrics
from qmsr_oracle.spaces import Space
from qmsr_oracle._progress import progress_bar
from solvers.topk import separation_targets, solve_top_k_batch
from solvers.intervals import STATUS_OPTIMAL, hull_intervals, score_of, segment_intervals
from solvers.realise import hit_scores

__all__ = ["OracleRun", "SOLVERS", "solve_space", "SEPARATION_TOL", "DEGENERATE_TOL"]

#: Separations below this may not survive re-scoring in floating point.
SEPARATION_TOL = 1e-9

#: A candidate whose action set comes within this distance of the origin is
#: *degenerate*. A score computed from the Gram at a fused feature of norm
#: ``r`` carries an absolute error of about ``2.5e-17 / r**2`` (cancellation
#: in ``lam @ G @ lam``; measured against float64 features, D = 256:
#: 2.5e-11 at r = 1e-3, 2.2e-9 at r = 1e-4, 2.4e-7 at r = 1e-5), so away
#: from this distance every score stays well inside ``verify``'s 1e-9 and
#: ``SEPARATION_TOL``. With the former 1e-6 a near ``-Raw`` expert failed
#: ``verify`` (``tests/test_degenerate.py``).
DEGENERATE_TOL = 1e-3

#: Two DCG@k values closer than this count as equal (sums of at most k
#: products of numbers <= 1; the search's own ``_SAME``).
_SAME_VALUE = 1e-13

#: Most combinations of isolated vertex points searched per sample (the
#: sample is left out beyond it unless the outer check confirms anyway).
_MAX_COMBOS = 64


@dataclass(frozen=True, eq=False)
class OracleRun:
    """Result of one oracle run over the samples of a split.

    Attributes
    ----------
    status : str
        ``"optimal"`` (exact, every scored sample certified), ``"solved"``
        (surrogate or fixed space), or a warning status: ``"degenerate"``
        (``n_degenerate > 0``), else ``"uncertified"`` (``n_uncertified > 0``).
    space : Space
    solver : str
        ``"exact"``, ``"surrogate"`` or ``"fixed"`` (a fixed space: nothing to solve).
    split : str
    samples : ndarray int64 [n]
        Rows of the cache's samples.
    pair_offsets : ndarray int64 [n+1]
        Sample i owns rows ``pair_offsets[i]:pair_offsets[i+1]`` of the pair arrays.
    weights : ndarray float64 [n_pairs, K]
        Realised W* (capped simplex; one non-zero at most in ``single``).
    scores : ndarray float64 [n_pairs]
        cos of the fused feature with the text, from the statistics.
    iou : ndarray float32 [n_pairs]
    ndcg : ndarray float64 [n]
        Realised NDCG@10 of ``scores`` (NaN where unscored).
    bound : ndarray float64 [n] or None
        Certified optimal NDCG@10 (exact solver only; NaN where unscored and
        where the sample could not be certified, see ``n_degenerate`` and
        ``n_uncertified``).
    margin : ndarray float64 [n] or None
        Widest common separation of the optimal list (exact solver only).
    summary : metrics.MetricSummary
        Means of the realised metrics over scored samples.
    n_tight : int
        Samples whose optimal list needs separations below ``SEPARATION_TOL``
        (realised and certified values may differ there).
    n_degenerate : int
        Scored samples with a degenerate candidate (the origin within
        ``DEGENERATE_TOL`` of its action set: the reachable scores may not be
        an interval) that could not be certified; they keep Raw and are left
        out of the bound (NaN). A degenerate sample is certified, and solved
        like any other, when the search over safely realisable inner
        intervals matches the search with ``[-1, 1]`` for the degenerate
        candidates (``docs/edge-cases.md``).
    n_uncertified : int
        Other scored samples left out of the bound (NaN): the search stopped
        at its node limit, or an interval's NNLS at its iteration limit, and
        the ``[-1, 1]`` check did not confirm the list. Their realised weights
        are those of the best list found.
    timings : dict
        Seconds per stage.
    """

    status: str
    space: Space
    solver: str
    split: str
    samples: np.ndarray
    pair_offsets: np.ndarray
    weights: np.ndarray
    scores: np.ndarray
    iou: np.ndarray
    ndcg: np.ndarray
    bound: np.ndarray | None
    margin: np.ndarray | None
    summary: metrics.MetricSummary
    n_tight: int = 0
    n_degenerate: int = 0
    timings: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    n_uncertified: int = 0

    @property
    def rho(self) -> np.ndarray:
        return self.weights.sum(axis=1)

    @property
    def mean_bound(self) -> float:
        if self.bound is None:
            return float("nan")
        b = self.bound[np.isfinite(self.bound)]
        return float(b.mean()) if b.size else float("nan")


def _gather(stats, samples):
    rows, offsets = stats.pairs_of(samples)
    cand = stats.pair_candidate[rows]
    return stats.gram[cand], stats.a[rows], stats.iou[rows], offsets


def _tick(timings, key, t0):
    t = time.perf_counter()
    timings[key] = timings.get(key, 0.0) + (t - t0)
    return t


def _solve_fixed(space, G, a, iou, offsets, *, timings, **_):
    t0 = time.perf_counter()
    lam = np.broadcast_to(space.fixed_lam, a.shape)
    scores = score_of(G, a, np.ascontiguousarray(lam))
    weights = np.ascontiguousarray(lam[:, 1:], dtype=np.float64)
    _tick(timings, "score", t0)
    return dict(weights=weights, scores=scores, bound=None, margin=None, n_tight=0, degenerate=np.zeros(offsets.size - 1, bool))


def _clear_segments(G, allowed, tol):
    """bool [N, K+1]: Raw and the allowed experts whose Raw-expert segment stays farther than ``tol`` from the origin.

    The squared distance of :math:`(1-\\rho) f_0 + \\rho f_k` from the origin
    is :math:`Q(\\rho)` at :math:`\\rho_m = \\mathrm{clip}((G_{00} - G_{0k}) /
    (G_{00} - 2 G_{0k} + G_{kk}), 0, 1)`, the formula of
    :func:`solvers.intervals.segment_intervals` (so a segment kept here is not
    flagged degenerate there).
    """
    g00 = G[:, :1, 0]
    g0k = G[:, 0, 1:]
    gkk = np.diagonal(G, axis1=1, axis2=2)[:, 1:]
    curv = g00 - 2.0 * g0k + gkk
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.clip(np.where(curv > 0, (g00 - g0k) / curv, 0.0), 0.0, 1.0)
    dist2 = (1.0 - rho) ** 2 * g00 + 2.0 * rho * (1.0 - rho) * g0k + rho**2 * gkk
    out = np.array(np.broadcast_to(allowed, G.shape[:2]))
    out[:, 1:] &= dist2 > tol**2
    return out


def _rows_of(offsets, samples):
    """Pair rows of ``samples`` (concatenated) and their offsets in that sub-batch."""
    counts = offsets[samples + 1] - offsets[samples]
    sub = np.zeros(samples.size + 1, dtype=np.int64)
    np.cumsum(counts, out=sub[1:])
    rows = np.arange(sub[-1], dtype=np.int64) + np.repeat(offsets[samples] - sub[:-1], counts)
    return rows, sub


def _inner_intervals(G, a, gain, sample_of, mask, deg):
    """Reachable, safely realisable scores of the degenerate rows ``deg``.

    The union of the allowed Raw-expert segments that stay clear of the
    origin (an interval containing Raw, realised along a segment), plus the
    vertex score :math:`p_k` of each allowed expert ``k`` whose segment is
    not clear (:math:`\\lambda = e_k`, a unit feature: reachable and exactly
    scored). A vertex below the interval extends it down for a zero-gain
    candidate (lowering a zero-gain item never lowers DCG), one above extends
    it up for a candidate of its sample's largest gain (raising it never
    lowers DCG: the exchange argument of ``solvers.topk``); a target
    in the gap is then realised by the vertex itself. Every other vertex
    outside the interval is an isolated point, left to :func:`_best_points`.

    Returns ``(lo, hi, lam_lo, lam_hi, vertex_lo, vertex_hi, cut_lo, cut_hi,
    points, vcos)`` for the rows of ``deg``: ``lam_*`` the segments' extreme
    points (the paths of the realisation), ``vertex_*`` the expert (1..K)
    whose vertex extends the interval on that side (0: none), ``cut_*`` the
    segments' interval's ends, ``points`` a bool [nd, K+1] mask of the
    isolated vertices and ``vcos`` [nd, K+1] the vertex scores.
    """
    rows = np.flatnonzero(deg)
    Gd, ad = G[rows], a[rows]
    clear = _clear_segments(Gd, mask, DEGENERATE_TOL)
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
    vertex_lo, vertex_hi = np.where(down, k_lo, 0), np.where(up, k_hi, 0)
    points = blocked & ((vcos < lo[:, None]) | (vcos > hi[:, None]))
    return lo, hi, inner.lam_lo, inner.lam_hi, vertex_lo, vertex_hi, cut_lo, cut_hi, points, vcos


def _best_points(lo, hi, gain, offsets, sample_of, rows, points, vcos, value, order, order_offsets, k):
    """Exact search over the isolated vertex points of the rows ``rows``.

    A candidate with points can take its interval or any one of them; for
    each sample the search runs on every combination (the intervals of the
    chosen ones set to ``[p, p]``), at most ``_MAX_COMBOS`` of them, all in
    one batch. A better list replaces ``value`` / ``order`` in place.

    Returns the chosen vertex per pair row (0: the interval).
    """
    chosen = np.zeros(lo.size, dtype=np.int64)
    owner = sample_of[rows]
    for s in np.unique(owner[points.any(axis=1)]):
        mine = np.flatnonzero((owner == s) & points.any(axis=1))
        options = [[0, *np.flatnonzero(points[j])] for j in mine]
        combos = list(itertools.product(*options))
        if len(combos) > _MAX_COMBOS:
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
        if res.value[best] > value[s] + _SAME_VALUE:
            value[s] = res.value[best]
            order[order_offsets[s]:order_offsets[s + 1]] = res.order[res.order_offsets[best]:res.order_offsets[best + 1]]
            for j, e in zip(mine, combos[best]):
                chosen[rows[j]] = e
    return chosen


def _solve_exact(space, G, a, iou, offsets, *, timings, k=10, n_jobs=1, progress=False, **_):
    t0 = time.perf_counter()
    n = offsets.size - 1
    mask = space.vertex_mask
    intervals = segment_intervals if space.kind == "single" else hull_intervals
    iv = intervals(G, a, allowed=mask, tol=DEGENERATE_TOL)
    sample_of = np.repeat(np.arange(n), np.diff(offsets))
    gain = iou.astype(np.float64)
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    lo, hi = iv.lo.copy(), iv.hi.copy()
    lam_lo, lam_hi = iv.lam_lo.copy(), iv.lam_hi.copy()
    # Rows whose [lo, hi] is not exact: degenerate ones (the origin is within
    # DEGENERATE_TOL of the action set: the cosine is undefined or
    # ill-conditioned there, and the reachable set may not be an interval)
    # and rows whose NNLS stopped at max_iter. They get inner scores
    # (reachable and realisable: `_inner_intervals` and its points, or the
    # computed interval, attained at feasible points) and an outer interval,
    # [-1, 1], which holds every reachable score. The search on the inner
    # scores gives a reachable list; the sample is certified when the search
    # on the outer intervals finds nothing better.
    deg = iv.degenerate
    unsure = deg | (iv.status != STATUS_OPTIMAL)
    vertex = np.zeros(lo.size, dtype=np.int64)  # rows realised by a vertex: its expert (1..K)
    if deg.any():
        rows = np.flatnonzero(deg)
        lo[rows], hi[rows], lam_lo[rows], lam_hi[rows], v_lo, v_hi, cut_lo, cut_hi, points, vcos = _inner_intervals(
            G, a, gain, sample_of, mask, deg)
    t0 = _tick(timings, "intervals", t0)
    top = solve_top_k_batch(lo, hi, gain, offsets, k=k, n_jobs=n_jobs, progress=progress)
    value, order = top.value.copy(), top.order.copy()
    if deg.any() and points.any():
        chosen = _best_points(lo, hi, gain, offsets, sample_of, rows, points, vcos, value, order,
                              top.order_offsets, k)
        on = np.flatnonzero(chosen)
        lo[on] = hi[on] = vcos[np.searchsorted(rows, on), chosen[on]]
        vertex[on] = chosen[on]
    certified = top.status == "optimal"
    check = np.flatnonzero(np.bincount(sample_of, weights=unsure, minlength=n) > 0)
    if check.size:
        sub_rows, sub = _rows_of(offsets, check)
        u = unsure[sub_rows]
        outer = solve_top_k_batch(np.where(u, np.minimum(lo[sub_rows], -1.0), lo[sub_rows]),
                                  np.where(u, np.maximum(hi[sub_rows], 1.0), hi[sub_rows]),
                                  gain[sub_rows], sub, k=k, n_jobs=n_jobs)
        # the inner list is reachable whatever its search status: the outer
        # optimum bounds every reachable list, so equality certifies it
        certified[check] = (outer.status == "optimal") & (outer.value <= value[check] + _SAME_VALUE)
    idcg = metrics.idcg_at_k(iou, offsets, k=k)
    scored = idcg > 0
    deg_sample = np.bincount(sample_of, weights=deg, minlength=n) > 0
    left_out = scored & deg_sample & ~certified  # kept at Raw, left out of the bound
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = np.where(scored & certified, value / np.where(scored, idcg, 1.0), np.nan)
    t0 = _tick(timings, "search", t0)
    targets = raw.copy()
    margin = np.full(n, np.nan)
    for s in np.flatnonzero(scored & ~left_out):
        r0, r1 = offsets[s], offsets[s + 1]
        sep = separation_targets(lo[r0:r1], hi[r0:r1], order[top.order_offsets[s]:top.order_offsets[s + 1]],
                                 preferred=raw[r0:r1], k=k)
        targets[r0:r1] = sep.solution
        margin[s] = sep.max_margin
    vertex[left_out[sample_of]] = 0  # a sample left out keeps Raw, even where a point was chosen
    if deg.any():
        # a target in the gap between the clear segments' interval and an
        # extending vertex is realised by the vertex (`_inner_intervals`)
        t = targets[rows]
        free = ~left_out[sample_of[rows]] & (vertex[rows] == 0)  # not already at a chosen point
        vertex[rows] = np.where(free & (v_lo > 0) & (t < cut_lo), v_lo, vertex[rows])
        vertex[rows] = np.where(free & (v_hi > 0) & (t > cut_hi), v_hi, vertex[rows])
    up = targets >= raw
    lam_to = np.where(up[:, None], lam_hi, lam_lo)
    lam = np.zeros_like(lam_to)
    lam[:, 0] = 1.0
    at = np.flatnonzero(vertex)
    lam[at] = 0.0
    lam[at, vertex[at]] = 1.0
    moved = (targets != raw) & (vertex == 0)
    if np.any(moved):
        hit = hit_scores(G[moved], a[moved], lam[moved], lam_to[moved], targets[moved])
        lam[moved] = hit.solution
    scores = score_of(G, a, lam)
    weights = lam[:, 1:].copy()
    weights[weights < 0] = 0.0
    n_tight = int(np.sum(margin[np.isfinite(margin)] < SEPARATION_TOL))
    _tick(timings, "realise", t0)
    return dict(weights=weights, scores=scores, bound=bound, margin=margin, n_tight=n_tight, degenerate=left_out,
                n_uncertified=int(np.sum(scored & ~certified & ~deg_sample)))


def _solve_surrogate(space, G, a, iou, offsets, *, timings, rng=None, n_jobs=1, progress=False, **options):
    from qmsr_oracle._surrogate_run import run_surrogate

    t0 = time.perf_counter()
    out = run_surrogate(space, G, a, iou, offsets, rng=rng, progress=progress, **options)
    _tick(timings, "search", t0)
    return out


SOLVERS = {"exact": _solve_exact, "surrogate": _solve_surrogate}


def solve_space(stats, space: Space, *, solver: str = "exact", split: str = "test", k: int = 10,
                n_jobs: int = 1, progress: bool = False, rng=None, samples=None, **options) -> OracleRun:
    """Solve the oracle of ``space`` on the samples of ``split``.

    Parameters
    ----------
    stats : Stats
        Sufficient statistics (``qmsr_oracle.load_stats``).
    space : Space
        From :func:`qmsr_oracle.spaces.parse_space`.
    solver : {"exact", "surrogate"}
        Ignored for fixed spaces (``raw``, ``uniform``, ``fixed:NAME``).
    split : {"test", "train", "val", "all"}
    samples : array of int, optional
        Explicit sample rows (overrides ``split``).
    """
    if solver not in SOLVERS:
        raise ValueError(f"`--solver`: unknown solver `{solver}`; choose one of {', '.join(sorted(SOLVERS))}")
    if split not in ("test", "train", "val", "all"):
        raise ValueError(f"`--split` must be one of test, train, val, all; found `{split}`")
    if tuple(space.experts) != tuple(stats.experts):
        raise ValueError("`space` was parsed against other experts than the statistics'")
    rows = stats.select(split) if samples is None else np.asarray(samples, dtype=np.int64)
    timings: dict = {}
    t0 = time.perf_counter()
    G, a, iou, offsets = _gather(stats, rows)
    _tick(timings, "gather", t0)
    if space.kind == "fixed":
        used = "fixed"
        out = _solve_fixed(space, G, a, iou, offsets, timings=timings)
    else:
        used = solver
        out = SOLVERS[solver](space, G, a, iou, offsets, timings=timings, k=k, n_jobs=n_jobs,
                              progress=progress, rng=rng, **options)
    t0 = time.perf_counter()
    ndcg = metrics.ndcg_at_k(out["scores"], iou, offsets, k=10)
    summary = metrics.evaluate(out["scores"], iou, offsets)
    _tick(timings, "evaluate", t0)
    n_deg = int(out["degenerate"].sum())
    n_unc = int(out.get("n_uncertified", 0))
    status = "degenerate" if n_deg else "uncertified" if n_unc else ("optimal" if used == "exact" else "solved")
    return OracleRun(status=status, space=space, solver=used, split=split if samples is None else "custom",
                     samples=rows, pair_offsets=offsets, weights=out["weights"], scores=out["scores"], iou=iou,
                     ndcg=ndcg, bound=out["bound"], margin=out["margin"], summary=summary,
                     n_tight=out["n_tight"], n_degenerate=n_deg, timings=timings, options=dict(options, k=k),
                     n_uncertified=n_unc)
