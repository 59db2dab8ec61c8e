"""Chunked execution: fixed chunks, run in-process, by joblib (loky) or on Dask (issue 12 §3, §5).

A long command (``reduce``, ``solve``, the analyses) cuts its images or
samples into chunks whose boundaries depend on ``--chunk-size`` alone
(:func:`plan_chunks`), never on ``--jobs`` or the backend, and runs one
small picklable task per chunk (:func:`map_chunks`): a task names the file
and the rows it covers, and its worker reads them from the HDF5 file
itself. Each task runs with a fixed number of threads (one torch thread,
BLAS pinned to one thread with threadpoolctl), and every value a task
computes depends on its own rows only, so the results are the same, bit for
bit, for ``--jobs 1``, ``--jobs N`` and ``--backend dask``.

``journal`` (:class:`qmsr_oracle._journal.Journal`, or any object with
``get(i)`` and ``put(i, result)``) lets a killed run resume: finished tasks
are taken from it and not run again, and each new result is handed to it in
the parent as soon as its task finishes (in any order).

``sink`` (a callable ``sink(i, result)``) streams the results instead of
returning them: each result, new or taken from the journal, is handed to it
once (after the journal's ``put``) and not kept, so the command's process
holds one chunk's result at a time, whatever the number of chunks (issue 12
§4: ``reduce --out`` and ``solve`` write each chunk's rows into their output
as it arrives). Results arrive in completion order with ``jobs > 1``; a sink
writes each chunk's own rows, so the order changes nothing.
"""

from __future__ import annotations

import os

import contextlib
import functools
import sys

__all__ = ["DEFAULT_CHUNK_SIZE", "BACKENDS", "plan_chunks", "map_chunks", "run_pinned", "settings", "current"]

#: ``--chunk-size`` when none is given: images per chunk for ``reduce``, samples per chunk for the solvers.
DEFAULT_CHUNK_SIZE = 256

BACKENDS = ("loky", "dask")


_SETTINGS = {"jobs": 1, "chunk_size": DEFAULT_CHUNK_SIZE, "backend": "loky", "scheduler": None, "journal": None}


def current() -> dict:
    """The chunk settings in force: ``jobs``, ``chunk_size``, ``backend``, ``scheduler``, ``journal``."""
    return dict(_SETTINGS)


@contextlib.contextmanager
def settings(**kw):
    """Set the defaults of :func:`map_chunks` and of the chunked solvers for a command (``None``: keep).

    The command line wraps each command in it (``--jobs``, ``--chunk-size``,
    ``--backend``, ``--scheduler``), so library code reached from a command
    (the analyses' many solves) runs its chunks the same way without
    passing the options down every call.
    """
    unknown = set(kw) - set(_SETTINGS)
    if unknown:
        raise TypeError(f"unknown chunk settings: {', '.join(sorted(unknown))}")
    old = dict(_SETTINGS)
    _SETTINGS.update({k: v for k, v in kw.items() if v is not None})
    try:
        yield current()
    finally:
        _SETTINGS.clear()
        _SETTINGS.update(old)


def plan_chunks(n: int, chunk_size: int) -> list[tuple[int, int]]:
    """Fixed ``[start, stop)`` boundaries covering ``range(n)`` in chunks of ``chunk_size`` (the last may be short).

    >>> plan_chunks(5, 2)
    [(0, 2), (2, 4), (4, 5)]
    >>> plan_chunks(0, 3)
    []
    """
    n, chunk_size = int(n), int(chunk_size)
    if n < 0:
        raise ValueError(f"cannot plan chunks over {n} rows")
    if chunk_size < 1:
        raise ValueError(f"`--chunk-size` must be an integer >= 1; found {chunk_size}")
    return [(s, min(s + chunk_size, n)) for s in range(0, n, chunk_size)]


def run_pinned(fn, task):
    """``fn(task)`` with one torch thread (if torch is loaded) and one BLAS/OpenMP thread, restored afterwards."""
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    try:
        if torch is not None:
            torch.set_num_threads(1)
        with threadpool_limits(limits=1):
            return fn(task)
    finally:
        if torch is not None and threads is not None:
            torch.set_num_threads(threads)


