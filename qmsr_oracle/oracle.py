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
experts' vertices, searched exactly as isolated points,
``qmsr_oracle.degenerate``), and the outer interval ``[-1, 1]``; their
list is proven optimal when both searches agree, else the sample keeps Raw,
is bounded by the outer search and is counted in ``n_degenerate``. The same
check guards intervals whose NNLS hit its iteration limit, and a search
stopped at its node limit proves nothing (``n_uncertified``).

A sample is **certified** only when its list is proven optimal *and* its
realised weights, re-scored, reach the bound (``CERTIFY_TOL``); every other
scored sample is *bounded* (``bound`` an upper bound, ``ndcg`` a lower one).
Gains are divided by the sample's largest IoU before the search (NDCG is
scale-invariant, the search's tolerances are absolute), and every score is
summed row by row in a fixed order, so identical candidates tie exactly and
the lower index ranks first. The behaviour on every edge case is listed in
``docs/edge-cases.md``.

The ``surrogate`` solver is the paper's method (LambdaNDCG@10, Eq. 15): its
value is a lower bound of the exact optimum.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np

from qmsr_oracle import metrics
from solvers.ragged import ragged_rows
from qmsr_oracle.degenerate import DEGENERATE_TOL, SAME_VALUE, best_points, inner_intervals
from qmsr_oracle.spaces import Space
from solvers.topk import separation_targets, solve_top_k_batch
from solvers.topk.separation_batch import separation_batch
from solvers.intervals import STATUS_OPTIMAL, hull_intervals, score_of, segment_intervals
from solvers.intervals._api import _score_rows
from solvers.realise import hit_points

__all__ = ["OracleRun", "SOLVERS", "solve_space", "solve_spaces", "space_intervals", "solve_arrays", "finish_run",
           "SEPARATION_TOL", "DEGENERATE_TOL", "CERTIFY_TOL"]

#: Separations below this may not survive re-scoring in floating point.
SEPARATION_TOL = 1e-9

#: A sample is *certified* only when the NDCG@k of its realised weights,
#: re-scored, is at least its bound minus this. NDCG values lie in [0, 1]
#: (gains normalised per sample); two computations of the same list agree
#: to ~1e-15, so 1e-12 admits rounding and nothing else.
CERTIFY_TOL = 1e-12


