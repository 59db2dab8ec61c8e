"""The public entry points: :func:`solve_space`, :func:`solve_spaces` and :func:`distillation_targets`."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from qmsr_oracle.execution import Execution, current
from qmsr_oracle.oracle._arrays import SOLVERS, solve_gathered
from qmsr_oracle.oracle._chunked import solve_in_memory
from qmsr_oracle.oracle._result import OracleRun
from qmsr_oracle.spaces import Space, parse_space

if TYPE_CHECKING:
    from qmsr_oracle.targets import Targets

__all__ = ["solve_space", "solve_spaces", "distillation_targets"]


def _gather(stats, samples):
    """The pair arrays of ``samples`` (rows of ``stats``), and the cache's rows of those samples."""
    rows, offsets = stats.pairs_of(samples)
    cand = stats.pair_candidate[rows]
    return stats.gram[cand], stats.a[rows], stats.iou[rows], offsets, stats.cache_samples(samples)


def solve_space(stats, space: Space, *, solver: str = "exact", split: str = "test", k: int = 10,
                execution: Execution | None = None, progress: bool = False, rng=None, samples=None, intervals=None,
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
    execution : Execution, optional
        How the samples' chunks run (:class:`qmsr_oracle.execution.Execution`);
        None: the context's (:func:`qmsr_oracle.execution.current`, one
        process by default). The numbers do not depend on it.
    options
        The solver's own options (the surrogate's ``SurrogateOptions``
        fields, the exact search's limits); an unknown one is an error.
    """
    if intervals is not None and (solver != "exact" or space.kind == "fixed"):
        raise ValueError("`intervals` applies to the exact solver of a searched space only")
    return solve_spaces(stats, [space], solver=solver, split=split, k=k, execution=execution, progress=progress,
                        rng=rng, samples=samples, intervals=intervals, **options)[0]


def solve_spaces(stats, spaces, *, solver: str = "exact", split: str = "test", k: int = 10,
                 execution: Execution | None = None, progress: bool = False, rng=None, samples=None, intervals=None,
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

    ex = current() if execution is None else execution
    if ex.chunked and intervals is None:  # (intervals given by the caller are for these samples as a whole)
        # fixed chunks of samples, solved by the execution's workers (loky's or Dask's), journalled when
        # it keeps a journal (the same numbers as below)
        return solve_in_memory(stats, rows, spaces, solver=solver, split=split_name, k=k, execution=ex,
                               progress=progress, rng=rng, **options)
    t0 = time.perf_counter()
    G, a, iou, offsets, cache_rows = _gather(stats, rows)
    t_gather = time.perf_counter() - t0
    return solve_gathered(spaces, G, a, iou, offsets, rows, cache_rows, solver=solver, split=split_name, k=k,
                          progress=progress, rng=rng, t_gather=t_gather, intervals=intervals, execution=ex,
                          **options)


def distillation_targets(cache, *, space, solver="exact", experts=None, split="train",
                         execution: Execution | None = None, progress=False, **options) -> Targets:
    """Oracle distillation targets (rho*, q* = W*/rho*, paper Eq. 11) of a cache.

    Parameters
    ----------
    cache : path or Stats
        A v1 cache, a statistics file, or statistics already loaded.
    space : str
        ``"single"`` or ``"unrestricted"`` (any registered space works).
    solver : {"exact", "surrogate"}
    experts : sequence of str, optional
        Allowed expert subset.
    split : {"train", "val", "test", "all"}

    Returns
    -------
    Targets
        The same fields as a targets file written by ``qmsr-oracle solve --out``.
    """
    # h5py: not loaded by `import qmsr_oracle.oracle`
    from qmsr_oracle.stats import Stats, load_stats
    from qmsr_oracle.targets import targets_of_run

    stats = cache if isinstance(cache, Stats) else load_stats(cache, split=split, progress=progress)
    sp = parse_space(space, stats.experts, experts=experts)
    run = solve_space(stats, sp, solver=solver, split=split, execution=execution, progress=progress, **options)
    return targets_of_run(run, cache_path=stats.cache_path)

