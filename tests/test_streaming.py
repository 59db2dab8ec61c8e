"""Streamed outputs (issue 12 §4): ``reduce --out`` and ``solve --out`` write each chunk's rows as it arrives.

References are independent of the streamed path: the in-memory computations
the command line ran before (``write_stats(reduce_cache(...))`` with one
block; ``write_targets(targets_of_run(run))`` of ``solve_chunked``'s run, the
library's assembling path), compared with the files the commands write now,
every dataset and attribute bit for bit (``assert_same_h5``).

The caches here have their samples **shuffled** relative to their images
(a reduction's chunk of images then holds samples from all over the cache,
so its dot rows are scattered: a sink that wrote them as one block, or in
arrival order, would be caught), and 9 experts (the paper's K: ``rho``'s row
sums of 9 weights take numpy's pairwise path, so a per-chunk ``rho`` that
summed differently from the whole array's would differ in the last bit).

Memory: ``tracemalloc`` (numpy reports its buffers to it) shows the
streamed commands' peak staying well below the size of their output, where
the assembling paths' peak exceeds it: a sink that kept the chunks, or a
writer that assembled the arrays, would fail.
"""

from __future__ import annotations

import json
import tracemalloc

import h5py
import numpy as np
import pytest

import qmsr_oracle.oracle._surrogate as surrogate_run
from qmsr_oracle.execution import DEFAULT_CHUNK_SIZE, Execution
from qmsr_oracle._util.atomic import atomic_output
from qmsr_oracle._util.h5rows import row_runs, write_rows
from qmsr_oracle.stats import resolve_source
from qmsr_oracle.oracle._chunked import solve_chunked, solve_streamed
from qmsr_oracle.stats import reduce_cache, reduce_to_file, write_stats
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import targets_of_run, write_targets
from tests.cachegen import build_arrays, write_h5_cache
from tests.test_journal import chunk_files, killed_run, run
from tests.test_parallel import assert_same_h5


def shuffled_samples(arrays: dict, rng) -> dict:
    """``arrays`` with its samples in a random order (their pairs moved with them): images no longer in sample order."""
    n = arrays["sample_image"].shape[0]
    perm = rng.permutation(n)
    offs = arrays["iou_offsets"]
    ious = [arrays["iou"][offs[s]:offs[s + 1]] for s in perm]
    out = dict(arrays)
    out["sample_image"] = arrays["sample_image"][perm]
    out["sample_query"] = arrays["sample_query"][perm]
    out["split"] = np.asarray(arrays["split"])[perm]
    out["iou"] = np.concatenate(ious).astype(np.float32)
    out["iou_offsets"] = np.concatenate([[0], np.cumsum([v.size for v in ious])])
    return out


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """24 images of 3-13 candidates, 48 samples in random order (16 per split), 9 experts."""
    d = tmp_path_factory.mktemp("stream")
    rng = np.random.default_rng(23)
    arrays = shuffled_samples(build_arrays(rng, n_images=24, K=9, dim=16, samples_per_image=2, n_queries=9), rng)
    assert np.any(np.diff(arrays["sample_image"]) < 0)  # really out of image order
    return write_h5_cache(d / "c.h5", arrays)


# -- write_rows


@pytest.mark.parametrize("rows", [[], [4], [0, 1, 2], [7, 3, 4, 5, 0, 9], [9, 8, 7, 6], [2, 5, 11, 1]])
def test_write_rows_is_fancy_assignment(tmp_path, rows):
    rows = np.array(rows, dtype=np.int64)
    rng = np.random.default_rng(len(rows))
    values = rng.standard_normal((rows.size, 3))
    ref = np.full((12, 3), -1.0)
    ref[rows] = values
    with h5py.File(tmp_path / "w.h5", "w") as f:
        ds = f.create_dataset("x", data=np.full((12, 3), -1.0))
        n_runs = write_rows(ds, rows, values)
        assert np.array_equal(ds[()], ref)
    assert n_runs == len(row_runs(rows)[1])
    assert n_runs == (0 if rows.size == 0 else 1 + int(np.sum(np.diff(np.sort(rows)) != 1)))


def test_write_rows_refuses_duplicates_and_length_mismatch():
    a = np.zeros((5, 2))
    with pytest.raises(ValueError, match="twice"):
        write_rows(a, np.array([1, 1]), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="rows but"):
        write_rows(a, np.array([1, 2]), np.zeros((3, 2)))


# -- reduce