@dataclass(frozen=True, eq=False)
class OracleRun:
    """Result of one oracle run over the samples of a split.

    Attributes
    ----------
    status : str
        ``"optimal"`` (exact, every scored sample certified), ``"solved"``
        (surrogate or fixed space), or a warning status: ``"degenerate"``
        (``n_degenerate > 0``), else ``"uncertified"`` (``n_uncertified >
        0``), else ``"bounded"`` (``n_bounded > 0``: realised weights short
        of a proven optimum).
    space : Space
    solver : str
        ``"exact"``, ``"surrogate"`` or ``"fixed"`` (a fixed space: nothing to solve).
    split : str
    samples : ndarray int64 [n]
        Rows of the statistics' samples.
    sample_index : ndarray int64 [n] or None
        The cache's rows of those samples (they differ from ``samples`` for
        statistics of one split, ``Stats.cache_samples``); what a targets
        file records.
    pair_offsets : ndarray int64 [n+1]
        Sample i owns rows ``pair_offsets[i]:pair_offsets[i+1]`` of the pair arrays.
    weights : ndarray float64 [n_pairs, K]
        Realised W* (capped simplex; one non-zero at most in ``single``).
    scores : ndarray float64 [n_pairs]
        cos of the fused feature with the text, from the statistics.
    iou : ndarray float32 [n_pairs]
    ndcg : ndarray float64 [n]
        Realised NDCG@k of ``scores`` (``k`` of the run, ``options["k"]``,
        10 by default; NaN where unscored).
    bound : ndarray float64 [n] or None
        Exact solver only: a proven upper bound of the optimal NDCG@k; for a
        *certified* sample it is the optimum. NaN where unscored and where
        nothing was proven (a search stopped at its node limit, an outer
        check that did not finish).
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
        an interval) whose list could not be proven optimal; they keep Raw
        and are bounded (``bound`` from the ``[-1, 1]`` search). A degenerate sample is certified, and solved
        like any other, when the search over safely realisable inner
        intervals matches the search with ``[-1, 1]`` for the degenerate
        candidates (``docs/edge-cases.md``).
    n_uncertified : int
        Other scored samples whose list is not proven optimal: the search
        stopped at its node limit, or an interval's NNLS at its iteration
        limit, and the ``[-1, 1]`` check did not confirm the list. Their
        realised weights are those of the best list found.
    certified : ndarray bool [n] or None
        Exact solver only: the sample's list is proven optimal **and** its
        realised weights, re-scored, reach the bound (``ndcg >= bound -
        CERTIFY_TOL``). Every other scored sample is *bounded*: ``bound`` an
        upper bound (or NaN), ``ndcg`` a lower bound of the optimum.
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
    certified: np.ndarray | None = None
    sample_index: np.ndarray | None = None

    @property
    def rho(self) -> np.ndarray:
        return self.weights.sum(axis=1)

    @property
    def n_certified(self) -> int:
        """Certified samples (0 without a certificate: surrogate, fixed spaces)."""
        return 0 if self.certified is None else int(self.certified.sum())

    @property
    def n_bounded(self) -> int:
        """Scored samples of the exact solver that are not certified."""
        if self.certified is None:
            return 0
        return int(np.sum(np.isfinite(self.ndcg) & ~self.certified))

    @property
    def gap(self) -> np.ndarray | None:
        """``bound - ndcg`` per sample (0 where certified; NaN where no bound)."""
        if self.bound is None:
            return None
        return np.where(self.certified, 0.0, self.bound - self.ndcg)

    @property
    def mean_gap(self) -> float:
        """Mean ``bound - ndcg`` over the bounded samples with a bound (0.0 when none is bounded)."""
        if self.bound is None:
            return float("nan")
        bounded = np.isfinite(self.ndcg) & ~self.certified
        if not bounded.any():
            return 0.0
        g = (self.bound - self.ndcg)[bounded & np.isfinite(self.bound)]
        return float(g.mean()) if g.size else float("nan")

    @property
    def mean_bound(self) -> float:
        """Mean certified optimum over the certified samples (NaN when none)."""
        if self.bound is None or self.certified is None:
            return float("nan")
        b = self.bound[self.certified]
        return float(b.mean()) if b.size else float("nan")


def _gather(stats, samples):
    """The pair arrays of ``samples`` (rows of ``stats``), and the cache's rows of those samples."""
    rows, offsets = stats.pairs_of(samples)
    cand = stats.pair_candidate[rows]
    return stats.gram[cand], stats.a[rows], stats.iou[rows], offsets, stats.cache_samples(samples)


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


def _normalised_gains(iou, offsets):
    """Gains divided by their sample's largest IoU (float64; 0 for an all-zero sample).

    NDCG is invariant to a sample's gain scale; the search's tolerances
    (``SAME_VALUE``, the search's own ``_SAME``) are absolute on DCG values,
    so they become relative to the sample's scale here: a sample gets the
    same verdict and value whatever the scale of its IoUs (a power-of-two
    scale gives bitwise-identical gains).
    """
    gain = np.asarray(iou, dtype=np.float64)
    counts = np.diff(offsets)
    top = np.zeros(counts.size)
    nonempty = counts > 0
    if gain.size:
        top[nonempty] = np.maximum.reduceat(gain, offsets[:-1][nonempty])
    scale = np.repeat(np.where(top > 0, top, 1.0), counts)
    return gain / scale


def _spread_equal_gains(listed, gain, lo, hi):
    """``listed`` with each run of equal gains re-ordered by decreasing ``hi`` (then ``lo``, then index).

    The DCG of the list is unchanged (the same gains at the same positions).
    """
    listed = np.asarray(listed, dtype=np.int64)
    g = gain[listed]
    out = listed.copy()
    start = 0
    for p in range(1, listed.size + 1):
        if p == listed.size or g[p] != g[start]:
            run = listed[start:p]
            out[start:p] = run[np.lexsort((run, -lo[run], -hi[run]))]
            start = p
    return out


