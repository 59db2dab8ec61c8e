"""Run chunk tasks on a Dask distributed cluster (issue 12 §3, ``--backend dask``).

:func:`dask_map` is the Dask side of :func:`qmsr_oracle.execution.map_chunks`
(the shared interface of ``engine-spec``): the same module-level function
over the same small, picklable tasks (a cache path, chunk bounds, options;
workers read their own chunk from the HDF5 file), the results in task order.
Dask is the engine: this module builds no scheduler of its own.

* ``scheduler=None``: a :class:`distributed.LocalCluster` is started for the
  run (worker processes, one thread each, ``n_workers`` of them, default 2,
  HTTP endpoint on a free loopback port) and closed afterwards, also when a task fails or on Ctrl-C;
  within :func:`keep_cluster` (a command's whole run) it is started once,
  on first use, and closed when the command ends.
* ``scheduler="tcp://host:8786"``: the tasks run on that existing cluster
  (``dask scheduler`` / ``dask worker tcp://host:8786``) through a
  :class:`distributed.Client`; the cluster is left running, the run's
  unfinished tasks are cancelled when it ends early. Its scheduler and
  workers need the package importable (installed, the same version: the
  scheduler unpickles the tasks too) and its workers read access to the
  cache path as the tasks name it (absolute paths).

The numbers do not depend on where a task runs: each chunk's values are
computed from its own rows with a fixed number of threads (the task function
pins them, see ``_chunks``), so a Dask run gives the serial run's numbers bit
for bit. ``on_result(i, result)`` is called in the parent as each task
finishes, in completion order (the journal's ``put``).

Failures are one line (:class:`DaskBackendError`, a ``ValueError`` so that
the command line prints it without a traceback and exits with status 2): a
scheduler that cannot be reached names ``--scheduler`` and the address; a
task that raises names its chunk (index and bounds) and the error; a worker
that dies on a chunk (killed, out of memory) names the chunk too.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os

__all__ = ["DaskBackendError", "dask_map", "keep_cluster", "describe_task", "DEFAULT_WORKERS", "CONNECT_TIMEOUT", "DASK"]

#: Worker processes of the LocalCluster started when no ``--scheduler`` is given.
DEFAULT_WORKERS = 2
#: Seconds to wait for ``--scheduler`` to answer before giving up (one line).
CONNECT_TIMEOUT = 10.0


class DaskBackendError(ValueError):
    """A Dask run that failed: printed by the command line as one line (exit 2)."""


def _one_line(text) -> str:
    return " ".join(str(text).split())


def describe_task(i: int, n: int, task) -> str:
    """``chunk 3 of 12 [4096, 6144)`` when the task carries bounds, ``chunk 3 of 12`` otherwise.

    Bounds are looked up as ``task.start``/``task.stop``, ``task["start"]``/
    ``task["stop"]``, ``task.bounds`` / ``task["bounds"]``, or a leading
    ``(start, stop)`` pair of a tuple task.
    """
    bounds = None
    get = task.get if isinstance(task, dict) else (lambda k, d=None: getattr(task, k, d))
    with contextlib.suppress(Exception):
        if get("start") is not None and get("stop") is not None:
            bounds = (get("start"), get("stop"))
        elif get("bounds") is not None:
            bounds = tuple(get("bounds"))[:2]
        elif isinstance(task, tuple):
            for item in task:
                if (isinstance(item, tuple) and len(item) == 2
                        and all(isinstance(v, int) and not isinstance(v, bool) for v in item)):
                    bounds = item
                    break
    where = f"chunk {i + 1} of {n}"
    if bounds is not None:
        where += f" [{int(bounds[0])}, {int(bounds[1])})"
    return where


def _probe(address: str, timeout: float) -> None:
    """Open and close one connection to ``address`` (raises what the comm layer raises)."""
    import asyncio

    from distributed.comm import connect

    async def once():
        comm = await connect(address, timeout=timeout)
        await comm.close()

    asyncio.run(once())


def _connect(scheduler: str, timeout: float):
    """A Client of the cluster at ``scheduler``; one line naming ``--scheduler`` when it cannot be reached.

    The address is probed with one plain connection first: a Client whose
    constructor failed would still try to close itself at garbage collection
    and print a traceback.
    """
    from distributed import Client

    address = str(scheduler).strip()
    if not address:
        raise DaskBackendError("`--scheduler`: empty address (expected e.g. tcp://host:8786)")
    try:
        _probe(address, timeout)
    except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, ValueError (bad address), ...
        reason = _one_line(exc) or type(exc).__name__
        raise DaskBackendError(f"`--scheduler`: cannot reach the Dask scheduler at {address} "
                               f"({type(exc).__name__}: {reason})") from None
    return Client(address, timeout=timeout, set_as_default=False)


def _local_cluster(n: int):
    from distributed import LocalCluster

    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                        silence_logs=logging.CRITICAL, host="127.0.0.1")


#: The state of :func:`keep_cluster` (``n_workers`` and the ``cluster`` once started), or None outside it.
_KEPT: dict | None = None


@contextlib.contextmanager
def keep_cluster(n_workers=None):
    """Within: one LocalCluster serves every :func:`dask_map` without ``scheduler``.

    A command that runs many maps (an analysis solves dozens of subsets, a
    solve may reduce first) then starts one LocalCluster of ``n_workers``
    processes (the command's ``--jobs``; default: the first map's), on first
    use, instead of one per map; it is closed when the block ends, also on
    error or Ctrl-C. Nested blocks share the outermost one's cluster. The
    numbers do not depend on the number of workers, so every map may use it.
    """
    global _KEPT
    if _KEPT is not None:
        yield
        return
    _KEPT = {"n_workers": n_workers, "cluster": None}
    try:
        yield
    finally:
        kept, _KEPT = _KEPT, None
        if kept["cluster"] is not None:
            with contextlib.suppress(Exception):
                kept["cluster"].close()


@contextlib.contextmanager
def _client(scheduler, n_workers, timeout):
    """The run's Client: of ``scheduler``, or of a LocalCluster started here and closed (unless kept)."""
    if scheduler is not None:
        client = _connect(scheduler, timeout)
        try:
            yield client
        finally:
            client.close()
        return
    from distributed import Client

    kept = _KEPT is not None
    if kept and _KEPT["n_workers"] is not None:
        n_workers = _KEPT["n_workers"]
    n = DEFAULT_WORKERS if n_workers is None else int(n_workers)
    if n < 1:
        raise DaskBackendError(f"`n_workers` must be >= 1; found {n_workers!r}")
    cluster = _KEPT["cluster"] if kept else None
    if cluster is None:
        cluster = _local_cluster(n)
        if kept:
            _KEPT["cluster"] = cluster
    try:
        client = Client(cluster, set_as_default=False)
        try:
            yield client
        finally:
            client.close()
    finally:
        if not kept:
            cluster.close()