@pytest.mark.parametrize("split", ["all", "test"])
def test_streamed_reduce_file_is_bitwise_the_in_memory_one(cache, tmp_path, capsys, split):
    ref = tmp_path / "ref.h5"
    write_stats(reduce_cache(cache, split=split, max_candidates=10 ** 9), ref)  # one block, in-process
    for name, extra in (("a", []), ("b", ["--chunk-size", "1"]), ("c", ["--chunk-size", "7"]),
                        ("d", ["--jobs", "2"]), ("e", ["--jobs", "2", "--chunk-size", "1"]),
                        ("f", ["--jobs", "2", "--chunk-size", "7"])):
        out = tmp_path / f"{name}.h5"
        code, _, err = run(capsys, "reduce", "--cache", cache, "--out", out, "--split", split, "--quiet", *extra)
        assert code == 0, err
        assert_same_h5(ref, out)
        assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(f"{name}.") or
                      p.name.startswith(f".{name}.")) == [f"{name}.h5"]  # no journal, no temporary file left


def test_reduce_killed_then_resumed_is_bitwise_and_leaves_nothing_beside_the_output(cache, tmp_path, capsys):
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    write_stats(reduce_cache(cache, split="test", max_candidates=10 ** 9), ref)
    argv = ["reduce", "--cache", cache, "--out", out, "--split", "test", "--chunk-size", "3", "--quiet"]
    proc = killed_run(*argv)
    assert proc.returncode == -9, proc.stderr
    jdir = tmp_path / "out.h5.journal"
    assert len(chunk_files(jdir)) == 1
    # the partial output lies in the journal, not beside the output
    assert (jdir / ".partial-0.h5").exists()
    # besides the journal, only the killed writer's lock (its pid, taken over by --resume: issue 23)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.h5.lock", "out.h5.journal", "ref.h5"]
    code, _, err = run(capsys, *argv, "--resume")
    assert code == 0, err
    assert_same_h5(ref, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5", "ref.h5"]


def test_reduce_failure_mid_stream_leaves_no_output(cache, tmp_path, monkeypatch):
    """A chunk that fails after others were written: nothing at the output path, no temporary file."""
    import qmsr_oracle.stats._reduce as _stats

    real = _stats._reduce_task
    calls = []

    def failing(task):
        calls.append(1)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real(task)

    monkeypatch.setattr(_stats, "_reduce_task", failing)
    out = tmp_path / "x.h5"
    with pytest.raises(OSError):
        reduce_to_file(cache, out, execution=Execution(chunk_size=2))
    assert len(calls) == 3 and list(tmp_path.iterdir()) == []


def _peak(fn):
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.fixture(scope="module")
def big_cache(tmp_path_factory):
    """1,500 images of 16 candidates, 3,000 samples in random order, 9 experts, 4 dims: the output dwarfs a chunk."""
    d = tmp_path_factory.mktemp("streambig")
    rng = np.random.default_rng(5)
    arrays = shuffled_samples(build_arrays(rng, n_images=1500, K=9, dim=4, counts=np.full(1500, 16),
                                           samples_per_image=2, n_queries=40), rng)
    return write_h5_cache(d / "big.h5", arrays)


def test_streamed_reduce_peak_memory_is_far_below_the_statistics(big_cache, tmp_path):
    K1 = 10
    stats_bytes = 1500 * 16 * K1 * K1 * 8 + 3000 * 16 * K1 * 8  # gram + a, float64
    held = []  # the assembled statistics measured are the reference file's (one reduction, not two)
    assembled = _peak(lambda: held.append(reduce_cache(big_cache, execution=Execution(chunk_size=16))))
    ref = tmp_path / "ref.h5"
    write_stats(held.pop(), ref)  # written and let go before the streamed measurement
    streamed = _peak(lambda: reduce_to_file(big_cache, tmp_path / "s.h5", execution=Execution(chunk_size=16)))
    assert assembled >= stats_bytes  # the in-memory statistics are held (the measurement sees them)
    assert streamed < 0.25 * stats_bytes, (streamed, stats_bytes)
    assert_same_h5(ref, tmp_path / "s.h5")


# -- solve


def _reference_targets(src, split, names, outs, *, solver="exact", seed=None, chunk_size=None, jobs=1):
    """What ``solve --out`` wrote before it streamed: ``solve_chunked``'s assembled runs, ``write_targets`` each."""
    source = resolve_source(src, split)
    spaces = [parse_space(n, source.experts) for n in names]
    runs = solve_chunked(source.task_source, source.rows, spaces, solver=solver, split=split, iou=source.iou,
                         iou_offsets=source.iou_offsets, cache_rows=source.cache_rows, rng=seed,
                         execution=Execution(chunk_size=chunk_size or DEFAULT_CHUNK_SIZE, jobs=jobs))
    for r, out in zip(runs, outs):
        write_targets(targets_of_run(r, cache_path=source.cache_path), out)
    return runs


def _same_summary(js: dict, ref) -> None:
    assert js["metrics"] == dict(ref.summary.metrics)
    assert js["n_samples"] == ref.summary.n_samples and js["n_scored"] == ref.summary.n_scored
    if ref.bound is not None:
        assert js["n_certified"] == ref.n_certified and js["n_bounded"] == ref.n_bounded
        assert js["bound@10"] == ref.mean_bound or (np.isnan(ref.mean_bound) and js["bound@10"] is None)


@pytest.mark.parametrize("space", ["single", "unrestricted", "uniform"])
def test_streamed_exact_solve_file_is_bitwise_the_assembled_one(cache, tmp_path, capsys, space):
    stats_file = tmp_path / "st.h5"
    write_stats(reduce_cache(cache, split="all"), stats_file)
    for src in (cache, stats_file):
        ref = tmp_path / "ref.h5"
        (ref_run,) = _reference_targets(src, "all", [space], [ref])
        for name, extra in (("a", []), ("b", ["--chunk-size", "1"]), ("c", ["--chunk-size", "7"]),
                            ("d", ["--jobs", "2", "--chunk-size", "5"])):
            out = tmp_path / f"{name}.h5"
            code, stdout, err = run(capsys, "solve", "--cache", src, "--space", space, "--split", "all", "--out",
                                    out, "--json", "--quiet", *extra)
            assert code == 0, err
            assert_same_h5(ref, out)
            _same_summary(json.loads(stdout), ref_run)
            assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(f"{name}.") or
                          p.name.startswith(f".{name}.")) == [f"{name}.h5"]  # no journal, no temporary file left