def space_intervals(space, G, a, *, checked=False):
    """The per-candidate score intervals the exact solver searches over (``space``'s allowed vertices).

    ``segment_intervals`` for ``single``, ``hull_intervals`` otherwise, with
    ``tol=DEGENERATE_TOL``: the one call behind :func:`solve_space`, so a
    caller computing intervals itself (``solve_space(..., intervals=...)``)
    gets the same arrays bit for bit. ``checked``: G and a already validated.
    """
    intervals = segment_intervals if space.kind == "single" else hull_intervals
    return intervals(G, a, allowed=space.vertex_mask, tol=DEGENERATE_TOL, _checked=checked)


def _search_map(n_jobs):
    """The top-k search's ``map_chunks``: None (this process) for one job, else ``n_jobs`` loky workers."""
    if int(n_jobs) <= 1:
        return None
    from qmsr_oracle._chunks import map_chunks  # (as solve_spaces imports it)

    return functools.partial(map_chunks, jobs=int(n_jobs), backend="loky")


def _solve_exact(space, G, a, iou, offsets, *, timings, k=10, n_jobs=1, progress=False, checked=False,
                 intervals=None, **_):
    t0 = time.perf_counter()
    n = offsets.size - 1
    mask = space.vertex_mask
    iv = space_intervals(space, G, a, checked=checked) if intervals is None else intervals
    if iv.lo.shape != (G.shape[0],):
        raise ValueError(f"`intervals` must hold one row per candidate pair ({G.shape[0]}); found {iv.lo.shape}")
    sample_of = np.repeat(np.arange(n), np.diff(offsets))
    gain = _normalised_gains(iou, offsets)
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    lo, hi = iv.lo.copy(), iv.hi.copy()
    lam_lo, lam_hi = iv.lam_lo.copy(), iv.lam_hi.copy()
    # Rows whose [lo, hi] is not exact: degenerate ones (the origin is within
    # DEGENERATE_TOL of the action set: the cosine is undefined or
    # ill-conditioned there, and the reachable set may not be an interval)
    # and rows whose NNLS stopped at max_iter. They get inner scores
    # (reachable and realisable: `inner_intervals` and its points, or the
    # computed interval, attained at feasible points) and an outer interval,
    # [-1, 1], which holds every reachable score. The search on the inner
    # scores gives a reachable list; the outer search bounds every list.
    deg = iv.degenerate
    unsure = deg | (iv.status != STATUS_OPTIMAL)
    vertex = np.zeros(lo.size, dtype=np.int64)  # rows realised by a vertex: its expert (1..K)
    rows = np.flatnonzero(deg)
    if rows.size:
        inner = inner_intervals(G, a, gain, sample_of, mask, rows)
        lo[rows], hi[rows], lam_lo[rows], lam_hi[rows] = inner.lo, inner.hi, inner.lam_lo, inner.lam_hi
    t0 = _tick(timings, "intervals", t0)
    top = solve_top_k_batch(lo, hi, gain, offsets, k=k, progress=progress, map_chunks=_search_map(n_jobs))
    value, order = top.value.copy(), top.order.copy()
    if rows.size and inner.points.any():
        chosen = best_points(lo, hi, gain, offsets, sample_of, rows, inner.points, inner.vcos, value, order,
                             top.order_offsets, k)
        on = np.flatnonzero(chosen)
        lo[on] = hi[on] = inner.vcos[np.searchsorted(rows, on), chosen[on]]
        vertex[on] = chosen[on]
    # upper: a proven upper bound of the optimal DCG@k (NaN: none); solved:
    # the search's list reaches it (up to SAME_VALUE)
    solved = top.status == "optimal"
    upper = np.where(solved, value, np.nan)
    check = np.flatnonzero(np.bincount(sample_of, weights=unsure, minlength=n) > 0)
    if check.size:
        sub_rows, sub = ragged_rows(offsets, check)
        u = unsure[sub_rows]
        outer = solve_top_k_batch(np.where(u, np.minimum(lo[sub_rows], -1.0), lo[sub_rows]),
                                  np.where(u, np.maximum(hi[sub_rows], 1.0), hi[sub_rows]),
                                  gain[sub_rows], sub, k=k, map_chunks=_search_map(n_jobs))
        # the inner list is reachable whatever its search status: the outer
        # optimum bounds every reachable list, so equality certifies it
        ok = outer.status == "optimal"
        solved[check] = ok & (outer.value <= value[check] + SAME_VALUE)
        upper[check] = np.where(solved[check], value[check], np.where(ok, outer.value, np.nan))
    idcg = metrics.idcg_at_k(gain, offsets, k=k)
    scored = idcg > 0
    deg_sample = np.bincount(sample_of, weights=deg, minlength=n) > 0
    left_out = scored & deg_sample & ~solved  # kept at Raw
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = np.where(scored, upper / np.where(scored, idcg, 1.0), np.nan)
    t0 = _tick(timings, "search", t0)
    margin = np.full(n, np.nan)
    todo = np.flatnonzero(scored & ~left_out)
    # every list without a tight pair at once (`separation_batch`: the same
    # numbers as `separation_targets`); the others one by one below
    done, targets, margin_done = separation_batch(lo, hi, raw, offsets, order, top.order_offsets, todo, k=k)
    margin[todo[done]] = margin_done[done]
    for s in todo[~done]:
        r0, r1 = offsets[s], offsets[s + 1]
        listed = order[top.order_offsets[s]:top.order_offsets[s + 1]]
        sep = separation_targets(lo[r0:r1], hi[r0:r1], listed, preferred=raw[r0:r1], k=k)
        if sep.n_forced:
            # equal gains may swap places at no cost: a forced tie (a target
            # between exact ties, which bisection cannot hit exactly) may
            # disappear when the wider candidates go first
            spread = _spread_equal_gains(listed, gain[r0:r1], lo[r0:r1], hi[r0:r1])
            if not np.array_equal(spread, listed):
                try:
                    alt = separation_targets(lo[r0:r1], hi[r0:r1], spread, preferred=raw[r0:r1], k=k)
                except ValueError:  # the re-ordered list is not reachable: keep the search's
                    alt = None
                if (alt is not None and alt.status != "not_separated"
                        and (alt.n_forced, -alt.max_margin) < (sep.n_forced, -sep.max_margin)):
                    sep = alt
        targets[r0:r1] = sep.solution
        margin[s] = sep.max_margin
    vertex[left_out[sample_of]] = 0  # a sample left out keeps Raw, even where a point was chosen
    if rows.size:
        # a target in the gap between the clear segments' interval and an
        # extending vertex is realised by the vertex (`inner_intervals`)
        t = targets[rows]
        free = ~left_out[sample_of[rows]] & (vertex[rows] == 0)  # not already at a chosen point
        vertex[rows] = np.where(free & (inner.vertex_lo > 0) & (t < inner.cut_lo), inner.vertex_lo, vertex[rows])
        vertex[rows] = np.where(free & (inner.vertex_hi > 0) & (t > inner.cut_hi), inner.vertex_hi, vertex[rows])
    up = targets >= raw
    lam_to = np.where(up[:, None], lam_hi, lam_lo)
    lam = np.zeros_like(lam_to)
    lam[:, 0] = 1.0
    at = np.flatnonzero(vertex)
    lam[at] = 0.0
    lam[at, vertex[at]] = 1.0
    moved = (targets != raw) & (vertex == 0)
    if np.any(moved):  # G and a were validated by the intervals' call
        lam[moved] = hit_points(G[moved], a[moved], lam[moved], lam_to[moved], targets[moved])
    scores = _score_rows(G, a, lam)
    weights = lam[:, 1:].copy()
    weights[weights < 0] = 0.0
    # certified: the bound is proven optimal AND the realised weights, re-scored, reach it
    realised = np.full(n, np.nan)  # NDCG@k of the realised scores (ndcg_at_k's numbers; its IDCG is idcg)
    realised[scored] = metrics.dcg_at_k(scores, gain, offsets, k=k)[scored] / idcg[scored]
    certified = scored & solved & (realised >= bound - CERTIFY_TOL)
    n_tight = int(np.sum(margin[np.isfinite(margin)] < SEPARATION_TOL))
    _tick(timings, "realise", t0)
    return dict(weights=weights, scores=scores, bound=bound, margin=margin, n_tight=n_tight, degenerate=left_out,
                n_uncertified=int(np.sum(scored & ~solved & ~deg_sample)), certified=certified)


