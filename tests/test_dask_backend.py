"""The Dask backend (issue 12 §3): real LocalClusters with worker processes on loopback.

Each test starts at most one cluster of 2 worker processes with 1 thread
each, closes it in ``finally`` and runs under a SIGALRM deadline, so a hung
cluster fails the test instead of the suite.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import socket
import time

import pytest

distributed = pytest.importorskip("distributed")

from qmsr_oracle.execution._dask import DaskBackendError, dask_map, describe_task  # noqa: E402
from tests import _dask_tasks  # noqa: E402

DEADLINE_S = 120


@pytest.fixture(autouse=True)
def deadline():
    """Fail a test that runs longer than DEADLINE_S (a hung cluster), closing what it opened."""
    def expired(signum, frame):
        raise TimeoutError(f"Dask test still running after {DEADLINE_S} s")

    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(DEADLINE_S)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _worker_processes() -> list[int]:
    """Spawned child processes of this process (Dask's worker processes; not the resource tracker)."""
    import psutil

    pids = []
    for p in psutil.Process().children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if any("spawn_main" in part for part in p.cmdline()):
                pids.append(p.pid)
    return pids


def _wait_gone(timeout=10.0) -> list[int]:
    t0 = time.monotonic()
    while _worker_processes() and time.monotonic() - t0 < timeout:
        time.sleep(0.1)
    return _worker_processes()


@contextlib.contextmanager
def _cluster():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                                       silence_logs=logging.CRITICAL, host="127.0.0.1")
    try:
        yield cluster
    finally:
        cluster.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_local_cluster_results_in_task_order_with_on_result_in_the_parent():
    n = 8
    # later tasks finish first: a backend returning completion order would be caught
    tasks = [{"x": i - 3, "delay": 0.05 * (n - i)} for i in range(n)]
    calls = []
    parent = os.getpid()
    try:
        out = dask_map(_dask_tasks.square_late, tasks, on_result=lambda i, r: calls.append((i, r, os.getpid())))
    finally:
        assert _wait_gone() == [], "the LocalCluster's worker processes outlived the run"
    assert [r for r, _ in out] == [(i - 3) ** 2 for i in range(n)]
    assert all(pid != parent for _, pid in out), "tasks ran in the parent, not on worker processes"
    # each task reported once, with its own result, in the parent
    assert sorted(i for i, _, _ in calls) == list(range(n))
    assert all(r == out[i] for i, r, _ in calls)
    assert {pid for _, _, pid in calls} == {parent}
    # completion order is not task order here (the first task sleeps longest)
    assert [i for i, _, _ in calls] != list(range(n))


def test_empty_tasks_start_no_cluster(monkeypatch):
    # the behaviour itself, not a duration: no LocalCluster and no Client is ever made
    import qmsr_oracle.execution._dask as _dask

    def never(*args, **kwargs):
        raise AssertionError("a cluster or client was started for no task")

    monkeypatch.setattr(_dask, "_local_cluster", never)
    monkeypatch.setattr(distributed, "Client", never)
    assert dask_map(_dask_tasks.square_late, []) == []


def test_failing_task_is_one_line_naming_its_chunk_and_the_cluster_is_closed():
    tasks = [{"x": i, "bad": 3, "start": 10 * i, "stop": 10 * i + 10} for i in range(6)]
    with pytest.raises(DaskBackendError) as err:
        dask_map(_dask_tasks.fail_on, tasks)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith("chunk 4 of 6 [30, 40) failed on a Dask worker: ZeroDivisionError: injected failure")
    assert "x = 3" in msg
    assert _wait_gone() == []


def test_error_in_the_parent_callback_also_closes_the_cluster():
    # what Ctrl-C does: an exception raised in the parent while results arrive
    def interrupt(i, result):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        dask_map(_dask_tasks.square_late, [{"x": i, "delay": 0.0} for i in range(4)], on_result=interrupt)
    assert _wait_gone() == []