def test_streamed_several_spaces_and_no_out(cache, tmp_path, capsys):
    names = ["single", "unrestricted", "fixed:E3"]
    refs = [tmp_path / f"ref-{i}.h5" for i in range(3)]
    ref_runs = _reference_targets(cache, "test", names, refs)
    both = tmp_path / "both"
    both.mkdir()
    code, stdout, err = run(capsys, "solve", "--cache", cache, "--space", ",".join(names), "--split", "test",
                            "--out", both, "--jobs", "2", "--chunk-size", "3", "--json", "--quiet")
    assert code == 0, err
    js = json.loads(stdout)
    for ref, name, r, rj in zip(refs, ("single", "unrestricted", "fixed-E3"), ref_runs, js["runs"]):
        assert_same_h5(ref, both / f"targets-{name}.h5")
        _same_summary(rj, r)
    assert sorted(p.name for p in both.iterdir()) == ["targets-fixed-E3.h5", "targets-single.h5",
                                                      "targets-unrestricted.h5"]
    # without --out: the same summary, nothing written
    code, stdout, err = run(capsys, "solve", "--cache", cache, "--space", "unrestricted", "--split", "test",
                            "--chunk-size", "2", "--json", "--quiet")
    assert code == 0, err
    _same_summary(json.loads(stdout), ref_runs[1])


def test_streamed_surrogate_file_is_bitwise_the_assembled_one(cache, tmp_path, capsys, monkeypatch):
    # groups of 4 samples, sorted by candidate count: a chunk's samples (and pairs) are scattered over the run
    monkeypatch.setattr(surrogate_run, "GROUP", 4)
    for space in ("single", "unrestricted"):
        ref = tmp_path / f"ref-{space}.h5"
        (ref_run,) = _reference_targets(cache, "test", [space], [ref], solver="surrogate", seed=3)
        for extra in (["--chunk-size", "4"], ["--jobs", "2", "--chunk-size", "8"]):
            out = tmp_path / f"s-{space}-{extra[-1]}.h5"
            code, stdout, err = run(capsys, "solve", "--cache", cache, "--space", space, "--solver", "surrogate",
                                    "--seed", "3", "--split", "test", "--out", out, "--json", "--quiet", *extra)
            assert code == 0, err
            assert_same_h5(ref, out)
            _same_summary(json.loads(stdout), ref_run)


