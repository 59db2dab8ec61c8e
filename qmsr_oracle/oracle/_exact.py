"""The exact oracle in named stages: score intervals, the certified top-k search, separation targets, realisation, certification."""

from __future__ import annotations

import functools
import itertools
import time

import numpy as np

from qmsr_oracle.execution import map_chunks
from qmsr_oracle.spaces import KINDS
from qmsr_oracle import metrics
from qmsr_oracle.oracle._degenerate import DEGENERATE_TOL, SAME_VALUE, best_points, inner_intervals
from qmsr_oracle.oracle._result import CERTIFY_TOL, SEPARATION_TOL, _tick
from solvers.intervals import STATUS_OPTIMAL, bilinear_rows, score_rows
from solvers.ragged import ragged_rows
from solvers.realise import hit_points
from solvers import topk
from solvers.topk import separation_targets
from solvers.topk.separation_batch import separation_batch

__all__ = ["space_intervals"]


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
    intervals = KINDS[space.kind].interval_kernel()
    return intervals(G, a, allowed=space.vertex_mask, tol=DEGENERATE_TOL, _checked=checked)


#: The seed of the surrogate run on each degenerate sample left unproven (:func:`_best_known`).
_SURROGATE_SEED = 0


def _best_known(space, G, a, iou, gain, offsets, idcg, samples, weights, scores, realised, k):
    """The best weights known for the unproven degenerate ``samples``, in place: the inner list's, the surrogate's, or Raw.

    Each sample gets the candidate of largest realised NDCG@k (re-scored
    from the statistics; on a tie the earlier of: the inner list's
    realisation, the surrogate's weights with its default options, with the
    paper's options (:data:`solvers.surrogate.SURROGATE_PRESETS`: the long
    single run from Raw finds some optima the restarts miss, and the other way
    round), Raw). The surrogate runs on the
    sample alone, seeded ``_SURROGATE_SEED``: its result depends on the
    sample's own rows, not on the chunk it came in (``--jobs`` and
    ``--chunk-size`` change nothing). Its weights are taken only where every
    fused feature stays farther than ``DEGENERATE_TOL`` from the origin
    (``lam G lam > DEGENERATE_TOL**2``), where a score from the Gram is
    exact to ~2.5e-11 and ``verify`` reproduces it; the inner list's
    realisation is safe by construction.
    """
    from qmsr_oracle.oracle._surrogate import one_torch_thread, solve_group  # torch, only on these samples
    from solvers.surrogate.options import SURROGATE_PRESETS

    with one_torch_thread():   # as every surrogate solve: one path, the same bits whatever the threads
        _best_known_samples(space, G, a, iou, gain, offsets, idcg, samples, weights, scores, realised, k,
                            solve_group, SURROGATE_PRESETS)


def _best_known_samples(space, G, a, iou, gain, offsets, idcg, samples, weights, scores, realised, k,
                        solve_group, presets):
    K1 = a.shape[1]
    for s in samples:
        r0, r1 = int(offsets[s]), int(offsets[s + 1])
        Gs, as_, sub = G[r0:r1], a[r0:r1], np.array([0, r1 - r0], dtype=np.int64)
        options = [(weights[r0:r1], scores[r0:r1], realised[s])]
        for preset in ("default", "paper"):
            w = solve_group(space, Gs, as_, np.asarray(iou[r0:r1], dtype=np.float64), sub, np.array([0]),
                            np.random.SeedSequence(_SURROGATE_SEED), **presets[preset].as_dict())
            w = np.array(w, dtype=np.float64)
            w[w < 0] = 0.0
            lam = np.concatenate([(1.0 - w.sum(axis=1))[:, None], w], axis=1)
            if np.all(bilinear_rows(Gs, lam, lam) > DEGENERATE_TOL**2):
                sc = score_rows(Gs, as_, lam)
                options.append((w, sc, metrics.dcg_at_k(sc, gain[r0:r1], sub, k=k)[0] / idcg[s]))
        lam0 = np.zeros((r1 - r0, K1))
        lam0[:, 0] = 1.0
        sc0 = score_rows(Gs, as_, lam0)
        options.append((np.zeros_like(w), sc0, metrics.dcg_at_k(sc0, gain[r0:r1], sub, k=k)[0] / idcg[s]))
        best = max(range(len(options)), key=lambda j: (options[j][2], -j))
        weights[r0:r1], scores[r0:r1], realised[s] = options[best]


