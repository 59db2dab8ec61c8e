"""Run chunk tasks: journal replay, the backend's run, streaming to a sink, a progress bar.

A long command (``reduce``, ``solve``, the analyses) cuts its images or
samples into chunks whose boundaries depend on ``--chunk-size`` alone
(:func:`~qmsr_oracle.execution.plan_chunks`), never on ``--jobs`` or the
backend, and runs one small picklable task per chunk (:func:`map_chunks`): a
task names the file and the rows it covers, and its worker reads them from
the HDF5 file itself. Each task runs with a fixed number of threads (one
torch thread, BLAS pinned to one thread with threadpoolctl), and every value
a task computes depends on its own rows only, so the results are the same,
bit for bit, for ``--jobs 1``, ``--jobs N`` and ``--backend dask``.

The execution's ``journal`` lets a killed run resume: finished tasks are
taken from it and not run again, and each new result is handed to it in the
parent as soon as its task finishes (in any order).

``sink`` (a callable ``sink(i, result)``) streams the results instead of
returning them: each result, new or taken from the journal, is handed to it
once (after the journal's ``put``) and not kept, so the command's process
holds one chunk's result at a time, whatever the number of chunks
(``reduce --out`` and ``solve`` write each chunk's rows into their output as
it arrives). Results arrive in completion order with ``jobs > 1``; a sink
writes each chunk's own rows, so the order changes nothing.
"""

from __future__ import annotations

from qmsr_oracle.execution._backends import get_backend
from qmsr_oracle.execution._config import Execution, current

__all__ = ["map_chunks"]


def map_chunks(fn, tasks, *, execution: Execution | None = None, progress: bool = False, label: str = "",
               sink=None) -> list | None:
    """``[fn(t) for t in tasks]``, in task order, run as ``execution`` says (or streamed to ``sink``).

    Parameters
    ----------
    fn : callable
        A module-level (picklable) function of one task.
    tasks : sequence
        Small picklable tasks (file paths, row bounds, options).
    execution : Execution or None
        None: the context's (:func:`~qmsr_oracle.execution.current`). Its
        ``jobs`` workers of its ``backend`` run the tasks (``loky`` with one
        job: this process); tasks its ``journal`` holds already are not run,
        and every new result is ``put`` in this process as its task finishes.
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
    ex = current() if execution is None else execution
    tasks = list(tasks)
    journal = ex.journal
    results: list | None = [None] * len(tasks) if sink is None else None

    def keep(i, result):
        if sink is None:
            results[i] = result
        else:
            sink(i, result)

    from qmsr_oracle._util.progress import progress_bar  # tqdm: not loaded by `--help`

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
        if todo:
            get_backend(ex.backend).run(fn, [(i, tasks[i]) for i in todo], jobs=ex.jobs, scheduler=ex.scheduler,
                                        on_result=finished, keep=sink is None)
    finally:
        bar.close()
    return results