def test_solve_killed_then_resumed_is_bitwise(cache, tmp_path, capsys):
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    _reference_targets(cache, "all", ["unrestricted"], [ref])
    argv = ["solve", "--cache", cache, "--space", "unrestricted", "--split", "all", "--out", out,
            "--chunk-size", "5", "--quiet"]
    proc = killed_run(*argv)
    assert proc.returncode == -9, proc.stderr
    jdir = tmp_path / "out.h5.journal"
    assert len(chunk_files(jdir)) == 1 and (jdir / ".partial-0.h5").exists()
    # besides the journal, only the killed writer's lock (its pid, taken over by --resume: issue 23)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.h5.lock", "out.h5.journal", "ref.h5"]
    code, _, err = run(capsys, *argv, "--resume")
    assert code == 0, err
    assert_same_h5(ref, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5", "ref.h5"]


def test_streamed_solve_peak_memory_is_far_below_its_pairs(big_cache, tmp_path):
    """A fixed space (no search: fast) over 3,000 samples, 48,000 pairs: the per-pair output is 124 bytes a pair.

    Two worker processes (tracemalloc sees this process only: the command's
    own, which receives every chunk's results). In-process, the worker's
    transient reading of the cache's index (some 35 bytes a pair here) would
    blur the comparison; the reduction above measures the worker too.
    """
    source = resolve_source(big_cache, "all")
    n_pairs = int(source.iou.shape[0])
    K = 9
    out_bytes = n_pairs * (K * 8 + 8 + K * 4 + 8)  # weights, rho, q, score
    space = [parse_space("uniform", source.experts)]
    kw = dict(solver="exact", split="all", iou=source.iou, iou_offsets=source.iou_offsets,
              cache_rows=source.cache_rows, execution=Execution(chunk_size=16, jobs=2))

    def assembled():
        (r,) = solve_chunked(source.task_source, source.rows, space, **kw)
        write_targets(targets_of_run(r, cache_path=source.cache_path), tmp_path / "a.h5")

    peak_assembled = _peak(assembled)
    peak_streamed = _peak(lambda: solve_streamed(source.task_source, source.rows, space, outs=[tmp_path / "s.h5"],
                                                 cache_path=source.cache_path, **kw))
    assert peak_assembled >= out_bytes
    # A sink that kept the chunks, or a writer that assembled the arrays, needs at least the output
    # (the assembling path: 3.4x it). The streamed peak is about 0.3x at rest; it varies with
    # scheduling (loky's thread in this process receives the workers' results while the sink writes:
    # 0.31x and 0.39x seen at load 4-5), hence the bound at half the output.
    assert peak_streamed < 0.5 * out_bytes, (peak_streamed, out_bytes)
    assert_same_h5(tmp_path / "a.h5", tmp_path / "s.h5")


def test_atomic_output_with_given_temporary_replaces_a_leftover(tmp_path):
    tmp = tmp_path / "j" / ".partial-0.h5"
    tmp.parent.mkdir()
    tmp.write_text("left by a killed run")
    out = tmp_path / "o.txt"
    with atomic_output(out, tmp=tmp) as t:
        assert t == tmp and t.read_text() == ""
        t.write_text("new")
    assert out.read_text() == "new" and not tmp.exists()
    with pytest.raises(RuntimeError):
        with atomic_output(out, tmp=tmp) as t:
            t.write_text("half")
            raise RuntimeError("boom")
    assert out.read_text() == "new" and not tmp.exists()


def test_cache_identity_hashed_by_slabs_keeps_the_digest(cache, monkeypatch):
    """The fingerprint read slab by slab is the one recorded in existing statistics files (the whole-array bytes)."""
    import functools
    import hashlib

    import qmsr_oracle.stats._identity as _stats

    def whole(path):  # the digest as computed before: whole datasets, their bytes concatenated
        h = hashlib.sha256()
        with h5py.File(path, "r") as f:
            for name in sorted(f.attrs):
                h.update(name.encode() + b"=" + _stats._canonical(f.attrs[name]) + b"\n")
            for name in _stats._FINGERPRINT_DATA + _stats._FINGERPRINT_SHAPE:
                obj = f.get(name)
                if not isinstance(obj, h5py.Dataset):
                    h.update(f"{name}: none\n".encode())
                    continue
                h.update(f"{name}: {obj.shape} {obj.dtype.str}\n".encode())
                if name in _stats._FINGERPRINT_DATA:
                    h.update(_stats._canonical(obj[()]) + b"\n")
        return h.hexdigest()

    want = whole(cache)
    assert _stats.cache_identity(cache)["fingerprint"] == want
    monkeypatch.setattr(_stats, "_hash_data", functools.partial(_stats._hash_data, slab=7))
    assert _stats.cache_identity(cache)["fingerprint"] == want  # many slabs, ragged last one
