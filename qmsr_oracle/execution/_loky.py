"""The ``loky`` backend: joblib's process pool on this machine (``--jobs N``), or this process (``--jobs 1``)."""

from __future__ import annotations

import contextlib
import os

from qmsr_oracle.execution._pinned import run_pinned

__all__ = ["LOKY", "watch_parent"]


#: How often a worker looks whether the process that started it still runs (seconds).
WATCH_INTERVAL = 0.5

_WATCHED: dict = {}


def _parent_gone(parent: int, ppid: int) -> bool:
    if os.getppid() != ppid:  # reparented: the process that started this one died
        return True
    try:
        os.kill(parent, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        pass
    return False


def watch_parent(parent: int) -> None:
    """In a worker: exit (``os._exit``) within about :data:`WATCH_INTERVAL` seconds once ``parent`` is gone.

    A worker blocked on the pipe of a parent killed with SIGKILL (or by the
    OOM killer) would otherwise wait for good, holding its memory. One
    daemon thread per worker process, started by its first task; nothing in
    the parent itself.
    """
    import threading

    if parent == os.getpid() or _WATCHED.get("parent") == parent:
        return
    _WATCHED["parent"] = parent
    ppid = os.getppid()

    def watch():
        import time

        while not _parent_gone(parent, ppid):
            time.sleep(WATCH_INTERVAL)
        os._exit(1)

    threading.Thread(target=watch, name="qmsr-oracle-parent-watch", daemon=True).start()


def _indexed(fn, i, task, parent=None):
    if parent is not None:
        watch_parent(parent)
    return i, run_pinned(fn, task)


class _Loky:
    name = "loky"
    remote = False
    supports_scheduler = False

    def run(self, fn, tasks, *, jobs, scheduler, on_result, keep) -> None:
        """``on_result(i, fn(tasks[i]))`` for every task: in this process with one job (or one task), else in a pool."""
        if jobs == 1 or len(tasks) == 1:
            for i, task in tasks:
                on_result(i, run_pinned(fn, task))
            return
        from joblib import Parallel, delayed  # the pool's machinery: loaded by a multi-job run only

        # an interrupted run (Ctrl-C) leaves the workers' queue semaphores to loky's resource
        # tracker, which unlinks them and then warns "There appear to be N leaked semaphore
        # objects" on stderr after our one-line `interrupted`; the tracker (started here with this
        # environment) is told not to: the clean-up itself still happens. A user's own
        # PYTHONWARNINGS is kept.
        os.environ.setdefault("PYTHONWARNINGS", "ignore:resource_tracker:UserWarning")
        par = Parallel(n_jobs=min(jobs, len(tasks)), backend="loky", return_as="generator_unordered")
        parent = os.getpid()  # the workers exit once this process is gone (a SIGKILL leaks none of them)
        for i, result in par(delayed(_indexed)(fn, i, task, parent) for i, task in tasks):
            on_result(i, result)
            del result

    def session(self, *, jobs, scheduler):
        return contextlib.nullcontext()


LOKY = _Loky()
