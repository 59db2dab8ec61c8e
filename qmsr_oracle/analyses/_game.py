"""The expert-subset game: the oracle's value when only some experts may be used.

For a set :math:`S` of experts, :math:`v(S)` is the mean NDCG@10 over the
scored samples of a split of the oracle of a space (``unrestricted`` or
``single``) restricted to :math:`S` (``qmsr-oracle solve --experts S``), and
:math:`v(\\emptyset)` is Raw. Removal curves (:mod:`.removal`) and Shapley
values (:mod:`.shapley`) are functions of this game.

Reuse across subsets (exact solver)
-----------------------------------
Two rules, both exact (``tests/test_analyses.py`` checks every subset's
values against fresh runs, bitwise). Subsets are best evaluated from the
largest down.

*Candidates* (issue 9 §1). A candidate's ``hi`` over :math:`S` is its
``hi`` over a solved superset :math:`T` when :math:`S` keeps every expert
active at the point attaining it (the cone projection, or the best vertex),
and its ``lo`` likewise (the argmin vertex, or the projection of
:math:`-\\hat T`): the extreme over :math:`T` is feasible over :math:`S`
and no point of :math:`S` beats it. ``single``: ``hi``/``lo`` over
:math:`S` are the best/worst of the per-expert segment extremes over the
experts of :math:`S` (first best on ties), so the segment attaining them
over :math:`T`, if kept, attains them over :math:`S` with the same point;
``unrestricted``: the NNLS optimum supported in :math:`S` is the optimum
over :math:`S` (its KKT conditions over :math:`S` are a subset of those
over :math:`T`). The reused row carries the same point (``lam_lo``,
``lam_hi``), hence the same score, bit for bit. Degenerate rows (their
inner intervals depend on every allowed expert) and rows whose NNLS stopped
at its iteration limit are always recomputed. A sample none of whose
candidates' intervals changed is not searched again (its search and
realisation depend on its rows' intervals only: it keeps its value over
:math:`T`); the others are searched with the reused intervals and fresh
ones for the candidates that lost an expert
(``solve_space(..., intervals=...)``). Sources: the full set and the last
``SOURCES`` subsets solved or looked up.

*Samples*. If a solved superset :math:`T` realised a sample's optimum with
weights that use only experts of :math:`S`, that solution is feasible over
:math:`S`; the optimum over :math:`S` is at most the optimum over :math:`T`
(a smaller action set), so it is attained and the sample's value over
:math:`S` is the one over :math:`T`. A sample is reused so only from a run
that certified it with a separation of at least ``SEPARATION_TOL`` (so its
realised NDCG@10 is its optimum).

``interval_solves`` counts the candidate rows whose interval was computed,
``search_solves`` the samples searched (all subsets together).
"""

from __future__ import annotations

import time

import numpy as np

from solvers.ragged import ragged_rows
from qmsr_oracle.spaces import searched_kinds
from qmsr_oracle.oracle import SEPARATION_TOL, solve_space
from qmsr_oracle.oracle._exact import space_intervals
from qmsr_oracle.spaces import parse_space
from solvers.intervals import STATUS_OPTIMAL, IntervalResult

__all__ = ["SubsetGame", "GAME_SPACES", "SOURCES"]

#: Interval sources kept besides the full set (the most recently solved or
#: looked-up subsets); each holds the intervals of every candidate pair.
SOURCES = 4

#: The spaces a game may restrict (the ones with a search over expert weights).
GAME_SPACES = searched_kinds()  # the searched kinds of qmsr_oracle.spaces.KINDS


def _game_iv(stats, space, solver, split):
    if space not in GAME_SPACES:
        raise ValueError(f"`space`: the subset game needs one of {', '.join(GAME_SPACES)}; found `{space}`")
    if solver not in ("exact", "surrogate"):
        raise ValueError(f"`--solver`: unknown solver `{solver}`; choose one of exact, surrogate")
    if split not in ("test", "train", "val", "all"):
        raise ValueError(f"`--split` must be one of test, train, val, all; found `{split}`")
    rows = stats.select(split)
    if rows.size == 0:
        raise ValueError(f"`--split`: the cache has no `{split}` samples")
    return rows


