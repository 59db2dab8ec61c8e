"""One task with a fixed number of threads, whatever runs it: the same numbers for every ``--jobs`` and backend."""

from __future__ import annotations

import sys

__all__ = ["run_pinned"]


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
