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
allow (``solvers.exact_ranking``), certified optimal. The optimum is then
realised: target scores with the widest common separation
(``separation_targets``), Raw kept wherever it already satisfies its
constraints, and weights hitting each target by bisection along the path from
Raw to the interval's extreme point (``solvers.realise``).

The ``surrogate`` solver is the paper's method (LambdaNDCG@10, Eq. 15): its
value is a lower bound of the exact optimum.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from qmsr_oracle import metrics
from qmsr_oracle.spaces import Space
from qmsr_oracle._progress import progress_bar
from solvers.exact_ranking import separation_targets, solve_top_k_batch
from solvers.intervals import hull_intervals, score_of, segment_intervals
from solvers.realise import hit_scores

__all__ = ["OracleRun", "SOLVERS", "solve_space", "SEPARATION_TOL"]

#: Separations below this may not survive re-scoring in floating point.
SEPARATION_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class OracleRun:
    """Result of one oracle run over the samples of a split.

    Attributes
    ----------
    status : str
        ``"optimal"`` (exact, every sample certified), ``"solved"`` (surrogate
        or fixed space), or a warning status (``"degenerate"``).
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
        Certified optimal NDCG@10 (exact solver only; NaN where unscored).
    margin : ndarray float64 [n] or None
        Widest common separation of the optimal list (exact solver only).
    summary : metrics.MetricSummary
        Means of the realised metrics over scored samples.
    n_tight : int
        Samples whose optimal list needs separations below ``SEPARATION_TOL``
        (realised and certified values may differ there).
    n_degenerate : int
        Samples with a candidate whose reachable scores are not an interval
        (origin in the hull); they keep Raw and are left out of the bound.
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


def _solve_exact(space, G, a, iou, offsets, *, timings, k=10, n_jobs=1, progress=False, **_):
    t0 = time.perf_counter()
    n = offsets.size - 1
    mask = space.vertex_mask
    iv = segment_intervals(G, a, allowed=mask) if space.kind == "single" else hull_intervals(G, a, allowed=mask)
    t0 = _tick(timings, "intervals", t0)
    sample_of = np.repeat(np.arange(n), np.diff(offsets))
    degenerate = np.zeros(n, dtype=bool)
    if np.any(iv.degenerate):
        degenerate[np.unique(sample_of[iv.degenerate])] = True
    lo, hi = iv.lo.copy(), iv.hi.copy()
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    # a degenerate sample keeps Raw: its candidates are frozen at the Raw score
    frozen = degenerate[sample_of]
    lo[frozen] = hi[frozen] = raw[frozen]
    top = solve_top_k_batch(lo, hi, iou.astype(np.float64), offsets, k=k, n_jobs=n_jobs, progress=progress)
    idcg = metrics.idcg_at_k(iou, offsets, k=k)
    scored = idcg > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = np.where(scored & ~degenerate, top.value / np.where(scored, idcg, 1.0), np.nan)
    t0 = _tick(timings, "search", t0)
    targets = raw.copy()
    margin = np.full(n, np.nan)
    for s in np.flatnonzero(scored & ~degenerate):
        r0, r1 = offsets[s], offsets[s + 1]
        order = top.order[top.order_offsets[s]:top.order_offsets[s + 1]]
        sep = separation_targets(lo[r0:r1], hi[r0:r1], order, preferred=raw[r0:r1], k=k)
        targets[r0:r1] = sep.solution
        margin[s] = sep.max_margin
    up = targets >= raw
    lam_to = np.where(up[:, None], iv.lam_hi, iv.lam_lo)
    lam_from = np.zeros_like(lam_to)
    lam_from[:, 0] = 1.0
    moved = targets != raw
    lam = lam_from.copy()
    if np.any(moved):
        hit = hit_scores(G[moved], a[moved], lam_from[moved], lam_to[moved], targets[moved])
        lam[moved] = hit.solution
    scores = score_of(G, a, lam)
    weights = lam[:, 1:].copy()
    weights[weights < 0] = 0.0
    n_tight = int(np.sum(margin[np.isfinite(margin)] < SEPARATION_TOL))
    _tick(timings, "realise", t0)
    return dict(weights=weights, scores=scores, bound=bound, margin=margin, n_tight=n_tight, degenerate=degenerate)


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
    status = "degenerate" if n_deg else ("optimal" if used == "exact" else "solved")
    return OracleRun(status=status, space=space, solver=used, split=split if samples is None else "custom",
                     samples=rows, pair_offsets=offsets, weights=out["weights"], scores=out["scores"], iou=iou,
                     ndcg=ndcg, bound=out["bound"], margin=out["margin"], summary=summary,
                     n_tight=out["n_tight"], n_degenerate=n_deg, timings=timings, options=dict(options, k=k))
