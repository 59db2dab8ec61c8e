"""One block of gathered samples solved by a registered solver (:data:`SOLVERS`): the body of a chunk."""

from __future__ import annotations

import time

import numpy as np

from qmsr_oracle.oracle._exact import _solve_exact
from qmsr_oracle.oracle._fixed import _solve_fixed
from qmsr_oracle.oracle._result import OracleRun, finish_run
from qmsr_oracle.oracle._surrogate import _finish, _solve_surrogate, run_surrogate_groups
from qmsr_oracle.spaces import Space

__all__ = ["SOLVERS", "solve_gathered", "solve_arrays", "solve_task"]


SOLVERS = {"exact": _solve_exact, "surrogate": _solve_surrogate}


def solve_gathered(spaces, G, a, iou, offsets, rows, cache_rows, *, solver, split, k=10, progress=False,
                   rng=None, t_gather=0.0, intervals=None, execution=None, **options) -> list[OracleRun]:
    """Every space's run on the same gathered arrays (the body of :func:`solve_spaces`; a chunk's in a worker).

    ``execution``: where the exact search's chunks run when this solve is not
    chunked itself (None: in this process); not one of the recorded options.
    """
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
        if execution is not None and exact:
            extra["execution"] = execution
        out = solve_arrays(space, used, G, a, iou, offsets, timings=timings, k=k, progress=progress,
                           rng=rng, **options, **extra)
        runs.append(finish_run(out, space=space, solver=used, split=split, rows=rows, iou=iou, offsets=offsets,
                               timings=timings, options=options, k=k, cache_rows=cache_rows))
        checked |= exact and plain
    return runs


def solve_arrays(space: Space, solver: str, G, a, iou, offsets, *, timings, k=10, progress=False,
                 rng=None, **options) -> dict:
    """The solver's per-pair and per-sample results for the gathered pairs of some samples (no summary)."""
    if space.kind == "fixed":
        return _solve_fixed(space, G, a, iou, offsets, timings=timings)
    return SOLVERS[solver](space, G, a, iou, offsets, timings=timings, k=k,
                           progress=progress, rng=rng, **options)


_PAIR = ("weights", "scores")


_SAMPLE = ("bound", "margin", "degenerate", "certified")


def solve_task(task: dict) -> dict:
    """Solve one chunk: read its samples from ``task["source"]`` once and run the solver for each space.

    Returns one flat dict (arrays and numbers: what a journal stores):
    ``"{j}:{key}"`` for space j's per-pair (``weights``, ``scores``) and
    per-sample (``bound``, ``margin``, ``degenerate``, ``certified``)
    results and its counts and ``timings``, and the chunk's ``read``
    timings.
    """
    from qmsr_oracle.stats import read_source  # h5py: loaded by the workers that read, not by `--help`

    t0 = time.perf_counter()
    timings: dict = {}
    G, a, iou, offsets = read_source(task["source"], task["rows"], timings)
    out = {"timings": timings, "n_spaces": len(task["spaces"])}
    checked, plain = False, G.dtype == np.float64 and a.dtype == np.float64
    for j, space in enumerate(task["spaces"]):
        t_space: dict = {}
        solver = "fixed" if space.kind == "fixed" else task["solver"]
        if solver == "surrogate":
            t1 = time.perf_counter()
            weights = run_surrogate_groups(space, G, a, iou, offsets, task["groups"], task["rng"], **task["options"])
            res = _finish(G, a, weights, offsets.size - 1)
            t_space["search"] = time.perf_counter() - t1
        else:
            extra = {"checked": True} if checked and solver == "exact" else {}
            res = solve_arrays(space, solver, G, a, iou, offsets, timings=t_space, k=task["k"], rng=task["rng"],
                               **task["options"], **extra)
            checked |= solver == "exact" and plain
        for key in (*_PAIR, *_SAMPLE, "n_tight", "n_uncertified"):
            out[f"{j}:{key}"] = res.get(key)
        out[f"{j}:timings"] = t_space
    out["seconds"] = time.perf_counter() - t0
    return out