def _solve_surrogate(space, G, a, iou, offsets, *, timings, rng=None, n_jobs=1, progress=False, **options):
    from qmsr_oracle._surrogate_run import run_surrogate

    t0 = time.perf_counter()
    out = run_surrogate(space, G, a, iou, offsets, rng=rng, progress=progress, **options)
    _tick(timings, "search", t0)
    return out


SOLVERS = {"exact": _solve_exact, "surrogate": _solve_surrogate}


def solve_space(stats, space: Space, *, solver: str = "exact", split: str = "test", k: int = 10,
                n_jobs: int = 1, progress: bool = False, rng=None, samples=None, intervals=None,
                **options) -> OracleRun:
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
        Explicit sample rows of ``stats`` (overrides ``split``; for statistics
        of every sample, the cache's rows).
    intervals : IntervalResult, optional
        Exact solver only: the intervals of the run's candidate pairs (in
        pair order), equal to what :func:`space_intervals` returns for them;
        they are trusted, not recomputed (the analyses' reuse across expert
        subsets, ``qmsr_oracle.analyses._game``).
    """
    if intervals is not None and (solver != "exact" or space.kind == "fixed"):
        raise ValueError("`intervals` applies to the exact solver of a searched space only")
    return solve_spaces(stats, [space], solver=solver, split=split, k=k, n_jobs=n_jobs, progress=progress,
                        rng=rng, samples=samples, intervals=intervals, **options)[0]


def solve_spaces(stats, spaces, *, solver: str = "exact", split: str = "test", k: int = 10,
                 n_jobs: int = 1, progress: bool = False, rng=None, samples=None, intervals=None,
                 **options) -> list[OracleRun]:
    """:func:`solve_space` for several spaces over the same samples (``solve --space A,B``).

    The samples' statistics are gathered once and every space is solved on
    them in turn; each run is the one :func:`solve_space` returns for that
    space alone, bit for bit (the same arrays enter the same code). The
    gather's time is counted in the first run's ``timings["gather"]``.
    ``intervals``: as in :func:`solve_space`, for one space only.
    """
    spaces = list(spaces)
    if intervals is not None and len(spaces) != 1:
        raise ValueError("`intervals` applies to one space at a time")
    if solver not in SOLVERS:
        raise ValueError(f"`--solver`: unknown solver `{solver}`; choose one of {', '.join(sorted(SOLVERS))}")
    if split not in ("test", "train", "val", "all"):
        raise ValueError(f"`--split` must be one of test, train, val, all; found `{split}`")
    for space in spaces:
        if tuple(space.experts) != tuple(stats.experts):
            raise ValueError("`space` was parsed against other experts than the statistics'")
    rows = stats.select(split) if samples is None else np.asarray(samples, dtype=np.int64)
    split_name = split if samples is None else "custom"
    from qmsr_oracle._chunks import current

    chunked = int(n_jobs) > 1 or current()["journal"] is not None or current()["backend"] == "dask"
    if chunked and intervals is None:  # (intervals given by the caller are for these samples as a whole)
        # fixed chunks of samples, solved by n_jobs worker processes (or Dask's), journalled when the
        # command keeps a journal (the same numbers as below)
        from qmsr_oracle._solve_chunks import solve_in_memory

        return solve_in_memory(stats, rows, spaces, solver=solver, split=split_name, k=k, jobs=int(n_jobs),
                               progress=progress, rng=rng, **options)
    t0 = time.perf_counter()
    G, a, iou, offsets, cache_rows = _gather(stats, rows)
    t_gather = time.perf_counter() - t0
    return solve_gathered(spaces, G, a, iou, offsets, rows, cache_rows, solver=solver, split=split_name, k=k,
                          n_jobs=n_jobs, progress=progress, rng=rng, t_gather=t_gather, intervals=intervals,
                          **options)


def solve_gathered(spaces, G, a, iou, offsets, rows, cache_rows, *, solver, split, k=10, n_jobs=1, progress=False,
                   rng=None, t_gather=0.0, intervals=None, **options) -> list[OracleRun]:
    """Every space's run on the same gathered arrays (the body of :func:`solve_spaces`; a chunk's in a worker)."""
    runs = []
    # G and a are validated once, by the first exact space's intervals, for all
    # (float64 arrays only: the validation is also their conversion)
    checked = False
    plain = G.dtype == np.float64 and a.dtype == np.float64
    for i, space in enumerate(spaces):
        timings: dict = {"gather": t_gather if i == 0 else 0.0}
        used = "fixed" if space.kind == "fixed" else solver
        exact = used == "exact"
        extra = {"checked": True} if checked and exact else {}
        if intervals is not None and exact:
            extra["intervals"] = intervals
        out = solve_arrays(space, used, G, a, iou, offsets, timings=timings, k=k, n_jobs=n_jobs, progress=progress,
                           rng=rng, **options, **extra)
        runs.append(finish_run(out, space=space, solver=used, split=split, rows=rows, iou=iou, offsets=offsets,
                               timings=timings, options=options, k=k, cache_rows=cache_rows))
        checked |= exact and plain
    return runs


def solve_arrays(space: Space, solver: str, G, a, iou, offsets, *, timings, k=10, n_jobs=1, progress=False,
                 rng=None, **options) -> dict:
    """The solver's per-pair and per-sample results for the gathered pairs of some samples (no summary)."""
    if space.kind == "fixed":
        return _solve_fixed(space, G, a, iou, offsets, timings=timings)
    return SOLVERS[solver](space, G, a, iou, offsets, timings=timings, k=k, n_jobs=n_jobs,
                           progress=progress, rng=rng, **options)