def _hint(exc) -> str:
    """What a worker needs, when the error says it lacks it."""
    if isinstance(exc, ModuleNotFoundError) or "deserializ" in str(exc):
        return " (the Dask scheduler and workers need this qmsr-oracle installed, the same version)"
    if isinstance(exc, (FileNotFoundError, PermissionError)):
        return " (Dask workers need read access to the cache path)"
    return ""


def dask_map(fn, tasks, *, scheduler=None, n_workers=None, on_result=None, connect_timeout=CONNECT_TIMEOUT,
             describe=None, keep: bool = True) -> list:
    """``[fn(t) for t in tasks]`` as tasks of a Dask distributed cluster; results in task order.

    Parameters
    ----------
    fn : callable
        A module-level (picklable) function of one task.
    tasks : iterable
        Small picklable tasks (cache path, chunk bounds, options).
    scheduler : str or None
        Address of an existing scheduler (``tcp://host:8786``); None starts a
        LocalCluster of ``n_workers`` processes (default 2), one thread each,
        closed afterwards (also on error or Ctrl-C).
    on_result : callable or None
        ``on_result(i, result)``, called in the parent as task ``i`` finishes
        (completion order).
    connect_timeout : float
        Seconds to wait for ``scheduler``.
    describe : callable or None
        ``describe(i, n, task) -> str`` naming a chunk in errors (default
        :func:`describe_task`).
    keep : bool
        False: each result is handed to ``on_result`` and dropped (the list
        returned holds None): the parent holds one result at a time.

    Raises
    ------
    DaskBackendError
        One line: the scheduler cannot be reached, a task raised (its chunk
        and the error are named; the other tasks are cancelled), or a worker
        died running a chunk.
    """
    tasks = list(tasks)
    if not tasks:
        return []
    describe = describe_task if describe is None else describe
    n = len(tasks)
    from distributed import as_completed

    results = [None] * n
    with _client(scheduler, n_workers, connect_timeout) as client:
        futures = client.map(fn, tasks, pure=False)
        pending = {f.key: (i, f) for i, f in enumerate(futures)}
        done = as_completed(futures, loop=client.loop)
        del futures  # a finished task's result is dropped from the cluster once collected here
        try:
            for fut in done:
                i, _ = pending.pop(fut.key)
                if fut.status in ("error", "cancelled"):
                    _raise_failed(fut, describe(i, n, tasks[i]))
                try:  # a future seen mid-transition (e.g. lost with a dead worker, being rescheduled) is waited for
                    result = fut.result()
                except (Exception, asyncio.CancelledError):
                    _raise_failed(fut, describe(i, n, tasks[i]))
                del fut
                if keep:
                    results[i] = result
                if on_result is not None:
                    on_result(i, result)
                del result
        finally:
            # on success nothing is left; on error or Ctrl-C the rest is cancelled before the client closes
            if pending:
                with contextlib.suppress(Exception):
                    client.cancel([f for _, f in pending.values()])
    return results