def test_existing_scheduler_is_used_and_left_running():
    with _cluster() as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        workers_before = set(cluster.scheduler_info["workers"])
        calls = []
        out = dask_map(_dask_tasks.square_late, [{"x": i, "delay": 0.0} for i in range(5)], scheduler=address,
                       on_result=lambda i, r: calls.append(i))
        assert [r for r, _ in out] == [0, 1, 4, 9, 16]
        assert {pid for _, pid in out} <= set(_worker_processes())  # the cluster's own worker processes
        assert sorted(calls) == list(range(5))
        # keep=False (map_chunks' sink): every result reaches on_result, none is kept in the returned list
        streamed = {}
        kept = dask_map(_dask_tasks.square_late, [{"x": i, "delay": 0.0} for i in range(5)], scheduler=address,
                        on_result=lambda i, r: streamed.__setitem__(i, r[0]), keep=False)
        assert kept == [None] * 5 and streamed == {i: i * i for i in range(5)}
        # the cluster is still there: a second run on it works, with the same workers
        assert [r for r, _ in dask_map(_dask_tasks.square_late, [{"x": 7, "delay": 0.0}], scheduler=address)] == [49]
        assert set(cluster.scheduler_info["workers"]) == workers_before
        # and a failing task there leaves it running too
        with pytest.raises(DaskBackendError, match=r"^chunk 2 of 3 failed on a Dask worker: ZeroDivisionError"):
            dask_map(_dask_tasks.fail_on, [{"x": i, "bad": 1} for i in range(3)], scheduler=address)
        assert dask_map(_dask_tasks.fail_on, [{"x": 5, "bad": 1}], scheduler=address) == [5]


def test_dead_worker_names_the_chunk():
    import dask

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with pytest.raises(DaskBackendError) as err:
            dask_map(_dask_tasks.die_on, [{"x": i, "bad": 2, "bounds": (5 * i, 5 * i + 5)} for i in range(4)])
    msg = str(err.value)
    assert "\n" not in msg
    # Dask marks every task the dead worker held (allowed-failures 0): the chunk named is one of them
    assert re.match(r"^chunk [1-4] of 4 \[(\d+), (\d+)\): the Dask worker running it died \(killed or out of memory\)", msg), msg
    assert _wait_gone() == []


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:{port}", "127.0.0.1:{port}", "no-port-here", "  "])
def test_unreachable_scheduler_is_one_line_naming_the_option_and_address(address):
    address = address.format(port=_free_port())
    import qmsr_oracle.execution._dask as _dask

    def never(*args, **kwargs):
        raise AssertionError("a Client or a LocalCluster was made for an unreachable scheduler")

    # the probe answers: no Client (whose own retries would wait for its timeout) and no local cluster
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(distributed, "Client", never)
        mp.setattr(_dask, "_local_cluster", never)
        with pytest.raises(DaskBackendError) as err:
            dask_map(_dask_tasks.square_late, [{"x": 1, "delay": 0.0}], scheduler=address, connect_timeout=2.0)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith("`--scheduler`: ")
    assert address.strip() in msg


def test_unreachable_scheduler_prints_nothing_else(capfd):
    # a Client whose constructor failed would print a traceback when garbage-collected
    import gc

    with pytest.raises(DaskBackendError):
        dask_map(_dask_tasks.square_late, [{"x": 1, "delay": 0.0}], scheduler=f"tcp://127.0.0.1:{_free_port()}",
                 connect_timeout=1.0)
    gc.collect()
    time.sleep(0.5)
    gc.collect()
    captured = capfd.readouterr()
    assert captured.err == "" and captured.out == ""


@pytest.mark.parametrize("task, where", [
    ({"start": 4, "stop": 9}, "chunk 2 of 5 [4, 9)"),
    ({"bounds": (0, 3), "x": 1}, "chunk 2 of 5 [0, 3)"),
    (("cache.h5", (12, 20), {"opt": 1}), "chunk 2 of 5 [12, 20)"),
    (("cache.h5", (True, 2)), "chunk 2 of 5"),
    (17, "chunk 2 of 5"),
])
def test_describe_task(task, where):
    assert describe_task(1, 5, task) == where


def test_keep_cluster_serves_every_map_with_one_cluster_and_closes_it():
    import qmsr_oracle.execution._dask as _dask_backend

    starts = []
    original = _dask_backend._local_cluster

    def counted(n):
        starts.append(n)
        return original(n)

    _dask_backend._local_cluster = counted
    try:
        with _dask_backend.keep_cluster(n_workers=2):
            first = dask_map(_dask_tasks.square_late, [{"x": i, "delay": 0.02} for i in range(6)])
            alive = set(_worker_processes())
            # a map asking for another worker count still uses the command's cluster
            second = dask_map(_dask_tasks.square_late, [{"x": i, "delay": 0.02} for i in range(6)], n_workers=1)
            assert set(_worker_processes()) == alive and len(alive) == 2
    finally:
        _dask_backend._local_cluster = original
    assert starts == [2]
    assert [r for r, _ in first] == [r for r, _ in second] == [i * i for i in range(6)]
    assert {pid for _, pid in first + second} <= alive
    assert _wait_gone() == []
