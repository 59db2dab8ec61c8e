"""The expert-subset game: the oracle's value when only some experts may be used.

For a set :math:`S` of experts, :math:`v(S)` is the mean NDCG@10 over the
scored samples of a split of the oracle of a space (``unrestricted`` or
``single``) restricted to :math:`S` (``qmsr-oracle solve --experts S``), and
:math:`v(\\emptyset)` is Raw. Removal curves (:mod:`.removal`) and Shapley
values (:mod:`.shapley`) are functions of this game.

Reuse across subsets (exact solver)
-----------------------------------
If a solved superset :math:`T \\supseteq S` realised a sample's optimum with
weights that use only experts of :math:`S`, that solution is feasible over
:math:`S`; the optimum over :math:`S` is at most the optimum over :math:`T`
(a smaller action set), so it is attained and the sample's value over
:math:`S` is the one over :math:`T`. Only the other samples are solved again
(``solve_space(..., samples=...)``). This is the sample-level form of the
interval argument (a candidate's ``hi`` over :math:`S` equals its ``hi``
over :math:`T` when :math:`S` keeps every expert active at the point
attaining it, and likewise for ``lo``): the realised weights lie on the
segment from Raw to those points. A sample is reused only from a run that
certified it with a separation of at least ``SEPARATION_TOL`` (so its
realised NDCG@10 is its optimum), and subsets are best evaluated from the
largest down. ``tests/test_analyses.py`` checks the reused values against
fresh runs, bitwise.
"""

from __future__ import annotations

import time

import numpy as np

from qmsr_oracle.oracle import SEPARATION_TOL, solve_space
from qmsr_oracle.spaces import parse_space

__all__ = ["SubsetGame", "GAME_SPACES"]

#: The spaces a game may restrict (the ones with a search over expert weights).
GAME_SPACES = ("single", "unrestricted")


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
    reuse : bool
        Reuse the all-players solution on the samples it still solves (exact
        solver only; see the module docstring). The values do not depend on it.
    n_jobs, rng
        Passed to :func:`~qmsr_oracle.oracle.solve_space` (``rng``: the
        surrogate's seed, the same for every subset).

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
    subsets_solved : int
        Distinct subsets evaluated (the empty set and the full set included).
    """

    def __init__(self, stats, *, space="unrestricted", solver="exact", split="test", players=None,
                 reuse=True, n_jobs=1, rng=0):
        self.rows = _game_iv(stats, space, solver, split)
        self.stats, self.space, self.solver, self.split = stats, space, solver, split
        self.n_jobs, self.rng = n_jobs, rng
        if players is None:
            players = stats.experts
        self.players = parse_space(space, stats.experts, experts=players).allowed
        if not self.players:
            raise ValueError("`--experts`: the game needs at least one expert; found none")
        self.reuse = bool(reuse) and solver == "exact"
        self.interval_solves = 0
        self.search_solves = 0
        self.seconds = 0.0
        self._memo: dict[int, float] = {}
        self._full = (1 << len(self.players)) - 1
        t0 = time.perf_counter()
        raw = solve_space(stats, parse_space("raw", stats.experts), split=split)
        self.scored = np.isfinite(raw.ndcg)
        self._memo[0] = float(raw.summary.metrics["ndcg@10"])
        self._solved: list = []  # (mask, ndcg [n], players used [n]) of the solved subsets, in order
        full = self._solve(self._full, None)
        self._memo[self._full] = float(full.summary.metrics["ndcg@10"])
        if self.reuse:
            self._record(self._full, full, np.arange(self.rows.size), full.ndcg.copy(),
                         np.full(self.rows.size, -1, dtype=np.int64))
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
        rows = self.rows if samples is None else self.rows[samples]
        run = solve_space(self.stats, self._space(mask), solver=self.solver, split=self.split, n_jobs=self.n_jobs,
                          rng=self.rng, samples=None if samples is None else rows)
        if self.solver == "exact":  # the surrogate computes no intervals; its "search" is the optimisation
            self.interval_solves += int(run.pair_offsets[-1])
        self.search_solves += int(rows.size)
        return run

    def _record(self, mask, run, samples, ndcg, need):
        """Store the per-sample solution of subset ``mask``: values and the players they use (-1: never reuse)."""
        fresh = np.full(samples.size, -1, dtype=np.int64)
        if run.bound is not None:  # exact: reusable where certified and separated
            cols = np.array([1 + self.stats.experts.index(p) for p in self.players])
            used = (run.weights[:, cols - 1] > 0).astype(np.int64) @ (np.int64(1) << np.arange(self.K, dtype=np.int64))
            sample_of = np.repeat(np.arange(samples.size), np.diff(run.pair_offsets))
            uses = np.zeros(samples.size, dtype=np.int64)
            np.bitwise_or.at(uses, sample_of, used)
            ok = np.isfinite(run.bound) & (run.margin >= SEPARATION_TOL)
            fresh = np.where(ok, uses, -1)
        fresh = np.where(self.scored[samples], fresh, 0)  # unscored samples: NaN whatever the subset
        need[samples] = fresh
        self._solved.append((mask, ndcg, need))

    # ------------------------------------------------------------------
    def value(self, mask: int) -> float:
        """:math:`v(S)` for the subset with bit mask ``mask`` (memoised)."""
        mask = int(mask)
        if not 0 <= mask <= self._full:
            raise ValueError(f"`mask` must be in [0, {self._full}]; found {mask}")
        if mask in self._memo:
            return self._memo[mask]
        t0 = time.perf_counter()
        if not self.reuse:
            v = float(self._solve(mask, None).summary.metrics["ndcg@10"])
        else:
            ndcg = np.full(self.rows.size, np.nan)
            need = np.full(self.rows.size, -1, dtype=np.int64)
            todo = np.ones(self.rows.size, dtype=bool)
            for t_mask, t_ndcg, t_need in self._solved:  # supersets, in the order they were solved
                if t_mask & mask != mask:
                    continue
                take = todo & (t_need >= 0) & (t_need & ~mask == 0)
                ndcg[take], need[take] = t_ndcg[take], t_need[take]
                todo &= ~take
            again = np.flatnonzero(todo)
            run = None
            if again.size:
                run = self._solve(mask, again)
                ndcg[again] = run.ndcg
                self._record(mask, run, again, ndcg, need)
            else:
                self._solved.append((mask, ndcg, need))
            # the same reduction as metrics.evaluate: mean over the scored samples, in sample order
            v = float(ndcg[self.scored].mean()) if self.scored.any() else float("nan")
        self._memo[mask] = v
        self.seconds += time.perf_counter() - t0
        return v

    def value_of(self, names) -> float:
        """:math:`v(S)` for a collection of player names."""
        return self.value(self.mask_of(names))

    def counts(self) -> dict:
        """Work done so far: subsets, interval and search solves, seconds."""
        return {"subsets_solved": self.subsets_solved, "interval_solves": self.interval_solves,
                "search_solves": self.search_solves, "seconds": self.seconds}