def _tie_orders(listed, gain, lo, hi):
    """Other orders of ``listed`` with the same DCG: each run of equal gains re-ordered by another key.

    The search breaks ties between equal-gain candidates by its own rule; a
    list that needs a forced tie (a target exactly on another candidate's
    fixed score, which the realisation's bisection may miss by an ulp) often
    has a twin, the same gains at the same places, that needs none: the
    fixed candidates first (decreasing ``lo``), or by midpoints, or in
    index order.
    """
    listed = np.asarray(listed, dtype=np.int64)
    g = gain[listed]
    keys = (lambda r: np.lexsort((r, -hi[r], -lo[r])), lambda r: np.lexsort((r, -(lo[r] + hi[r]))),
            lambda r: np.lexsort((r, -lo[r] - (hi[r] == lo[r]))), lambda r: np.argsort(r, kind="stable"))
    out = []
    for key in keys:
        alt = listed.copy()
        start = 0
        for p in range(1, listed.size + 1):
            if p == listed.size or g[p] != g[start]:
                alt[start:p] = listed[start:p][key(listed[start:p])]
                start = p
        if not any(np.array_equal(alt, o) for o in [listed, *out]):
            out.append(alt)
    return out


#: At most this many lists of the same gains are tried for one short sample (:func:`_gain_assignments`).
_MAX_ASSIGNMENTS = 720


def _gain_assignments(listed, gain, limit=_MAX_ASSIGNMENTS):
    """Other lists with the same gain at every position as ``listed``: equal-gain candidates permuted over its slots.

    Each gain's listed slots take an ordered pick of that gain's candidates,
    listed or not (a candidate of the same gain outside the list may take a
    listed slot); each such list has the DCG of ``listed``. The lists are
    generated lazily in a fixed order (``itertools.permutations`` per gain,
    gains in order of first appearance), distinct, without ``listed``
    itself, at most ``limit``: a sample with many candidates of one gain
    costs at most ``limit`` lists.
    """
    listed = np.asarray(listed, dtype=np.int64)
    by_gain = {}
    for p, j in enumerate(listed.tolist()):
        by_gain.setdefault(float(gain[j]), ([], []))[0].append(p)
    for j in np.setdiff1d(np.arange(gain.size), listed).tolist():
        if float(gain[j]) in by_gain:
            by_gain[float(gain[j])][1].append(j)
    slots = [(np.array(pos), listed[pos].tolist() + extra) for pos, extra in by_gain.values() if len(pos) + len(extra) > 1]
    out = []

    def pick(i, alt):
        if i == len(slots):
            if not np.array_equal(alt, listed):
                out.append(alt.copy())
            return
        pos, cands = slots[i]
        for chosen in itertools.permutations(cands, pos.size):
            alt[pos] = chosen
            pick(i + 1, alt)
            if len(out) >= limit:
                return
        alt[pos] = listed[pos]

    pick(0, listed.copy())
    return out


