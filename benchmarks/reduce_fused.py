"""The compiled one-pass reduction against the batched-BLAS one it replaced, on one cache, in one run.

``reduce_slab`` now converts each candidate's K+1 stored rows to float64
once and forms its Gram and text dots from that buffer in one compiled pass
(``solvers.fused_gram``); the baseline is the batched-BLAS path
(``qmsr_oracle.stats._reduce._reduce_slab_blas``: a float64 slab, numpy's stacked
``matmul``, then one product per image with its texts). Both run the same
pipeline (``reduce_cache``, one process, one job) after a warm-up read of
the file and a warm-up reduction of its first images (numba's cached code
loaded); the best of ``--repeats`` runs is kept. The answer is checked:
the two statistics are bitwise equal.

    python -m benchmarks.reduce_fused --cache paper-test.h5

Writes ``benchmarks/results/reduce_fused.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

import contextlib

from qmsr_oracle.cache import open_cache
from qmsr_oracle.stats import read_slab, reduce_cache, reduce_slab
from solvers import COMPILED_MIN_SIZE, MinSize
from benchmarks._common import load_average, machine, warm_file, write_results
from qmsr_oracle.datasets import default_cache


@contextlib.contextmanager
def _reduce_threshold(n):
    """The size from which reductions take the compiled pass (``solvers._jit.COMPILED_MIN_SIZE["reduce"]``)."""
    saved = COMPILED_MIN_SIZE["reduce"]
    COMPILED_MIN_SIZE["reduce"] = MinSize(n, n, saved.unit)
    try:
        yield
    finally:
        COMPILED_MIN_SIZE["reduce"] = saved


def _timed(path, threshold):
    with _reduce_threshold(threshold):
        t0 = time.perf_counter()
        s = reduce_cache(path)
        return time.perf_counter() - t0, s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=None, help="v1 cache (default: the built-in `small` data)")
    p.add_argument("--repeats", type=int, default=1, help="timed runs of each (default 1; the best is kept)")
    args = p.parse_args(argv)
    path = pathlib.Path(args.cache) if args.cache else default_cache(statistics=False)
    load_before = load_average()
    warm_file(path)  # warm-up: the file in the page cache for both
    with open_cache(path) as c:  # warm-up of both paths (numba's cached machine code loaded)
        first = np.arange(min(3, c.n_images))
        slab = read_slab(c, first, np.flatnonzero(np.isin(c.sample_image, first)))
        reduce_slab(c, slab, compiled=True)
        reduce_slab(c, slab, compiled=False)
    new_t, new = min((_timed(path, 0) for _ in range(args.repeats)), key=lambda x: x[0])
    old_t, old = min((_timed(path, 1 << 62) for _ in range(args.repeats)), key=lambda x: x[0])
    if new.gram.tobytes() != old.gram.tobytes() or new.a.tobytes() != old.a.tobytes():
        raise SystemExit("reduce_fused: the compiled statistics differ from the batched-BLAS ones")
    report = {"cache": str(path), "n_candidates": int(new.gram.shape[0]), "n_pairs": int(new.a.shape[0]),
              "compiled_s": new_t, "blas_s": old_t, "speedup": old_t / new_t, "bitwise_equal": True,
              "machine": machine(), "load_average_before": load_before, "load_average_after": load_average(),
              "command": "python -m benchmarks.reduce_fused" + (f" --cache {args.cache}" if args.cache else "")}
    md = [f"# Compiled one-pass reduction vs batched BLAS on {path.name}", "",
          f"`{report['command']}`", "", f"{machine()}; load average {load_before} before, "
          f"{report['load_average_after']} after.", "",
          "| reduction (`reduce_cache`, 1 job, in process) | seconds |", "|---|---:|",
          f"| compiled pass per candidate (`solvers.fused_gram`) | {new_t:.2f} |",
          f"| batched BLAS (`slab_statistics(compiled=False)`, the former path) | {old_t:.2f} |", "",
          f"**Speed-up {old_t / new_t:.2f}x** ({report['n_candidates']} candidates, {report['n_pairs']} pairs); "
          "the statistics are bitwise equal."]
    write_results("reduce_fused", report, md)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
