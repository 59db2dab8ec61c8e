"""Module-level task functions for the chunk engine's tests (picklable by loky and Dask)."""

import os


def square_with_pid(task):
    i, delay = task
    if delay:
        import time
        time.sleep(delay)
    return i * i, os.getpid()


def fail_on(task):
    if task == 3:
        raise ValueError("task 3 is bad")
    return task
