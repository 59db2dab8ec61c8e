"""Speed-up of ``--jobs 2`` over ``--jobs 1`` (issue 12 §3), whole processes, answers checked bit for bit.

Each measured command runs as a user runs it (``python -m qmsr_oracle.cli
...`` in a fresh process), with ``--jobs 1`` (the baseline, in the same run)
and ``--jobs 2`` on the same fixed chunks (``--chunk-size``, the default
unless given), alternating the two so that drifting load hits both alike;
the figure is the best of ``--repeats`` runs of each. Commands:

* ``reduce --split test`` of the cache (every worker reads its own images);
* exact ``solve --space single`` and ``--space unrestricted`` from the
  statistics file that reduce wrote;
* with ``--surrogate``, the surrogate ``solve --space unrestricted`` too.

A warm-up ``reduce`` (not timed) puts the cache in the page cache first.
The answer is checked: the statistics files and the targets files of the two
job counts are compared dataset by dataset, bit for bit (the run fails
otherwise).

    python -m benchmarks.parallel --cache paper-test.h5 [--repeats 2] [--surrogate]

Writes ``benchmarks/results/parallel.json`` and ``benchmarks/results/parallel.md``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import shlex
import subprocess
import sys
import tempfile
import time

import h5py
import numpy as np

from benchmarks._common import load_average, machine, write_results

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_cli(*argv) -> tuple[float, float]:
    """Wall seconds and CPU seconds (user + system, its workers included) of one ``qmsr-oracle`` process."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    c0, t0 = _cpu(), time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "qmsr_oracle.cli", *map(str, argv), "--quiet"], env=env,
                          capture_output=True, text=True)
    seconds, cpu = time.perf_counter() - t0, _cpu() - c0
    if proc.returncode != 0:
        raise SystemExit(f"benchmark command failed ({proc.returncode}): {' '.join(map(str, argv))}\n{proc.stderr}")
    return seconds, cpu


def same_h5(a, b) -> bool:
    """Every dataset of two HDF5 files equal, bit for bit (NaN where NaN)."""
    def content(path):
        out = {}
        with h5py.File(path, "r") as f:
            f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        return out

    ca, cb = content(a), content(b)
    if sorted(ca) != sorted(cb):
        return False
    for k in ca:
        x, y = np.asarray(ca[k]), np.asarray(cb[k])
        if x.dtype != y.dtype or x.shape != y.shape:
            return False
        if not (np.array_equal(x, y, equal_nan=True) if x.dtype.kind == "f" else np.array_equal(x, y)):
            return False
    return True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True, help="v1 feature cache, e.g. paper-test.h5")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--chunk-size", type=int, default=None)
    p.add_argument("--surrogate", action="store_true", help="also time the surrogate (long)")
    p.add_argument("--spaces", default="single,unrestricted", help="exact spaces to time (comma-separated)")
    p.add_argument("--tmp", default=None, help="folder for the outputs (default: a temporary folder)")
    args = p.parse_args(argv)
    chunk = [] if args.chunk_size is None else ["--chunk-size", args.chunk_size]
    load_before = load_average()
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        tmp = pathlib.Path(tmp)
        run_cli("reduce", "--cache", args.cache, "--split", "test", "--out", tmp / "warm.stats.h5", *chunk)  # warm-up
        steps = [("reduce --split test", lambda j: ["reduce", "--cache", args.cache, "--split", "test",
                                                   "--out", tmp / f"s{j}.stats.h5", "--jobs", j, *chunk],
                  lambda j: tmp / f"s{j}.stats.h5")]
        spaces = [("exact", sp) for sp in args.spaces.split(",") if sp] + ([("surrogate", "unrestricted")] if args.surrogate else [])
        for solver, space in spaces:
            steps.append((f"solve {solver} {space}",
                          (lambda solver, space: lambda j: ["solve", "--cache", tmp / "s1.stats.h5", "--space", space,
                                                           "--solver", solver, "--out", tmp / f"t-{solver}-{space}-{j}.h5",
                                                           "--jobs", j, *chunk])(solver, space),
                          (lambda solver, space: lambda j: tmp / f"t-{solver}-{space}-{j}.h5")(solver, space)))
        rows, loads = [], []
        for name, cmd, out in steps:
            times, cpus = {1: [], 2: []}, {1: [], 2: []}
            for r in range(args.repeats):
                for j in ((1, 2) if r % 2 == 0 else (2, 1)):
                    wall, cpu = run_cli(*cmd(j))
                    times[j].append(wall)
                    cpus[j].append(cpu)
                    loads.append(load_average()[0])
            same = same_h5(out(1), out(2))
            if not same:
                raise SystemExit(f"{name}: --jobs 2 gave other numbers than --jobs 1")
            rows.append({"step": name, "jobs1_s": min(times[1]), "jobs2_s": min(times[2]),
                         "speedup": min(times[1]) / min(times[2]), "all_jobs1_s": times[1], "all_jobs2_s": times[2],
                         "jobs1_cpu_s": min(cpus[1]), "jobs2_cpu_s": min(cpus[2]),
                         "identical": same, "command": "qmsr-oracle " + " ".join(shlex.quote(str(a)) for a in cmd(2))})
    tot1, tot2 = sum(r["jobs1_s"] for r in rows), sum(r["jobs2_s"] for r in rows)
    report = {"machine": machine(), "cache": args.cache, "repeats": args.repeats,
              "chunk_size": args.chunk_size, "steps": rows, "total_jobs1_s": tot1, "total_jobs2_s": tot2,
              "total_speedup": tot1 / tot2, "load_before": load_before, "load_1min_during": loads,
              "load_after": load_average(),
              "command": "python -m benchmarks.parallel " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))}
    lines = ["# `--jobs 2` against `--jobs 1`", "",
             f"{machine()}; cache `{args.cache}`; best of {args.repeats} whole-process runs each, alternating; "
             f"load average (1 min) {min(loads):.1f}-{max(loads):.1f} during the run (before: {load_before[0]:.1f}; "
             "2 cores shared with other jobs).", "",
             "| step | --jobs 1 (s) | --jobs 2 (s) | speed-up | CPU s, --jobs 1 | CPU s, --jobs 2 | same bits |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['step']} | {r['jobs1_s']:.1f} | {r['jobs2_s']:.1f} | {r['speedup']:.2f}x | "
                     f"{r['jobs1_cpu_s']:.1f} | {r['jobs2_cpu_s']:.1f} | {'yes' if r['identical'] else 'NO'} |")
    lines += [f"| **total** | {tot1:.1f} | {tot2:.1f} | {tot1 / tot2:.2f}x | | | |", "",
              "CPU s: user + system seconds of the command's process tree (its workers included), the work done "
              "whatever the load; wall seconds are what the shared cores allowed.", "",
              "Answer checked: the statistics and targets files of the two job counts are equal dataset by dataset, "
              "bit for bit.", "", f"Command: `{report['command']}`"]
    write_results("parallel", report, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
