"""``--jobs`` over fixed chunks (issue 12 §3): the same numbers, bit for bit, whatever --jobs and --chunk-size.

Every comparison is of whole files or arrays, bit for bit (``np.array_equal``
with matching dtypes), against an independent reference: the unchunked
in-process computation (``reduce_cache`` / ``solve_space`` with one job, the
code path of ``--jobs 1`` before the chunk engine). A chunking that mixed up
rows, dropped a chunk, reordered groups or seeded by execution order would
differ.
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

import qmsr_oracle.oracle._surrogate as surrogate_run
from qmsr_oracle.execution import Execution
from qmsr_oracle.stats import reduce_cache, write_stats
from qmsr_oracle.cli import main
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import read_targets, targets_of_run, write_targets
from tests.cachegen import build_arrays, write_h5_cache


def h5_content(path) -> dict:
    """Every dataset (array) and attribute of an HDF5 file, by name."""
    out = {}
    with h5py.File(path, "r") as f:
        for k, v in f.attrs.items():
            out["@" + k] = np.asarray(v)
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]
        f.visititems(visit)
    return out


def assert_same_h5(a, b):
    ca, cb = h5_content(a), h5_content(b)
    assert sorted(ca) == sorted(cb)
    for k in ca:
        x, y = np.asarray(ca[k]), np.asarray(cb[k])
        assert x.dtype == y.dtype, k
        if x.dtype.kind == "f":
            assert np.array_equal(x, y, equal_nan=True), k
        else:
            assert np.array_equal(x, y), k


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A random cache: 30 images of 3-13 candidates, 60 samples (20 per split), 3 experts."""
    d = tmp_path_factory.mktemp("par")
    arrays = build_arrays(np.random.default_rng(7), n_images=30, K=3, dim=16, samples_per_image=2, n_queries=7)
    return write_h5_cache(d / "c.h5", arrays)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("split", ["all", "test"])
def test_reduce_jobs_and_chunk_sizes_give_the_same_file(cache, tmp_path, capsys, split):
    ref = tmp_path / "ref.h5"
    write_stats(reduce_cache(cache, split=split, max_candidates=10 ** 9), ref)  # one block, in-process
    for name, extra in (("a", ["--jobs", "1"]), ("b", ["--jobs", "2", "--chunk-size", "1"]),
                        ("c", ["--jobs", "2", "--chunk-size", "7"]), ("d", ["--chunk-size", "1000"])):
        out = tmp_path / f"{name}.h5"
        code, _, err = run(capsys, "reduce", "--cache", cache, "--out", out, "--split", split, "--quiet", *extra)
        assert code == 0, err
        assert_same_h5(ref, out)
        assert not (tmp_path / f"{name}.h5.journal").exists()  # removed after success


def _targets_arrays(path) -> dict:
    t = read_targets(path)
    return {"index": t.index, "ndcg": t.ndcg, "bound": t.bound, "offsets": t.offsets, "weights": t.weights,
            "score": t.score, "rho": t.rho, "q": t.q, "certified": t.certified}


def _assert_same_arrays(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        if a[k] is None or b[k] is None:
            assert a[k] is None and b[k] is None, k
            continue
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), k


@pytest.mark.parametrize("space", ["single", "unrestricted", "uniform"])
def test_exact_solve_same_bits_for_any_jobs_and_chunk_size(cache, tmp_path, capsys, space):
    st = reduce_cache(cache, split="test")
    ref = tmp_path / "ref.h5"
    write_targets(targets_of_run(solve_space(st, parse_space(space, st.experts), split="test"),
                                 cache_path=st.cache_path), ref)
    stats_file = tmp_path / "st.h5"
    write_stats(st, stats_file)
    outs = []
    for name, src, extra in (("a", cache, ["--jobs", "1"]), ("b", cache, ["--jobs", "2", "--chunk-size", "1"]),
                             ("c", cache, ["--jobs", "2", "--chunk-size", "3"]),
                             ("d", stats_file, ["--jobs", "2", "--chunk-size", "2"])):
        out = tmp_path / f"{name}.h5"
        code, stdout, err = run(capsys, "solve", "--cache", src, "--space", space, "--out", out, "--json",
                                "--quiet", *extra)
        assert code == 0, err
        outs.append(json.loads(stdout))
        _assert_same_arrays(_targets_arrays(ref), _targets_arrays(out))
        if src == cache:
            assert_same_h5(ref, out)  # attributes too (the cache path, counts)
    assert all(o["metrics"] == outs[0]["metrics"] and o.get("bound@10") == outs[0].get("bound@10") for o in outs)


