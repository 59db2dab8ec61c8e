"""Module-level task functions for the Dask backend's tests (workers import them by name)."""

from __future__ import annotations

import os
import time


def square_late(task):
    """``(task["x"] ** 2, pid)`` after a delay that makes later tasks finish first."""
    time.sleep(task["delay"])
    return task["x"] * task["x"], os.getpid()


def fail_on(task):
    """Raise in the task whose ``x`` is ``task["bad"]``; ``x`` otherwise."""
    if task["x"] == task["bad"]:
        raise ZeroDivisionError(f"injected failure\nat x = {task['x']}")
    return task["x"]


def die_on(task):
    """Kill the worker process running the task whose ``x`` is ``task["bad"]``."""
    if task["x"] == task["bad"]:
        os._exit(3)
    return task["x"]