def finish_run(out: dict, *, space, solver, split, rows, iou, offsets, timings, options, k, cache_rows,
               evaluated=None) -> OracleRun:
    """The :class:`OracleRun` of a solver's results ``out`` over the samples ``rows`` (metrics, status).

    ``evaluated``: ``(ndcg, summary)`` computed already (a streamed solve
    evaluates chunk by chunk, :mod:`qmsr_oracle._solve_chunks`; its run's
    ``weights``, ``scores`` and ``iou`` are then None: they went to the
    targets file).
    """
    if evaluated is None:
        t0 = time.perf_counter()
        ndcg = metrics.ndcg_at_k(out["scores"], iou, offsets, k=k)
        summary = metrics.evaluate(out["scores"], iou, offsets)
        _tick(timings, "evaluate", t0)
    else:
        ndcg, summary = evaluated
    n_deg = int(out["degenerate"].sum())
    n_unc = int(out.get("n_uncertified", 0))
    certified = out.get("certified")
    n_bounded = int(np.sum(np.isfinite(ndcg) & ~certified)) if certified is not None else 0
    if solver != "exact":
        status = "solved"
    else:
        status = "degenerate" if n_deg else "uncertified" if n_unc else "bounded" if n_bounded else "optimal"
    return OracleRun(status=status, space=space, solver=solver, split=split,
                     samples=rows, pair_offsets=offsets, weights=out["weights"], scores=out["scores"], iou=iou,
                     ndcg=ndcg, bound=out["bound"], margin=out["margin"], summary=summary,
                     n_tight=out["n_tight"], n_degenerate=n_deg, timings=timings, options=dict(options, k=k),
                     n_uncertified=n_unc, certified=certified, sample_index=cache_rows)