class _Source:
    """Intervals of every candidate pair of the split over one solved subset, and its sample values.

    ``sup``: players active at ``lam_lo`` or ``lam_hi`` (bit mask); ``ok``:
    the row is known (computed or reused over this subset), not degenerate,
    and its NNLS finished: only such rows are reused.
    """

    __slots__ = ("mask", "lo", "hi", "lam_lo", "lam_hi", "sup", "ok", "ndcg", "need", "cert")

    def __init__(self, mask, n_pairs, n_vertices, ndcg, need, cert):
        self.mask, self.ndcg, self.need, self.cert = mask, ndcg, need, cert
        self.lo = np.zeros(n_pairs)
        self.hi = np.zeros(n_pairs)
        self.lam_lo = np.zeros((n_pairs, n_vertices))
        self.lam_hi = np.zeros((n_pairs, n_vertices))
        self.sup = np.zeros(n_pairs, dtype=np.int64)
        self.ok = np.zeros(n_pairs, dtype=bool)

    def take(self, pairs, other, other_pairs):
        """Copy rows ``other_pairs`` of source ``other`` into rows ``pairs``."""
        for name in ("lo", "hi", "lam_lo", "lam_hi", "sup", "ok"):
            getattr(self, name)[pairs] = getattr(other, name)[other_pairs]

    def reusable(self, mask):
        """Rows whose interval over the subset ``mask`` (of this one) is this source's."""
        return self.ok & (self.sup & ~np.int64(mask) == 0)


