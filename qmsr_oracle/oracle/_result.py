"""The result of an oracle run (:class:`OracleRun`), the certification tolerances, and :func:`finish_run`."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from qmsr_oracle import metrics
from qmsr_oracle.spaces import Space

__all__ = ["SEPARATION_TOL", "CERTIFY_TOL", "OracleRun", "finish_run"]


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
        an interval) whose list could not be proven optimal; they get the
        best weights known (the inner list's realisation, the surrogate's run
        on the sample alone, or Raw, whichever realises most) and are bounded
        (``bound`` from the ``[-1, 1]`` search; one whose best weights reach
        that bound is certified instead). A degenerate sample is certified, and solved
        like any other, when the search over safely realisable inner
        intervals matches the search with ``[-1, 1]`` for the degenerate
        candidates (``docs/theory/edge-cases.md``).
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


def _tick(timings, key, t0):
    t = time.perf_counter()
    timings[key] = timings.get(key, 0.0) + (t - t0)
    return t


def finish_run(out: dict, *, space, solver, split, rows, iou, offsets, timings, options, k, cache_rows,
               evaluated=None) -> OracleRun:
    """The :class:`OracleRun` of a solver's results ``out`` over the samples ``rows`` (metrics, status).

    ``evaluated``: ``(ndcg, summary)`` computed already (a streamed solve
    evaluates chunk by chunk, :mod:`qmsr_oracle.oracle._chunked`; its run's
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

