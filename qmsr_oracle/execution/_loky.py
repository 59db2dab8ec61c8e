"""The ``loky`` backend: joblib's process pool on this machine (``--jobs N``), or this process (``--jobs 1``)."""

from __future__ import annotations

import contextlib
import os

from qmsr_oracle.execution._pinned import run_pinned

__all__ = ["LOKY"]


def _indexed(fn, i, task):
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
        for i, result in par(delayed(_indexed)(fn, i, task) for i, task in tasks):
            on_result(i, result)
            del result

    def session(self, *, jobs, scheduler):
        return contextlib.nullcontext()


LOKY = _Loky()