class SubsetGame:
    """:math:`v(S)`, memoised, with the solves it needed counted.

    Parameters
    ----------
    stats : Stats
    space : {"unrestricted", "single"}
    solver : {"exact", "surrogate"}
    split : {"test", "train", "val", "all"}
    players : sequence of str, optional
        The experts of the game (default: all of the cache's); the others are
        never used.
    reuse : bool or "samples"
        Reuse intervals and sample values of solved supersets (exact solver
        only; see the module docstring); ``"samples"``: the sample rule only
        (the benchmark's baseline). The values do not depend on it.
    execution, rng
        Passed to :func:`~qmsr_oracle.oracle.solve_space` (``rng``: the
        surrogate's seed, the same for every subset).
    options : dict, optional
        The surrogate's options (``SurrogateOptions`` fields), passed to
        every subset's solve (surrogate solver only).

    Attributes
    ----------
    players : tuple of str
        In cache order. Subsets are bit masks over this tuple (bit ``i`` for
        ``players[i]``).
    v_raw, v_all : float
        :math:`v(\\emptyset)` (Raw) and :math:`v(\\text{players})`.
    interval_solves : int
        Candidate rows whose interval was computed (all subsets together;
        0 for the surrogate).
    search_solves : int
        Samples searched, or optimised by the surrogate (all subsets together).
    closure_solves : int
        Bounded samples solved over subsets of a subset to close the game
        under subsets (:meth:`_closed_value`; exact solver only).
    subsets_solved : int
        Distinct subsets evaluated (the empty set and the full set included).
    """

    def __init__(self, stats, *, space="unrestricted", solver="exact", split="test", players=None,
                 reuse=True, execution=None, rng=0, options=None):
        self.rows = _game_iv(stats, space, solver, split)
        self.options = dict(options or {}) if solver == "surrogate" else {}
        self.stats, self.space, self.solver, self.split = stats, space, solver, split
        self.execution, self.rng = execution, rng
        if players is None:
            players = stats.experts
        self.players = parse_space(space, stats.experts, experts=players).allowed
        if not self.players:
            raise ValueError("`--experts`: the game needs at least one expert; found none")
        if reuse not in (True, False, "samples"):
            raise ValueError(f"`reuse` must be True, False or 'samples'; found {reuse!r}")
        self.reuse = bool(reuse) and solver == "exact"
        self._candidates = reuse is True  # the candidate rule (interval sources)
        self.interval_solves = 0
        self.search_solves = 0
        self.closure_solves = 0
        self.seconds = 0.0
        self._memo: dict[int, float] = {}
        self._n_bounded: dict[int, int] = {}  # per subset: scored samples whose value is a lower bound
        self._own: dict[int, np.ndarray] = {}  # per subset: the oracle's own value per sample (NaN: not solved)
        self._full = (1 << len(self.players)) - 1
        t0 = time.perf_counter()
        raw = solve_space(stats, parse_space("raw", stats.experts), split=split)
        self.scored = np.isfinite(raw.ndcg)
        self._raw_ndcg = raw.ndcg
        self._memo[0] = float(raw.summary.metrics["ndcg@10"])
        self._n_bounded[0] = 0  # Raw is what it is: nothing to bound
        self._solved: list = []  # (mask, ndcg [n], players used [n]) of the solved subsets, in order
        self._sources: list = []  # interval sources, most recent first (the full set apart)
        if self.reuse:
            self._pairs, self._offsets = stats.pairs_of(self.rows)
            self._sample_of = np.repeat(np.arange(self.rows.size), np.diff(self._offsets))
            self._cols = np.array([1 + stats.experts.index(p) for p in self.players], dtype=np.int64)
            self._bits = np.int64(1) << np.arange(self.K, dtype=np.int64)
            ndcg = np.full(self.rows.size, np.nan)
            need = np.full(self.rows.size, -1, dtype=np.int64)
            cert = np.zeros(self.rows.size, dtype=bool)
            self._full_source = self._solve_reusing(self._full, np.arange(self.rows.size), [], ndcg, need, cert)
        else:
            ndcg, cert = self._fresh(self._full)
        v = self._closed_value(self._full, ndcg, cert)
        self._memo[self._full] = v
        self.seconds += time.perf_counter() - t0

    # ------------------------------------------------------------------
    @property
    def K(self) -> int:
        return len(self.players)

    @property
    def v_raw(self) -> float:
        return self._memo[0]

    @property
    def v_all(self) -> float:
        return self._memo[self._full]

    @property
    def subsets_solved(self) -> int:
        return len(self._memo)

    def mask_of(self, names) -> int:
        """Bit mask of a collection of player names."""
        m = 0
        for e in names:
            m |= 1 << self.players.index(e)
        return m

    def names_of(self, mask: int) -> tuple[str, ...]:
        return tuple(p for i, p in enumerate(self.players) if mask >> i & 1)

    # ------------------------------------------------------------------
    def _space(self, mask):
        return parse_space(self.space, self.stats.experts, experts=list(self.names_of(mask)))

    def _solve(self, mask, samples):
        """Fresh run of subset ``mask`` on ``samples`` (indices into ``rows``; None: all)."""
        rows = self.rows if samples is None else self.rows[samples]
        run = solve_space(self.stats, self._space(mask), solver=self.solver, split=self.split, execution=self.execution,
                          rng=self.rng, samples=None if samples is None else rows, **self.options)
        if self.solver == "exact":  # the surrogate computes no intervals; its "search" is the optimisation
            self.interval_solves += int(run.pair_offsets[-1])
        self.search_solves += int(rows.size)
        return run

    def _fresh(self, mask):
        """(ndcg, certified) per sample of a fresh run of subset ``mask`` (the surrogate certifies nothing)."""
        run = self._solve(mask, None)
        cert = run.certified if run.certified is not None else np.zeros(self.rows.size, dtype=bool)
        return run.ndcg, cert

    def known_masks(self):
        """The subsets whose value is known (solved or seeded)."""
        return tuple(self._memo)

    def n_bounded(self, mask: int):
        """Scored samples whose value over ``mask`` is a lower bound, not a certified optimum (None: seeded)."""
        return self._n_bounded.get(int(mask))

    def _own_values(self, mask, samples):
        """The oracle's own realised NDCG@10 over ``mask`` of the samples ``samples`` (positions in ``rows``)."""
        if mask == 0:
            return self._raw_ndcg[samples]
        known = self._own.get(mask)
        if known is None:
            known = self._own[mask] = np.full(self.rows.size, np.nan)
        missing = samples[np.isnan(known[samples])]  # ``samples`` are scored: their values are finite
        if missing.size:  # counted apart: the reuse rules' counts stay theirs
            rows = self.rows[missing]
            known[missing] = solve_space(self.stats, self._space(mask), solver="exact", split=self.split,
                                         execution=self.execution, samples=rows).ndcg
            self.closure_solves += int(missing.size)
        return known[samples]

    def _closed_value(self, mask, ndcg, cert):
        """:math:`v(S)` from the per-sample values over ``mask``, closed under subsets (monotone by construction).

        Weights realised with the experts of a subset :math:`T \\subseteq S`
        are feasible over :math:`S` (the other experts at weight 0). A
        certified sample's value is its optimum over :math:`S`, at least any
        value realised over a subset. A bounded one (not certified: a
        degenerate sample, a search limit, a realisation short of its
        bound) takes the best value the
        oracle realises over any subset of :math:`S` (each subset's own run
        on those samples: the same per-sample numbers whatever the order in
        which subsets are asked). So :math:`v(S \\cup \\{e\\}) \\ge v(S)`
        for every sample, and the value does not depend on the order of the
        analysis. The count of bounded samples is kept (:meth:`n_bounded`).
        The exact solver only: every value of the surrogate is a lower bound
        (all counted bounded), and its per-sample results depend on the
        samples solved with them, so its game is not closed.
        """
        ndcg = np.asarray(ndcg, dtype=np.float64)
        bounded = self.scored & ~np.asarray(cert, dtype=bool)
        self._n_bounded[mask] = int(bounded.sum())
        out = ndcg
        if self.solver != "exact":  # the surrogate's values depend on its groups: not closed (all bounded)
            return float(out[self.scored].mean()) if self.scored.any() else float("nan")
        self._own[mask] = ndcg.copy()
        idx = np.flatnonzero(bounded)
        if idx.size and mask:
            best = ndcg[idx].copy()
            sub = (mask - 1) & mask
            while True:  # every proper subset, the empty one (Raw) last
                best = np.maximum(best, self._own_values(sub, idx))
                if sub == 0:
                    break
                sub = (sub - 1) & mask
            out = ndcg.copy()
            out[idx] = best
        # the same reduction as metrics.evaluate: mean over the scored samples, in sample order
        return float(out[self.scored].mean()) if self.scored.any() else float("nan")

    def _solve_reusing(self, mask, again, sources, ndcg, need, cert):
        """Search the samples ``again`` over ``mask`` with the intervals of ``sources`` where they hold.

        Fills ``ndcg`` and ``need`` at ``again``; returns the new source of
        ``mask`` (rows of ``again``; the caller copies the rows it reused).
        """
        space = self._space(mask)
        pairs, sub = ragged_rows(self._offsets, again)
        m = pairs.size
        src = _Source(mask, self._pairs.size, len(self.stats.experts) + 1, ndcg, need, cert)
        lo, hi = np.empty(m), np.empty(m)
        lam_lo, lam_hi = np.empty((m, src.lam_lo.shape[1])), np.empty((m, src.lam_hi.shape[1]))
        status = np.full(m, STATUS_OPTIMAL, dtype="<U8")
        degenerate = np.zeros(m, dtype=bool)
        have = np.zeros(m, dtype=bool)
        for t in sources:  # the first source that holds a row gives it
            r = np.flatnonzero(~have & t.reusable(mask)[pairs])
            lo[r], hi[r], lam_lo[r], lam_hi[r] = t.lo[pairs[r]], t.hi[pairs[r]], t.lam_lo[pairs[r]], t.lam_hi[pairs[r]]
            have[r] = True
        new = np.flatnonzero(~have)
        if new.size:
            p = self._pairs[pairs[new]]
            iv = space_intervals(space, self.stats.gram[self.stats.pair_candidate[p]], self.stats.a[p])
            lo[new], hi[new], lam_lo[new], lam_hi[new] = iv.lo, iv.hi, iv.lam_lo, iv.lam_hi
            status[new], degenerate[new] = iv.status, iv.degenerate
            self.interval_solves += int(new.size)
        ivs = IntervalResult(status=status, lo=lo, hi=hi, lam_lo=lam_lo, lam_hi=lam_hi, degenerate=degenerate)
        run = solve_space(self.stats, space, solver="exact", split=self.split, execution=self.execution,
                          samples=self.rows[again], intervals=ivs)
        if not np.array_equal(run.pair_offsets, sub):  # the statistics' pair order is the game's
            raise RuntimeError("the oracle's pairs differ from the game's")
        self.search_solves += int(again.size)
        ndcg[again] = run.ndcg
        cert[again] = run.certified
        self._record(run, again, need)
        src.lo[pairs], src.hi[pairs], src.lam_lo[pairs], src.lam_hi[pairs] = lo, hi, lam_lo, lam_hi
        nz = (lam_lo[:, self._cols] != 0) | (lam_hi[:, self._cols] != 0)
        src.sup[pairs] = (nz * self._bits).sum(axis=1)
        src.ok[pairs] = (status == STATUS_OPTIMAL) & ~degenerate
        self._solved.append((mask, ndcg, need, cert))
        return src

    def _record(self, run, samples, need):
        """``need`` at ``samples``: the players their realised weights use (-1: never reuse the value)."""
        cols = self._cols
        used = (run.weights[:, cols - 1] > 0).astype(np.int64) @ self._bits
        sample_of = np.repeat(np.arange(samples.size), np.diff(run.pair_offsets))
        uses = np.zeros(samples.size, dtype=np.int64)
        np.bitwise_or.at(uses, sample_of, used)
        # certified only: a bounded sample's value (a degenerate one's best weights known) is not its optimum
        ok = run.certified & np.isfinite(run.bound) & (run.margin >= SEPARATION_TOL)
        fresh = np.where(ok, uses, -1)
        need[samples] = np.where(self.scored[samples], fresh, 0)  # unscored samples: NaN whatever the subset

    def _touch(self, src):
        """Put ``src`` first among the kept sources (dropping the oldest beyond ``SOURCES``)."""
        if src is self._full_source or not self._candidates:
            return
        self._sources = [src] + [s for s in self._sources if s is not src][:SOURCES - 1]

    # ------------------------------------------------------------------
    def value(self, mask: int) -> float:
        """:math:`v(S)` for the subset with bit mask ``mask`` (memoised)."""
        mask = int(mask)
        if not 0 <= mask <= self._full:
            raise ValueError(f"`mask` must be in [0, {self._full}]; found {mask}")
        if mask in self._memo:
            if self.reuse:
                for src in self._sources:
                    if src.mask == mask:
                        self._touch(src)
                        break
            return self._memo[mask]
        t0 = time.perf_counter()
        if not self.reuse:
            v = self._closed_value(mask, *self._fresh(mask))
        else:
            v = self._value_reusing(mask)
        self._memo[mask] = v
        self.seconds += time.perf_counter() - t0
        return v

    def _value_reusing(self, mask):
        n = self.rows.size
        ndcg = np.full(n, np.nan)
        need = np.full(n, -1, dtype=np.int64)
        cert = np.zeros(n, dtype=bool)
        todo = np.ones(n, dtype=bool)
        for t_mask, t_ndcg, t_need, t_cert in self._solved:  # sample rule: supersets, in the order they were solved
            if t_mask & mask != mask:
                continue
            take = todo & (t_need >= 0) & (t_need & ~mask == 0)
            ndcg[take], need[take], cert[take] = t_ndcg[take], t_need[take], t_cert[take]
            todo &= ~take
        sources = [t for t in self._sources + [self._full_source] if t.mask & mask == mask] if self._candidates else []
        kept = []  # (source, its samples whose every interval holds over mask)
        for t in sources:  # candidate rule: samples none of whose intervals changed
            if not todo.any():
                break
            changed = np.bincount(self._sample_of, weights=~t.reusable(mask), minlength=n) > 0
            whole = np.flatnonzero(todo & ~changed)
            if whole.size:
                ndcg[whole], need[whole], cert[whole] = t.ndcg[whole], t.need[whole], t.cert[whole]
                todo[whole] = False
                kept.append((t, whole))
        again = np.flatnonzero(todo)
        if again.size:
            src = self._solve_reusing(mask, again, sources, ndcg, need, cert)
        else:
            src = _Source(mask, self._pairs.size, len(self.stats.experts) + 1, ndcg, need, cert)
            self._solved.append((mask, ndcg, need, cert))
        for t, whole in kept:
            p, _ = ragged_rows(self._offsets, whole)
            src.take(p, t, p)
        self._touch(src)
        return self._closed_value(mask, ndcg, cert)

    def seed(self, mask: int, value: float) -> None:
        """Record :math:`v(S)` computed elsewhere (an earlier run's result on the same cache): memo only.

        A subset already known must have exactly this value.
        """
        mask = int(mask)
        if not 0 <= mask <= self._full:
            raise ValueError(f"`mask` must be in [0, {self._full}]; found {mask}")
        value = float(value)
        if mask in self._memo and self._memo[mask] != value:
            raise ValueError(f"v({', '.join(self.names_of(mask)) or 'Raw'}) = {self._memo[mask]!r} here, "
                             f"{value!r} in the earlier result")
        self._memo[mask] = value

    def value_of(self, names) -> float:
        """:math:`v(S)` for a collection of player names."""
        return self.value(self.mask_of(names))

    def counts(self) -> dict:
        """Work done so far: subsets, interval and search solves, seconds."""
        return {"subsets_solved": self.subsets_solved, "interval_solves": self.interval_solves,
                "search_solves": self.search_solves, "closure_solves": self.closure_solves, "seconds": self.seconds}