def _fragile_tie(G, a, lam, scores, gain, k):
    """Whether the top-k ranking of ``scores`` rests on an exact tie that a re-scoring from the features may break.

    A run of bitwise-equal scores reaching the top k, with two different
    gains in it, is *robust* only when every member sits at one stored
    feature (``lam`` a unit vector: Raw or one expert, whose fused feature
    is that feature exactly in every re-scoring) with the same dot and Gram
    diagonal: the shared-vector ties of bitwise-identical rows. A member
    anywhere else (a point hit by bisection) ties only in this arithmetic:
    ``verify``'s re-scoring from the features rounds differently, so such a
    list cannot be certified.
    """
    n = scores.size
    rank = np.lexsort((np.arange(n), -scores))
    unit = (np.count_nonzero(lam, axis=1) == 1) & (lam.max(axis=1) == 1.0)
    at = np.argmax(lam, axis=1)
    start = 0
    for p in range(1, n + 1):
        if p == n or scores[rank[p]] != scores[rank[start]]:
            run = rank[start:p]
            if start < k and run.size > 1 and np.unique(gain[run]).size > 1:
                if not np.all(unit[run]):
                    return True
                key = {(a[i, at[i]].tobytes(), G[i, at[i], at[i]].tobytes()) for i in run.tolist()}
                if len(key) > 1:
                    return True
            start = p
    return False


def _retry_ties(short, G, a, lo, hi, lam_lo, lam_hi, raw, gain, offsets, order, order_offsets, vertex, idcg, bound,
                weights, scores, realised, margin, k):
    """Realise another list of the same gains for the proven samples whose realisation fell short (in place).

    For each sample of ``short`` (its list proven optimal, its realised
    NDCG@k below the bound: a forced tie missed in floating point), other
    lists with the same gains at the same places (so the same DCG) are tried
    in turn: first the re-orderings of :func:`_tie_orders`, then every other
    assignment of equal-gain candidates to the list's slots
    (:func:`_gain_assignments`, at most ``_MAX_ASSIGNMENTS``). Each gets
    separation targets, the realisation of :func:`solvers.realise.hit_points`
    and re-scoring; the first whose realised NDCG@k reaches the bound
    without a fragile tie (:func:`_fragile_tie`) replaces the sample's
    weights and scores (only a re-scored list that reaches the bound can
    certify it). Samples with a row at a vertex (degenerate) are left as
    they are. A sample whose every optimal list needs a candidate moved onto
    another's score exactly stays bounded: no floating-point realisation of
    it survives re-scoring from the features.
    """
    for s in short:
        r0, r1 = int(offsets[s]), int(offsets[s + 1])
        if np.any(vertex[r0:r1]):
            continue
        listed = order[order_offsets[s]:order_offsets[s + 1]]
        sub = np.array([0, r1 - r0], dtype=np.int64)
        first = _tie_orders(listed, gain[r0:r1], lo[r0:r1], hi[r0:r1])
        tried = {x.tobytes() for x in first}
        rest = (x for x in _gain_assignments(listed, gain[r0:r1]) if x.tobytes() not in tried)
        for alt in itertools.chain(first, rest):
            try:
                sep = separation_targets(lo[r0:r1], hi[r0:r1], alt, preferred=raw[r0:r1], k=k)
            except ValueError:  # not reachable
                continue
            if sep.status == "not_separated":
                continue
            t = sep.solution
            lam_to = np.where((t >= raw[r0:r1])[:, None], lam_hi[r0:r1], lam_lo[r0:r1])
            lam = np.zeros_like(lam_to)
            lam[:, 0] = 1.0
            moved = np.flatnonzero(t != raw[r0:r1])
            if moved.size:
                lam[moved] = hit_points(G[r0:r1][moved], a[r0:r1][moved], lam[moved], lam_to[moved], t[moved])
            sc = score_rows(G[r0:r1], a[r0:r1], lam)
            value = metrics.dcg_at_k(sc, gain[r0:r1], sub, k=k)[0] / idcg[s]
            if value >= bound[s] - CERTIFY_TOL and not _fragile_tie(G[r0:r1], a[r0:r1], lam, sc, gain[r0:r1], k):
                w = lam[:, 1:].copy()
                w[w < 0] = 0.0
                weights[r0:r1], scores[r0:r1], realised[s], margin[s] = w, sc, value, sep.max_margin
                break


def _search_map(execution):
    """The top-k search's ``map_chunks``: None (this process) for one in-process job, else the execution's workers.

    Only a solve that is not itself chunked reaches here with several
    workers (the analyses' solves with reused intervals): the search's
    chunks then run on the execution's backend, outside its journal (they
    are not a step of it).
    """
    if execution is None or not execution.chunked:
        return None
    return functools.partial(map_chunks, execution=execution.replace(journal=None))


