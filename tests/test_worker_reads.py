"""Chunked solves of statistics read from a file: each worker reads its own rows of it (issue 12 §3).

The analyses and ``solve_spaces(..., execution=Execution(jobs=2))`` solve statistics held in
memory. When those were read from a statistics file (``Stats.backing``), a
chunk's task names the file and its rows instead of carrying the chunk's
arrays, and the worker reads them (``read_rows``). Checked here: the tasks
carry no arrays, the results equal the in-process solve bit for bit (for the
whole file, a split read from it, a file of one split, and samples taken
out of order or twice), and a file changed after it was read is refused by the
worker in one line instead of giving numbers of another file.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import qmsr_oracle.oracle._chunked as chunked
from qmsr_oracle.execution import current, using
from qmsr_oracle.stats import read_stats, reduce_cache, write_stats
from qmsr_oracle.cache import CacheError
from qmsr_oracle.oracle import solve_spaces
from qmsr_oracle.spaces import parse_space
from tests.cachegen import build_arrays, write_h5_cache


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("reads")
    arrays = build_arrays(np.random.default_rng(5), n_images=14, K=3, dim=16, samples_per_image=2, n_queries=6)
    cache = write_h5_cache(d / "c.h5", arrays)
    full = write_stats(reduce_cache(cache), d / "full.stats.h5")
    test = write_stats(reduce_cache(cache, split="test"), d / "test.stats.h5")
    return cache, full, test


def _sources(monkeypatch):
    """The kinds of source of every task handed to ``map_chunks`` (tasks run in worker processes)."""
    seen = []
    real = chunked.map_chunks

    def spy(fn, tasks, **kw):
        tasks = list(tasks)
        seen.extend(t["source"][0] for t in tasks)
        return real(fn, tasks, **kw)

    monkeypatch.setattr(chunked, "map_chunks", spy)
    return seen


def _same(runs, refs):
    for r, ref in zip(runs, refs, strict=True):
        for key in ("weights", "scores", "ndcg", "bound", "margin", "samples", "pair_offsets"):
            a, b = getattr(r, key), getattr(ref, key)
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), key


@pytest.mark.parametrize("which, split, order", [("full", "all", None), ("full", "test", None),
                                                  ("test", "test", None), ("full", "all", "shuffled"),
                                                  ("full", "all", "repeated")])
def test_workers_read_their_rows_and_match_in_process(files, monkeypatch, which, split, order):
    _, full, test = files
    stats = read_stats(full if which == "full" else test, split=split)
    assert stats.backing is not None and stats.backing["path"].endswith(f"{which}.stats.h5")
    spaces = [parse_space(s, stats.experts) for s in ("single", "unrestricted")]
    samples = stats.select(split)
    if order == "shuffled":
        samples = np.random.default_rng(0).permutation(samples)
    if order == "repeated":  # the same sample twice, out of order (a bootstrap's draw)
        samples = np.concatenate([samples[5:9], samples[:6]])
    ref = solve_spaces(stats, spaces, split=split, samples=samples)  # in process, from the arrays
    seen = _sources(monkeypatch)
    with using(chunk_size=3):
        got = solve_spaces(stats, spaces, split=split, samples=samples, execution=current().replace(jobs=2))
    assert seen and set(seen) == {"stats-file"}  # no chunk's arrays went through the parent
    _same(got, ref)


def test_statistics_made_in_memory_still_send_arrays(files, monkeypatch):
    cache, _, _ = files
    stats = reduce_cache(cache)
    assert stats.backing is None
    space = parse_space("single", stats.experts)
    ref = solve_spaces(stats, [space], split="all")
    seen = _sources(monkeypatch)
    with using(chunk_size=5):
        got = solve_spaces(stats, [space], split="all", execution=current().replace(jobs=2))
    assert seen and set(seen) == {"arrays"}
    _same(got, ref)


def test_a_file_changed_after_reading_is_refused(files, tmp_path):
    _, full, _ = files
    copy = tmp_path / "copy.stats.h5"
    copy.write_bytes(full.read_bytes())
    stats = read_stats(copy)
    st = os.stat(copy)
    os.utime(copy, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # as a rewrite of the file would
    with using(chunk_size=4), pytest.raises(CacheError, match="changed since this run read it"):
        solve_spaces(stats, [parse_space("single", stats.experts)], split="all", execution=current().replace(jobs=2))