def test_surrogate_same_bits_for_any_jobs_and_chunk_size(cache, tmp_path, capsys, monkeypatch):
    # groups of 4 samples: the 20 test samples make 5 seeded groups, so chunks of 1 or 2 groups really split the run
    monkeypatch.setattr(surrogate_run, "GROUP", 4)
    st = reduce_cache(cache, split="test")
    for space in ("single", "unrestricted"):
        ref = solve_space(st, parse_space(space, st.experts), solver="surrogate", split="test", rng=5)
        want = {"weights": ref.weights, "score": ref.scores, "ndcg": ref.ndcg}
        for extra in (["--jobs", "1", "--chunk-size", "4"], ["--jobs", "2", "--chunk-size", "4"],
                      ["--jobs", "2", "--chunk-size", "8"], ["--jobs", "2"]):
            out = tmp_path / f"s-{space}-{'-'.join(extra)}.h5"
            code, _, err = run(capsys, "solve", "--cache", cache, "--space", space, "--solver", "surrogate",
                               "--seed", "5", "--out", out, "--quiet", *extra)
            assert code == 0, err
            t = read_targets(out)
            _assert_same_arrays(want, {"weights": t.weights, "score": t.score, "ndcg": t.ndcg})


def test_surrogate_restarts_seeded_by_group_not_by_worker(cache, monkeypatch):
    """With random restarts (short runs, so that the starts show) the seed matters; chunked over 2 workers, each
    group still gets its own seed."""
    monkeypatch.setattr(surrogate_run, "GROUP", 4)
    st = reduce_cache(cache, split="test")
    sp = parse_space("unrestricted", st.experts)
    got = {}
    for seed in (0, 1):
        serial = solve_space(st, sp, solver="surrogate", split="test", rng=seed, restarts=2, max_iter=5)
        chunked = solve_space(st, sp, solver="surrogate", split="test", rng=seed, restarts=2, max_iter=5,
                             execution=Execution(jobs=2))
        assert np.array_equal(serial.weights, chunked.weights) and np.array_equal(serial.scores, chunked.scores)
        got[seed] = serial.weights
    assert not np.array_equal(got[0], got[1])  # a chunking that dropped the seed would make these equal


def _untimed(obj):
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if "seconds" not in k and k != "timings"}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


@pytest.mark.parametrize("solver", ["exact", "surrogate"])
def test_analyze_removal_same_for_any_jobs(cache, capsys, solver, monkeypatch):
    monkeypatch.setattr(surrogate_run, "GROUP", 4)
    got = []
    for extra in (["--jobs", "1"], ["--jobs", "2", "--chunk-size", "1"], ["--jobs", "2", "--chunk-size", "4"]):
        code, out, err = run(capsys, "analyze", "removal", "--cache", cache, "--solver", solver, "--json",
                             "--quiet", *extra)
        assert code == 0, err
        got.append(_untimed(json.loads(out)))
    assert got[1] == got[0] and got[2] == got[0]
    assert got[0]["full"] >= got[0]["raw"]  # the curves are real numbers, not all equal placeholders


def test_solve_space_in_memory_jobs_equal_serial(cache):
    """The analyses' path: ``solve_space(..., execution=Execution(jobs=2))`` on statistics in memory."""
    st = reduce_cache(cache)
    sp = parse_space("unrestricted", st.experts)
    samples = np.array([0, 5, 6, 7, 30, 59])  # an explicit, non-contiguous subset
    a = solve_space(st, sp, split="all", samples=samples)
    b = solve_space(st, sp, split="all", samples=samples, execution=Execution(jobs=2))
    for f in ("weights", "scores", "ndcg", "bound", "margin", "certified", "sample_index", "pair_offsets"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f
    assert a.status == b.status and a.summary.metrics == b.summary.metrics


def test_bad_chunk_size_is_one_line(cache, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reduce", "--cache", str(cache), "--out", str(tmp_path / "x.h5"), "--chunk-size", "0"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1 and "chunk size" in err
    assert not (tmp_path / "x.h5").exists()


def test_several_spaces_chunked_equal_each_alone(cache, tmp_path, capsys):
    """``--space single,unrestricted --jobs 2``: each chunk read once for both spaces, each file bitwise a lone run's."""
    both = tmp_path / "both"
    both.mkdir()
    code, _, err = run(capsys, "solve", "--cache", cache, "--space", "single,unrestricted", "--out", both,
                       "--jobs", "2", "--chunk-size", "3", "--quiet")
    assert code == 0, err
    for space in ("single", "unrestricted"):
        alone = tmp_path / f"{space}.h5"
        assert run(capsys, "solve", "--cache", cache, "--space", space, "--out", alone, "--quiet")[0] == 0
        assert_same_h5(alone, both / f"targets-{space}.h5")


def test_loky_runs_tell_the_resource_tracker_not_to_warn_and_keep_a_users_filter():
    """An interrupted --jobs N run prints one line: loky's resource tracker, started with this process's
    environment, is told not to add its "leaked semaphore" warning (it still cleans up); a user's own
    PYTHONWARNINGS is left as it is."""
    import os
    import subprocess
    import sys

    code = ("import os, time\n"
            "from qmsr_oracle.execution import Execution, map_chunks\n"
            "map_chunks(time.sleep, [0.0, 0.0], execution=Execution(jobs=2), progress=False)\n"
            "print(os.environ.get('PYTHONWARNINGS'))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "ignore:resource_tracker:UserWarning"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**env, "PYTHONWARNINGS": "default"})
    assert out.stdout.strip() == "default"
