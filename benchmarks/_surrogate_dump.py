"""One surrogate run, written to an ``.npz``: the worker of ``surrogate_speed --against REV``.

Run by path with the code tree under test first on ``PYTHONPATH`` (the
checkout of ``REV`` or this one), so that old and new code run the same
samples, each in a fresh process, and their outputs can be compared bit for
bit. It uses only interfaces that every revision since the surrogate's
batched kernel has (``load_stats``, ``parse_space``, ``solve_space``):

    PYTHONPATH=TREE python benchmarks/_surrogate_dump.py --stats S.stats.h5 --rows rows.npy
        --space single --seed 0 --out out.npz [--options '{"vertex_starts": true}']

Writes ``weights``, ``scores`` and ``ndcg`` (float64) to ``--out`` and prints
one JSON line: the wall and CPU seconds of the timed run (after a short warm-up) and the
files the ``solvers`` and ``qmsr_oracle`` packages were imported from and any of their modules
loaded from outside that tree (proof of which tree ran).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stats", required=True)
    p.add_argument("--rows", required=True, help=".npy of the sample rows of the statistics")
    p.add_argument("--space", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--options", default="{}", help="JSON of extra surrogate options")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    import pathlib
    import sys

    import qmsr_oracle
    import solvers
    # the top package's public names: every revision since the batched kernel exports them there (its
    # submodules moved: `qmsr_oracle._stats` became `qmsr_oracle.stats`), and a submodule that a tree
    # lacks would be found in another install of the package instead
    load_stats, solve_space, parse_space = qmsr_oracle.load_stats, qmsr_oracle.solve_space, qmsr_oracle.parse_space

    stats = load_stats(args.stats)
    rows = np.load(args.rows)
    space = parse_space(args.space, stats.experts)
    options = json.loads(args.options)
    solve_space(stats, space, solver="surrogate", samples=rows[:32], max_iter=5)   # warm-up
    t0, c0 = time.perf_counter(), time.process_time()
    run = solve_space(stats, space, solver="surrogate", samples=rows, rng=args.seed, **options)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    np.savez(args.out, weights=run.weights, scores=run.scores, ndcg=run.ndcg, pair_offsets=run.pair_offsets)
    tree = pathlib.Path(qmsr_oracle.__file__).resolve().parent.parent
    foreign = sorted(name for name, mod in list(sys.modules.items())
                     if name.split(".")[0] in ("qmsr_oracle", "solvers") and getattr(mod, "__file__", None)
                     and not pathlib.Path(mod.__file__).resolve().is_relative_to(tree))
    print(json.dumps({"seconds": seconds, "cpu_seconds": cpu, "solvers": str(solvers.__file__),
                      "qmsr_oracle": str(qmsr_oracle.__file__), "foreign_modules": foreign}))


if __name__ == "__main__":
    main()
