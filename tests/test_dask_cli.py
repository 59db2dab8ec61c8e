"""``--backend dask`` from the command line (issue 12 §3): reduce, solve and analyze removal on a real cluster.

A LocalCluster of 2 worker processes (1 thread each) on loopback runs the
chunks; every output is compared, bit for bit, with the serial run's
(``--jobs 1``, in-process): the statistics file, the targets file and the
removal analysis' numbers. A backend that returned chunks out of order,
dropped one, or computed with another thread count or order would differ.
One run starts its own LocalCluster (no ``--scheduler``) and must leave no
worker process behind.
"""

from __future__ import annotations

import contextlib
import json
import logging
import pathlib
import signal
import time

import h5py
import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from qmsr_oracle.cli import main  # noqa: E402
from tests.cachegen import build_arrays, write_h5_cache  # noqa: E402

DEADLINE_S = 300


@pytest.fixture(autouse=True)
def deadline():
    def expired(signum, frame):
        raise TimeoutError(f"Dask CLI test still running after {DEADLINE_S} s")

    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(DEADLINE_S)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A random cache: 24 images of 3-13 candidates, 48 samples (16 per split), 3 experts."""
    d = tmp_path_factory.mktemp("daskcli")
    arrays = build_arrays(np.random.default_rng(12), n_images=24, K=3, dim=16, samples_per_image=2, n_queries=7)
    return write_h5_cache(d / "c.h5", arrays)


@pytest.fixture(scope="module")
def scheduler():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                                       silence_logs=logging.CRITICAL, host="127.0.0.1")
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def _worker_processes() -> list[int]:
    import psutil

    pids = []
    for p in psutil.Process().children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if any("spawn_main" in part for part in p.cmdline()):
                pids.append(p.pid)
    return pids


def h5_content(path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        for k, v in f.attrs.items():
            out["@" + k] = np.asarray(v)

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]
            for k, v in obj.attrs.items():
                out[f"{name}@{k}"] = np.asarray(v)
        f.visititems(visit)
    return out


def assert_same_h5(a, b, *, skip=()):
    ca, cb = h5_content(a), h5_content(b)
    assert sorted(ca) == sorted(cb)
    for k in ca:
        if k in skip:
            continue
        x, y = np.asarray(ca[k]), np.asarray(cb[k])
        assert x.dtype == y.dtype, k
        assert x.shape == y.shape, k
        if x.dtype.kind == "f":
            assert np.array_equal(x, y, equal_nan=True), k
        else:
            assert np.array_equal(x, y), k


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _without_time(obj):
    """A JSON value without its wall-clock entries (``seconds``, ``timings``), the rest untouched."""
    if isinstance(obj, dict):
        return {k: _without_time(v) for k, v in obj.items()
                if k not in ("timings", "cache") and not k.startswith("seconds") and not k.endswith("seconds")}
    if isinstance(obj, list):
        return [_without_time(v) for v in obj]
    return obj


@pytest.mark.parametrize("split", ["all", "test"])
def test_reduce_on_a_dask_cluster_writes_the_serial_file(cache, scheduler, tmp_path, capsys, split):
    ref, dsk = tmp_path / "ref.h5", tmp_path / "dask.h5"
    code, _, err = run(capsys, "reduce", "--cache", cache, "--out", ref, "--split", split, "--quiet")
    assert code == 0, err
    code, _, err = run(capsys, "reduce", "--cache", cache, "--out", dsk, "--split", split, "--quiet",
                       "--backend", "dask", "--scheduler", scheduler, "--chunk-size", "5")
    assert code == 0, err
    with h5py.File(dsk, "r") as f:
        n_candidates = f["stats/gram"].shape[0]
    assert n_candidates > 0
    assert_same_h5(ref, dsk)


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_exact_solve_on_a_dask_cluster_gives_the_serial_targets(cache, scheduler, tmp_path, capsys, space):
    ref, dsk = tmp_path / "ref.h5", tmp_path / "dask.h5"
    code, out_ref, err = run(capsys, "solve", "--cache", cache, "--space", space, "--split", "all", "--out", ref,
                             "--json", "--quiet")
    assert code == 0, err
    code, out_dsk, err = run(capsys, "solve", "--cache", cache, "--space", space, "--split", "all", "--out", dsk,
                             "--json", "--quiet", "--backend", "dask", "--scheduler", scheduler, "--chunk-size", "7")
    assert code == 0, err
    a, b = json.loads(out_ref), json.loads(out_dsk)
    assert a["n_samples"] == 48 and a["status"] in ("optimal", "bounded")
    assert _without_time(a) == _without_time(b)
    assert_same_h5(ref, dsk, skip=("@created", "@seconds"))


def test_solve_with_its_own_local_cluster_leaves_no_worker_behind(cache, tmp_path, capsys):
    ref, dsk = tmp_path / "ref.h5", tmp_path / "dask.h5"
    before = set(_worker_processes())
    code, _, err = run(capsys, "solve", "--cache", cache, "--space", "single", "--split", "test", "--out", ref, "--quiet")
    assert code == 0, err
    code, _, err = run(capsys, "solve", "--cache", cache, "--space", "single", "--split", "test", "--out", dsk,
                       "--quiet", "--backend", "dask", "--jobs", "2", "--chunk-size", "4")
    assert code == 0, err
    assert_same_h5(ref, dsk, skip=("@created", "@seconds"))
    t0 = time.monotonic()
    while set(_worker_processes()) - before and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert set(_worker_processes()) - before == set()


def test_analyze_removal_through_one_local_cluster_equals_the_serial_analysis(cache, tmp_path, capsys):
    before = set(_worker_processes())
    code, out_ref, err = run(capsys, "analyze", "removal", "--cache", cache, "--split", "all", "--json", "--quiet")
    assert code == 0, err
    code, out_dsk, err = run(capsys, "analyze", "removal", "--cache", cache, "--split", "all", "--json", "--quiet",
                             "--backend", "dask", "--jobs", "2", "--chunk-size", "9")
    assert code == 0, err
    a, b = json.loads(out_ref), json.loads(out_dsk)
    assert _without_time(a) == _without_time(b)
    assert json.dumps(_without_time(a)) != json.dumps(_without_time({}))  # a real analysis, not an empty object
    t0 = time.monotonic()
    while set(_worker_processes()) - before and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert set(_worker_processes()) - before == set()


def test_unreachable_scheduler_from_the_command_line(cache, tmp_path, capsys):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "t.h5"
    code, stdout, err = run(capsys, "solve", "--cache", cache, "--space", "single", "--out", out, "--quiet",
                            "--backend", "dask", "--scheduler", f"tcp://127.0.0.1:{port}")
    assert code == 2
    assert stdout == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("qmsr-oracle: error: `--scheduler`: cannot reach the Dask scheduler at "
                               f"tcp://127.0.0.1:{port}")
    assert not out.exists()


def test_scheduler_without_the_dask_backend_is_refused(cache, capsys):
    code, stdout, err = run(capsys, "reduce", "--cache", cache, "--out", "never.h5", "--scheduler", "tcp://127.0.0.1:1")
    assert code == 2
    assert err.strip() == "qmsr-oracle: error: `--scheduler` tcp://127.0.0.1:1 needs `--backend dask`"


def test_existing_cluster_started_with_the_dask_command_line(cache, tmp_path, capsys):
    """`dask scheduler` / `dask worker tcp://...` (the README's recipe) in their own processes, then --scheduler."""
    import os
    import subprocess
    import sys

    env = dict(os.environ)
    root = str(pathlib.Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([root, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)  # "installed"
    sched_file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                       "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)],
                                      env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        t0 = time.monotonic()
        while not sched_file.exists() and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard"],
                                      env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with distributed.Client(address, timeout=60, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=60)
        ref, dsk = tmp_path / "ref.h5", tmp_path / "dask.h5"
        code, _, err = run(capsys, "reduce", "--cache", cache, "--out", ref, "--quiet")
        assert code == 0, err
        code, _, err = run(capsys, "reduce", "--cache", cache, "--out", dsk, "--quiet", "--backend", "dask",
                           "--scheduler", address, "--chunk-size", "4")
        assert code == 0, err
        assert_same_h5(ref, dsk)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_relative_paths_reach_workers_running_in_another_folder(cache, scheduler, tmp_path, capsys, monkeypatch):
    # the module's cluster was started in another working directory: tasks must carry absolute paths
    import shutil

    shutil.copy(cache, tmp_path / "rel.h5")
    monkeypatch.chdir(tmp_path)
    code, _, err = run(capsys, "reduce", "--cache", "rel.h5", "--out", "rel.stats.h5", "--quiet",
                       "--backend", "dask", "--scheduler", scheduler, "--chunk-size", "6")
    assert code == 0, err
    code, _, err = run(capsys, "solve", "--cache", "rel.stats.h5", "--space", "single", "--out", "t-dask.h5",
                       "--quiet", "--backend", "dask", "--scheduler", scheduler, "--chunk-size", "5")
    assert code == 0, err
    code, _, err = run(capsys, "solve", "--cache", "rel.stats.h5", "--space", "single", "--out", "t-ref.h5", "--quiet")
    assert code == 0, err
    assert_same_h5("t-ref.h5", "t-dask.h5", skip=("@created", "@seconds"))