def _solve_exact(space, G, a, iou, offsets, *, timings, k=10, progress=False, checked=False,
                 intervals=None, rng=None, execution=None, **unknown):
    # ``rng`` is accepted for a uniform solver signature: the exact solver draws nothing
    if unknown:
        raise ValueError(f"the exact solver takes no option {', '.join(f'`{n}`' for n in sorted(unknown))}")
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
    # looked up when called (`topk.` prefix): a benchmark or test that wraps the public function sees these calls
    top = topk.solve_top_k_batch(lo, hi, gain, offsets, k=k, progress=progress, map_chunks=_search_map(execution))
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
        outer = topk.solve_top_k_batch(np.where(u, np.minimum(lo[sub_rows], -1.0), lo[sub_rows]),
                                  np.where(u, np.maximum(hi[sub_rows], 1.0), hi[sub_rows]),
                                  gain[sub_rows], sub, k=k, map_chunks=_search_map(execution))
        # the inner list is reachable whatever its search status: the outer
        # optimum bounds every reachable list, so equality certifies it
        ok = outer.status == "optimal"
        solved[check] = ok & (outer.value <= value[check] + SAME_VALUE)
        upper[check] = np.where(solved[check], value[check], np.where(ok, outer.value, np.nan))
    idcg = metrics.idcg_at_k(gain, offsets, k=k)
    scored = idcg > 0
    deg_sample = np.bincount(sample_of, weights=deg, minlength=n) > 0
    left_out = scored & deg_sample & ~solved  # not proven: realised as well as the tool can, bounded
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = np.where(scored, upper / np.where(scored, idcg, 1.0), np.nan)
    t0 = _tick(timings, "search", t0)
    margin = np.full(n, np.nan)
    # a degenerate sample that is not proven gets its inner list realised too (reachable and safely realisable)
    todo = np.flatnonzero(scored)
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
    if rows.size:
        # a target in the gap between the clear segments' interval and an
        # extending vertex is realised by the vertex (`inner_intervals`)
        t = targets[rows]
        free = vertex[rows] == 0  # not already at a chosen point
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
    scores = score_rows(G, a, lam)
    weights = lam[:, 1:].copy()
    weights[weights < 0] = 0.0
    # certified: the bound is proven optimal AND the realised weights, re-scored, reach it
    realised = np.full(n, np.nan)  # NDCG@k of the realised scores (ndcg_at_k's numbers; its IDCG is idcg)
    realised[scored] = metrics.dcg_at_k(scores, gain, offsets, k=k)[scored] / idcg[scored]
    if left_out.any():
        _best_known(space, G, a, iou, gain, offsets, idcg, np.flatnonzero(left_out), weights, scores, realised, k)
    short = np.flatnonzero(scored & solved & ~left_out & (realised < bound - CERTIFY_TOL))
    if short.size:
        _retry_ties(short, G, a, lo, hi, lam_lo, lam_hi, raw, gain, offsets, order, top.order_offsets, vertex,
                    idcg, bound, weights, scores, realised, margin, k)
    certified = scored & solved & (realised >= bound - CERTIFY_TOL)
    # a degenerate sample whose best weights known reach its outer bound (a proven upper bound over every
    # reachable list) is proven optimal after all: certified, no longer counted degenerate
    reached = left_out & np.isfinite(bound) & (realised >= bound - CERTIFY_TOL)
    certified |= reached
    left_out = left_out & ~reached
    n_tight = int(np.sum(margin[np.isfinite(margin)] < SEPARATION_TOL))
    _tick(timings, "realise", t0)
    return dict(weights=weights, scores=scores, bound=bound, margin=margin, n_tight=n_tight, degenerate=left_out,
                n_uncertified=int(np.sum(scored & ~solved & ~deg_sample)), certified=certified)

