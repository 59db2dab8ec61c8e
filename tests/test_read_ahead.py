"""The read-ahead of an in-process chunked solve (one job).

With ``--jobs 1`` the chunks run one after the other in the command's
process; each chunk's samples are read (from a statistics file) or read and
reduced (from a cache) in one thread while the previous chunk is solved and
written (``qmsr_oracle.oracle._chunked._Ahead``). Checked here: the reads
after the first run in that thread, one task ahead; the results equal, bit
for bit, a run whose workers read their own chunks (no read-ahead); a task
the run skips (a journalled one) leaves its read-ahead unused without
changing the next one's result; a read's error is raised by its own task;
every read runs with one BLAS thread, and the process's thread settings are
restored after the run.
"""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

import qmsr_oracle.oracle._chunked as chunked
import qmsr_oracle.stats as stats_pkg
from qmsr_oracle.cache import CacheError
from qmsr_oracle.execution import Execution
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.stats import reduce_cache, resolve_source, write_stats
from tests.cachegen import build_arrays, write_h5_cache


@pytest.fixture(autouse=True)
def several_blas_threads():
    """More than one BLAS thread around each test (tests/conftest.py gives the suite one): a read that ran
    without its one-thread limit shows here as more than one."""
    with threadpool_limits(limits=max(2, os.cpu_count() or 1), user_api="blas"):
        assert {lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"} - {1}
        yield


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("ahead")
    arrays = build_arrays(np.random.default_rng(11), n_images=14, K=3, dim=16, samples_per_image=2, n_queries=6)
    cache = write_h5_cache(d / "c.h5", arrays)
    full = write_stats(reduce_cache(cache), d / "full.stats.h5")  # not c.stats.h5: the cache stays a cache
    return {"cache": cache, "stats": full}


def _reads(monkeypatch):
    """(thread name, BLAS thread counts) of every chunk read from a file from now on."""
    seen = []
    real = stats_pkg.read_source

    def spy(source, rows, timings):
        if source[0] == "arrays":  # a chunk solved on arrays read before: no read
            return real(source, rows, timings)
        blas = sorted({lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"})
        seen.append((threading.current_thread().name, blas))
        return real(source, rows, timings)

    monkeypatch.setattr(stats_pkg, "read_source", spy)
    return seen


def _solve(source, spaces, execution):
    return chunked.solve_chunked(source.task_source, source.rows, spaces, solver="exact", split="all",
                                 iou=source.iou, iou_offsets=source.iou_offsets, cache_rows=source.cache_rows,
                                 execution=execution)


def _same(runs, refs):
    for r, ref in zip(runs, refs, strict=True):
        for key in ("weights", "scores", "ndcg", "bound", "margin", "certified", "samples", "pair_offsets"):
            a, b = getattr(r, key), getattr(ref, key)
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), key


@pytest.mark.parametrize("kind", ["cache", "stats"])
def test_one_job_reads_ahead_and_equals_workers_reading_their_own_chunks(files, monkeypatch, kind):
    source = resolve_source(files[kind], "all")
    assert source.kind == kind
    spaces = [parse_space(s, source.experts) for s in ("single", "unrestricted")]
    before = threadpool_info()
    seen = _reads(monkeypatch)
    got = _solve(source, spaces, Execution(chunk_size=3))
    n_tasks = -(-source.rows.size // 3)
    assert n_tasks >= 5 and len(seen) == n_tasks
    assert seen[0][0] == threading.main_thread().name  # nothing to overlap the first read with
    assert all(name.startswith("qmsr-oracle-read-ahead") for name, _ in seen[1:]), seen
    assert all(blas in ([], [1]) for _, blas in seen), seen
    assert threadpool_info() == before
    monkeypatch.undo()
    ref = _solve(source, spaces, Execution(chunk_size=3, jobs=2))  # each worker reads its chunk: no read-ahead
    _same(got, ref)


def _tasks(files, kind, chunk_size=3):
    source = resolve_source(files[kind], "all")
    spaces = [parse_space(s, source.experts) for s in ("single", "unrestricted")]
    *_, tasks = chunked._prepare(source.task_source, source.rows, spaces, solver="exact",
                                 iou_offsets=source.iou_offsets, k=10, rng=None, chunk_size=chunk_size,
                                 journal=None, manifest=None, task_arrays=None, options={})
    return tasks


def _same_result(a, b):
    assert a["n_spaces"] == b["n_spaces"]
    for j in range(a["n_spaces"]):
        for key in ("weights", "scores", "bound", "margin", "certified", "degenerate"):
            x, y = a[f"{j}:{key}"], b[f"{j}:{key}"]
            assert (x is None) == (y is None), key
            if x is not None:
                assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), key
    assert set(a["timings"]) == set(b["timings"]) == {"read", "reduce"}


def test_a_skipped_task_leaves_its_read_ahead_unused(files):
    """Tasks 0 and 2 run, 1 does not (its result journalled): each result is its task's own."""
    tasks = _tasks(files, "cache")
    ahead = chunked._Ahead(tasks)
    try:
        got = [ahead(tasks[0]), ahead(tasks[2]), ahead(tasks[3])]
    finally:
        ahead.close()
    for res, task in zip(got, (tasks[0], tasks[2], tasks[3])):
        _same_result(res, chunked.solve_task(task))


def test_a_failed_read_ahead_is_raised_by_its_own_task(files, monkeypatch):
    tasks = _tasks(files, "cache")
    real = stats_pkg.read_source
    bad_rows = tasks[1]["rows"]

    def failing(source, rows, timings):
        if np.array_equal(rows, bad_rows):
            raise CacheError("non-finite value", path=files["cache"], dataset="candidates/raw", row=7)
        return real(source, rows, timings)

    monkeypatch.setattr(stats_pkg, "read_source", failing)
    ahead = chunked._Ahead(tasks)
    try:
        first = ahead(tasks[0])  # task 1's read (ahead, in the thread) fails: not this task's error
        with pytest.raises(CacheError, match="non-finite value"):
            ahead(tasks[1])
    finally:
        ahead.close()
    _same_result(first, chunked.solve_task(tasks[0]))


def test_workers_and_arrays_get_no_read_ahead(files):
    tasks = _tasks(files, "cache")
    for ex in (Execution(chunk_size=3, jobs=2), Execution(chunk_size=3, backend="dask")):
        with chunked._task_function(tasks, ex) as fn:
            assert fn is chunked.solve_task
    with chunked._task_function(tasks[:1], Execution(chunk_size=3)) as fn:  # one task: nothing to read ahead
        assert fn is chunked.solve_task
    arrays = [dict(t, source=("arrays", {})) for t in tasks]  # chunks of statistics in memory: nothing to read
    with chunked._task_function(arrays, Execution(chunk_size=3)) as fn:
        assert fn is chunked.solve_task
    with chunked._task_function(tasks, Execution(chunk_size=3)) as fn:
        assert isinstance(fn, chunked._Ahead)