def _indexed(fn, i, task):
    return i, run_pinned(fn, task)


def map_chunks(fn, tasks, *, jobs: int | None = None, backend: str | None = None, scheduler=None, journal=None,
               progress: bool = False, label: str = "", sink=None) -> list | None:
    """``[fn(t) for t in tasks]``, in task order, run by ``jobs`` workers of ``backend`` (or streamed to ``sink``).

    Parameters
    ----------
    fn : callable
        A module-level (picklable) function of one task.
    tasks : sequence
        Small picklable tasks (file paths, row bounds, options).
    jobs : int or None
        None: the command's setting (:func:`settings`; 1 by default). ``1``: in this process; more: ``joblib.Parallel(n_jobs=jobs,
        backend="loky")``, or Dask workers (``backend="dask"``, ``jobs``
        local workers when no ``scheduler`` is given).
    backend : {"loky", "dask"} or None
        None: the command's setting (``"loky"`` by default).
    scheduler : str or None
        Dask only: address of an existing scheduler (``tcp://host:8786``).
    journal : object with ``get(i)`` and ``put(i, result)``, or None
        Tasks it already holds are not run; every new result is ``put`` in
        this process as its task finishes.
    progress : bool
        A bar (tasks, with rate and ETA) on stderr.
    sink : callable or None
        ``sink(i, result)`` for every task, in this process, once each: the
        journalled results first (in task order, read one at a time), then
        each new result as its task finishes, after the journal's ``put``.
        Nothing is kept: the call returns None.

    Returns
    -------
    list or None
        The results in task order; None with a ``sink``.
    """
    tasks = list(tasks)
    jobs = _SETTINGS["jobs"] if jobs is None else jobs
    backend = _SETTINGS["backend"] if backend is None else backend
    scheduler = _SETTINGS["scheduler"] if scheduler is None and backend == "dask" else scheduler
    if backend not in BACKENDS:
        raise ValueError(f"`--backend` must be one of {', '.join(BACKENDS)}; found `{backend}`")
    if scheduler is not None and backend != "dask":
        raise ValueError("`--scheduler` needs `--backend dask`")
    jobs = max(1, int(jobs))
    results: list | None = [None] * len(tasks) if sink is None else None

    def keep(i, result):
        if sink is None:
            results[i] = result
        else:
            sink(i, result)

    from qmsr_oracle._util.progress import progress_bar

    bar = progress_bar(total=len(tasks), desc=label or "chunks", unit="chunk", enable=progress)

    def finished(i, result):
        if journal is not None:
            journal.put(i, result)
        keep(i, result)
        bar.update(1)

    try:
        todo = []
        for i in range(len(tasks)):  # one journalled result at a time: a sink drops each before the next is read
            got = journal.get(i) if journal is not None else None
            if got is None:
                todo.append(i)
            else:
                keep(i, got)
                bar.update(1)
            del got
        if not todo:
            pass
        elif backend == "dask":
            from qmsr_oracle._dask_backend import dask_map

            pinned = functools.partial(run_pinned, fn)
            dask_map(pinned, [tasks[i] for i in todo], scheduler=scheduler,
                     n_workers=jobs if scheduler is None else None,
                     on_result=lambda j, r: finished(todo[j], r), keep=sink is None)
        elif jobs == 1 or len(todo) == 1:
            for i in todo:
                finished(i, run_pinned(fn, tasks[i]))
        else:
            from joblib import Parallel, delayed

            # an interrupted run (Ctrl-C) leaves the workers' queue semaphores to loky's resource
            # tracker, which unlinks them and then warns "There appear to be N leaked semaphore
            # objects" on stderr after our one-line `interrupted`; the tracker (started here with this
            # environment) is told not to: the clean-up itself still happens. A user's own
            # PYTHONWARNINGS is kept.
            os.environ.setdefault("PYTHONWARNINGS", "ignore:resource_tracker:UserWarning")
            par = Parallel(n_jobs=min(jobs, len(todo)), backend="loky", return_as="generator_unordered")
            for i, result in par(delayed(_indexed)(fn, i, tasks[i]) for i in todo):
                finished(i, result)
                del result
    finally:
        bar.close()
    return results
