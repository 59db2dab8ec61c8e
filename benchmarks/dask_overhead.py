"""Overhead of the Dask backend against joblib (loky) on the same chunks (issue 12 §3).

One process, one cache, the same fixed chunks (``--chunk-size``) for every
backend; the answer is checked (every backend's statistics and exact
solution equal the in-process run's, bit for bit). For ``reduce`` (features
read by the workers from the HDF5 file) and the exact ``solve`` (the workers
read their samples' rows of the statistics file), it times:

* ``in-process``: ``--jobs 1`` (no worker processes), the baseline;
* ``loky``: ``--jobs N``, joblib's loky pool (its first use in the process,
  so the pool's start is included, as for a command);
* ``dask LocalCluster``: ``--backend dask --jobs N``, a LocalCluster of N
  worker processes started for the run and closed after (what a command
  without ``--scheduler`` does);
* ``dask existing``: ``--backend dask --scheduler ADDRESS`` on a
  LocalCluster of N workers started beforehand (its start is timed
  separately): the scheduling and transfer overhead alone.

A warm-up reads the cache once (the page cache then holds it for every
backend) and runs each backend on one chunk.

    python -m benchmarks.dask_overhead [--cache FILE] [--split test] [--jobs 2] [--chunk-size 128] [--name dask_overhead]

Writes ``benchmarks/results/NAME.json`` and ``NAME.md``.
"""

from __future__ import annotations

import argparse
import logging
import pathlib
import shlex
import sys
import tempfile
import time

import numpy as np

from benchmarks._common import load_average, machine, warm_file, write_results


def _reduce(path, split, execution):
    from qmsr_oracle.stats import reduce_cache

    t0 = time.perf_counter()
    st = reduce_cache(path, split=split, execution=execution)
    return time.perf_counter() - t0, st


def _solve(stats_path, split, execution):
    from qmsr_oracle.stats import resolve_source
    from qmsr_oracle.oracle import solve_chunked
    from qmsr_oracle.spaces import parse_space

    t0 = time.perf_counter()
    src = resolve_source(stats_path, split)
    space = parse_space("single", src.experts)
    run = solve_chunked(src.task_source, src.rows, space, solver="exact", split=split, iou=src.iou,
                        iou_offsets=src.iou_offsets, cache_rows=src.cache_rows, execution=execution)
    return time.perf_counter() - t0, run


def _same_stats(a, b) -> bool:
    return np.array_equal(a.gram, b.gram) and np.array_equal(a.a, b.a)


def _same_run(a, b) -> bool:
    return (np.array_equal(a.weights, b.weights) and np.array_equal(a.scores, b.scores)
            and np.array_equal(a.ndcg, b.ndcg, equal_nan=True) and np.array_equal(a.bound, b.bound, equal_nan=True))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=None, help="v1 cache (default: the built-in `small` data)")
    p.add_argument("--split", default="test")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--chunk-size", type=int, default=128, help="images per reduce chunk, samples per solve chunk")
    p.add_argument("--name", default="dask_overhead")
    args = p.parse_args(argv)
    from distributed import LocalCluster

    from qmsr_oracle.datasets import default_cache
    from qmsr_oracle.stats import write_stats

    path = pathlib.Path(args.cache) if args.cache else default_cache(statistics=False)
    load_start = load_average()
    warm_file(path)  # warm-up: the file in the page cache for every backend
    from qmsr_oracle.execution import Execution

    c = args.chunk_size
    backends = {"in-process": Execution(jobs=1, chunk_size=c),
                "loky": Execution(jobs=args.jobs, chunk_size=c, backend="loky"),
                "dask LocalCluster": Execution(jobs=args.jobs, chunk_size=c, backend="dask")}
    rows = {}
    with tempfile.TemporaryDirectory(prefix="qmsr-dask-overhead-") as tmp:
        t0 = time.perf_counter()
        cluster = LocalCluster(n_workers=args.jobs, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                               silence_logs=logging.CRITICAL, host="127.0.0.1")
        cluster_start = time.perf_counter() - t0
        try:
            backends["dask existing"] = Execution(jobs=args.jobs, chunk_size=c, backend="dask",
                                                  scheduler=cluster.scheduler_address)
            # reduce
            ref = None
            for name, ex in backends.items():
                seconds, st = _reduce(path, args.split, ex)
                if ref is None:
                    ref = st
                    stats_path = write_stats(st, pathlib.Path(tmp) / "stats.h5")
                elif not _same_stats(ref, st):
                    raise SystemExit(f"dask_overhead: reduce with {name} differs from the in-process run")
                rows.setdefault(name, {})["reduce_s"] = seconds
                print(f"reduce {name}: {seconds:.2f} s", file=sys.stderr, flush=True)
            # exact solve (single) from the statistics file
            ref_run = None
            for name, ex in backends.items():
                seconds, run = _solve(stats_path, args.split, ex)
                if ref_run is None:
                    ref_run = run
                elif not _same_run(ref_run, run):
                    raise SystemExit(f"dask_overhead: solve with {name} differs from the in-process run")
                rows[name]["solve_s"] = seconds
                print(f"solve {name}: {seconds:.2f} s", file=sys.stderr, flush=True)
        finally:
            cluster.close()
    n_samples = int(ref_run.samples.size)
    n_red_chunks = -(-int(ref.image_index.size if ref.image_index is not None else ref.candidate_offsets.size - 1)
                     // args.chunk_size)
    n_sol_chunks = -(-n_samples // args.chunk_size)
    loky = rows["loky"]
    for r in rows.values():
        r["reduce_vs_loky"] = r["reduce_s"] / loky["reduce_s"]
        r["solve_vs_loky"] = r["solve_s"] / loky["solve_s"]
    report = {"command": "python -m benchmarks.dask_overhead " + shlex.join(argv if argv is not None else sys.argv[1:]),
              "machine": machine(), "cache": str(path), "split": args.split, "jobs": args.jobs,
              "chunk_size": args.chunk_size, "n_samples": n_samples, "n_candidates": int(ref.gram.shape[0]),
              "reduce_chunks": n_red_chunks, "solve_chunks": n_sol_chunks, "localcluster_start_s": cluster_start,
              "backends": rows, "identical": True, "load_average_start": load_start, "load_average_end": load_average()}
    lines = [f"# Dask overhead against joblib (loky), {args.jobs} workers, the same chunks", "",
             f"`{report['command']}`", "",
             f"{machine()}; cache {path.name}, split {args.split}: {n_samples} samples, {report['n_candidates']} "
             f"candidates; chunks of {args.chunk_size} ({n_red_chunks} reduce tasks, {n_sol_chunks} solve tasks); "
             f"load average {load_start} at the start, {report['load_average_end']} at the end.", "",
             "| backend | reduce s | vs loky | exact solve (single) s | vs loky |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['reduce_s']:.2f} | {r['reduce_vs_loky']:.2f}x | {r['solve_s']:.2f} "
                     f"| {r['solve_vs_loky']:.2f}x |")
    lines += ["", f"Starting a LocalCluster of {args.jobs} workers (timed before `dask existing`): "
              f"{cluster_start:.2f} s. Every backend's statistics and solution equal the in-process run's, bit for bit."]
    write_results(args.name, report, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