def _raise_failed(fut, where: str):
    from distributed import KilledWorker

    exc = fut.exception()
    if isinstance(exc, KilledWorker):
        raise DaskBackendError(f"{where}: the Dask worker running it died (killed or out of memory); "
                               f"{_one_line(exc)}") from None
    if exc is None:  # cancelled, e.g. by a scheduler that went away
        raise DaskBackendError(f"{where}: the Dask task was {fut.status} (scheduler or workers gone?)")
    msg = _one_line(exc) or "(no message)"
    raise DaskBackendError(f"{where} failed on a Dask worker: {type(exc).__name__}: {msg}{_hint(exc)}") from None


def _watched(parent, fn, task):
    """``run_pinned(fn, task)`` in a LocalCluster worker that exits once ``parent`` (the command) is gone."""
    from qmsr_oracle.execution._loky import watch_parent
    from qmsr_oracle.execution._pinned import run_pinned

    watch_parent(parent)
    return run_pinned(fn, task)


class _Dask:
    """The ``dask`` backend (registered lazily: :data:`~qmsr_oracle.execution.EXTERNAL_BACKENDS`)."""

    name = "dask"
    remote = True
    supports_scheduler = True

    def run(self, fn, tasks, *, jobs, scheduler, on_result, keep) -> None:
        import functools

        from qmsr_oracle.execution._pinned import run_pinned

        # a LocalCluster's workers are this process' children: they exit once it is gone (SIGKILL, OOM
        # killer); an external scheduler's workers outlive any one client
        if scheduler is None:
            pinned = functools.partial(_watched, os.getpid(), fn)
        else:
            pinned = functools.partial(run_pinned, fn)
        index = [i for i, _ in tasks]
        dask_map(pinned, [t for _, t in tasks], scheduler=scheduler, n_workers=jobs if scheduler is None else None,
                 on_result=lambda j, r: on_result(index[j], r), keep=keep)

    def session(self, *, jobs, scheduler):
        return keep_cluster(n_workers=jobs) if scheduler is None else contextlib.nullcontext()


DASK = _Dask()
