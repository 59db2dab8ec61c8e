"""Shapley values of the experts in the subset game.

For the game :math:`v(S)` of :mod:`._game` over the K experts (players),
the Shapley value of expert :math:`i` is

.. math::

    \\phi_i = \\sum_{S \\subseteq N \\setminus \\{i\\}}
    \\frac{|S|!\\,(K - |S| - 1)!}{K!}\\,\\big(v(S \\cup \\{i\\}) - v(S)\\big)
    = \\mathbb E_{\\pi}\\big[v(P_i^\\pi \\cup \\{i\\}) - v(P_i^\\pi)\\big],

with :math:`P_i^\\pi` the experts before :math:`i` in a uniformly random
order :math:`\\pi` [1]_. The values add up to :math:`v(N) - v(\\emptyset)`
(efficiency), the oracle's gain over Raw.

* ``exact``: all :math:`2^K` subsets (evaluated from the largest down, so the
  reuse of :mod:`._game` applies), then the sum above.
* ``permutation``: the mean of the marginal contributions over sampled
  orders [2]_, with a 95% confidence interval (``mean +- t sd / sqrt(m)``
  over ``m`` orders, ``t`` the Student quantile with ``m - 1`` degrees of
  freedom: wide when few orders fit the budget; an expert whose sampled
  contributions all agree gets a zero-width interval). Every order's contributions add up to
  :math:`v(N) - v(\\emptyset)`, so the estimate is efficient too.
* ``auto``: exact when a pilot (one random subset of each size, timed; it
  stops as soon as its extrapolation exceeds the budget) predicts it fits
  the time budget, permutation sampling within the budget otherwise (at
  least two orders, so the budget can be exceeded by up to two orders' worth
  of new subsets).

References
----------
.. [1] L. S. Shapley, "A value for n-person games", *Contributions to the
   Theory of Games II*, 1953.
.. [2] J. Castro, D. Gomez and J. Tejada, "Polynomial calculation of the
   Shapley value based on sampling", *Computers & Operations Research* 36(5),
   2009.

Examples
--------
>>> v = lambda m: float(bin(m).count("1") >= 2)   # majority of three players
>>> shapley_exact(3, v).round(6).tolist()
[0.333333, 0.333333, 0.333333]
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from qmsr_oracle.analyses._game import SubsetGame

__all__ = ["METHODS", "ShapleyResult", "expert_shapley", "shapley_exact", "shapley_permutation"]

METHODS = ("auto", "exact", "permutation")

#: Coverage of the permutation estimate's interval.
_LEVEL = 0.95


def _n_players_iv(n):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"`n_players` must be a positive integer; found {n!r}")
    return int(n)


def shapley_exact(n_players, v) -> np.ndarray:
    """Exact Shapley values of a game over ``n_players`` players.

    Parameters
    ----------
    n_players : int
    v : callable
        ``v(mask) -> float`` for a bit mask of players (bit ``i`` for player ``i``).

    Returns
    -------
    ndarray float64 [n_players]
    """
    n = _n_players_iv(n_players)
    masks = sorted(range(1 << n), key=lambda m: (-bin(m).count("1"), m))  # largest subsets first
    values = np.empty(1 << n)
    for m in masks:
        values[m] = v(m)
    size = np.array([bin(m).count("1") for m in range(1 << n)])
    weight = np.array([math.factorial(s) * math.factorial(n - s - 1) / math.factorial(n) if s < n else 0.0
                       for s in range(n + 1)])
    phi = np.zeros(n)
    for i in range(n):
        without = np.array([m for m in range(1 << n) if not m >> i & 1])
        phi[i] = np.sum(weight[size[without]] * (values[without | 1 << i] - values[without]))
    return phi


@dataclass(frozen=True)
class PermutationEstimate:
    """Result of :func:`shapley_permutation`: ``values``, ``ci`` [n, 2], ``n_permutations``."""

    values: np.ndarray
    ci: np.ndarray
    n_permutations: int


def shapley_permutation(n_players, v, *, n_permutations=None, time_budget=None, rng=0) -> PermutationEstimate:
    """Permutation-sampling estimate of the Shapley values, with 95% intervals.

    Parameters
    ----------
    n_players : int
    v : callable
        As in :func:`shapley_exact`.
    n_permutations : int, optional
        Number of sampled orders; with ``time_budget``, the most.
    time_budget : float, optional
        Seconds: stop after the first order that ends past it (at least two orders).
    rng : int or numpy Generator
        The orders are the first ones of this stream, so a run with
        ``n_permutations`` set repeats bitwise.
    """
    n = _n_players_iv(n_players)
    if n_permutations is None and time_budget is None:
        raise ValueError("`n_permutations` or `time_budget` is required")
    if n_permutations is not None and (isinstance(n_permutations, bool) or int(n_permutations) != n_permutations
                                       or n_permutations < 2):
        raise ValueError(f"`--permutations` must be an integer >= 2; found {n_permutations!r}")
    if time_budget is not None and not time_budget > 0:
        raise ValueError(f"`--budget` must be positive; found {time_budget!r}")
    gen = np.random.default_rng(rng)
    t0 = time.perf_counter()
    rows = []
    while True:
        order = gen.permutation(n)
        contrib = np.empty(n)
        mask, prev = 0, v(0)
        for i in order:
            mask |= 1 << int(i)
            cur = v(mask)
            contrib[i] = cur - prev
            prev = cur
        rows.append(contrib)
        m = len(rows)
        if n_permutations is not None and m >= n_permutations:
            break
        if time_budget is not None and m >= 2 and time.perf_counter() - t0 >= time_budget:
            break
    c = np.array(rows)
    mean = c.mean(axis=0)
    from scipy.stats import t as student_t  # start-up cost: scipy, not for --help

    q = float(student_t.ppf(0.5 + _LEVEL / 2, len(rows) - 1))  # Student t: honest for few orders
    half = q * c.std(axis=0, ddof=1) / math.sqrt(len(rows))
    return PermutationEstimate(values=mean, ci=np.stack([mean - half, mean + half], axis=1), n_permutations=len(rows))


@dataclass(frozen=True)
class ShapleyResult:
    """Shapley values of the experts (``analyze shapley``).

    Attributes
    ----------
    method : {"exact", "permutation"}
    players : tuple of str
    values : dict of str to float
    ci : dict of str to [lo, hi] or None
        95% intervals (permutation only).
    v_all, v_raw : float
    subsets_solved : int
    seconds : float
    n_permutations : int or None
    choice : str
        Why this method (the pilot's prediction against the budget, or "requested").
    counts : dict
        Interval and search solves.
    bounded_subsets : dict
        The subsets (experts joined by ``,``; ``""`` for Raw) whose value is a
        lower bound, with their count of bounded samples
        (:meth:`SubsetGame.n_bounded`); empty when every value is certified.
    n_bounded : int or None
        The full set's bounded samples.
    """

    method: str
    players: tuple
    values: dict
    ci: dict | None
    v_all: float
    v_raw: float
    subsets_solved: int
    seconds: float
    n_permutations: int | None = None
    choice: str = ""
    counts: dict = field(default_factory=dict)
    bounded_subsets: dict = field(default_factory=dict)
    n_bounded: int | None = None

    def as_dict(self) -> dict:
        out = {"method": self.method, "values": dict(self.values)}
        if self.ci is not None:
            out["ci"] = {k: list(v) for k, v in self.ci.items()}
        out.update(v_all=self.v_all, v_raw=self.v_raw, subsets_solved=self.subsets_solved, seconds=self.seconds,
                   n_permutations=self.n_permutations, choice=self.choice,
                   interval_solves=self.counts.get("interval_solves"), search_solves=self.counts.get("search_solves"))
        if self.counts.get("subsets_shared"):
            out["subsets_shared"] = self.counts["subsets_shared"]
        out.update(n_bounded=self.n_bounded, bounded_subsets=dict(self.bounded_subsets))
        return out


def expert_shapley(stats, *, space="unrestricted", solver="exact", split="test", experts=None, method="auto",
                   budget=900.0, n_permutations=None, seed=0, reuse=True, execution=None, progress=False,
                   log=None, game=None, options=None) -> ShapleyResult:
    """Shapley values of the experts for the oracle's mean NDCG@10.

    Parameters
    ----------
    stats : Stats
    space : {"unrestricted", "single"}
    solver, split, experts
        As in :class:`~qmsr_oracle.analyses._game.SubsetGame` (``experts``:
        the players; the others are never used).
    method : {"auto", "exact", "permutation"}
    budget : float
        Seconds allowed to ``auto``'s exact computation (predicted by the
        pilot) and to the permutation sampling.
    n_permutations : int, optional
        Sampled orders (permutation; overrides the budget, reproducible).
    seed : int
        Seed of the pilot's subsets and of the orders.
    log : callable, optional
        Receives one line stating the method chosen and why.
    game : SubsetGame, optional
        An existing game to play (its memoised subsets are reused, e.g. the
        removal analysis' in ``report all``); ``space``, ``solver``,
        ``split``, ``experts``, ``reuse`` and ``execution`` are then its own.
        ``seconds`` counts this call only; ``counts`` holds the game's work
        during it and ``subsets_shared`` the subsets it already knew.
    options : dict, optional
        The surrogate's options (:class:`SubsetGame`'s ``options``; not with ``game``).
    """
    from qmsr_oracle._util.progress import progress_bar  # start-up cost: tqdm, not for --help

    if method not in METHODS:
        raise ValueError(f"`--method`: unknown method `{method}`; choose one of {', '.join(METHODS)}")
    if not (isinstance(budget, (int, float)) and budget > 0):
        raise ValueError(f"`--budget` must be a positive number of seconds; found {budget!r}")
    t0 = time.perf_counter()
    if game is None:
        game = SubsetGame(stats, space=space, solver=solver, split=split, players=experts, reuse=reuse,
                          execution=execution, rng=seed, options=options)
        before = {"subsets_solved": 0, "interval_solves": 0, "search_solves": 0}
    else:
        before = game.counts()
    K = game.K
    choice = "requested"
    if method == "auto" and n_permutations is not None:
        # a fixed number of orders is a reproducible run: never let a timed pilot turn it into another method
        method, choice = "permutation", "auto: --permutations given"
    if method == "auto":
        gen = np.random.default_rng(seed)
        t1 = time.perf_counter()
        pilot, per, predicted = 0, 0.0, time.perf_counter() - t0
        for size in range(K - 1, 0, -1):
            members = gen.choice(K, size=size, replace=False)
            game.value(int(np.sum(1 << members.astype(np.int64))))
            pilot += 1
            per = (time.perf_counter() - t1) / pilot
            predicted = time.perf_counter() - t0 + per * ((1 << K) - 2 - pilot)
            if predicted > budget:  # already decided: stop the pilot
                break
        method = "exact" if predicted <= budget else "permutation"
        choice = (f"auto: pilot of {pilot} subsets, {per:.2f} s each, predicts {predicted:.0f} s for all {1 << K} "
                  f"subsets against a budget of {budget:.0f} s")
    if log is not None:
        log(f"shapley: method {method} ({choice})")
    ci, n_perm = None, None
    with progress_bar(total=(1 << K) if method == "exact" else None, desc=f"shapley {method}", unit="subset",
                      enable=progress) as bar:
        seen = [game.subsets_solved]

        def v(mask):
            out = game.value(mask)
            if game.subsets_solved > seen[0]:
                bar.update(game.subsets_solved - seen[0])
                seen[0] = game.subsets_solved
            return out

        if method == "exact":
            phi = shapley_exact(K, v)
        else:
            left = None if n_permutations is not None else max(budget - (time.perf_counter() - t0), 1e-9)
            est = shapley_permutation(K, v, n_permutations=n_permutations, time_budget=left, rng=seed)
            phi, n_perm = est.values, est.n_permutations
            ci = {p: [float(est.ci[i, 0]), float(est.ci[i, 1])] for i, p in enumerate(game.players)}
    bounded = {",".join(game.names_of(m)): n for m in sorted(game.known_masks()) if (n := game.n_bounded(m))}
    return ShapleyResult(bounded_subsets=bounded, n_bounded=game.n_bounded((1 << K) - 1),method=method, players=game.players,
                         values={p: float(phi[i]) for i, p in enumerate(game.players)}, ci=ci,
                         v_all=game.v_all, v_raw=game.v_raw, subsets_solved=game.subsets_solved,
                         seconds=time.perf_counter() - t0, n_permutations=n_perm, choice=choice,
                         counts={"interval_solves": game.interval_solves - before["interval_solves"],
                                 "search_solves": game.search_solves - before["search_solves"],
                                 "subsets_shared": before["subsets_solved"]})
