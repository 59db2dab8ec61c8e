"""The exact solve of both spaces, this code against an earlier revision, in one run (issue 12 §2).

From a statistics file (``reduce``'s output), as a user runs it: before, two
processes ``solve --space single`` and ``solve --space unrestricted``; now
one process ``solve --space single,unrestricted`` (one statistics load, one
gather, the Gram checks once). The earlier revision is taken from git
(``git archive REV``) into a temporary folder and run with the same Python;
the two are interleaved ``--repeat`` times (the order alternating) and the
fastest of each is reported, with the stage times of that run from
``--json``. The answer is checked: every targets file of the new code must
equal the old one's bit for bit (``benchmarks.solve_identity.compare_files``);
a difference prints one line and exits with status 1, writing no results.

    python -m benchmarks.solve_speed --stats paper-test.stats.h5 --before cb0f11f

Writes ``benchmarks/results/solve_speed.json`` and ``solve_speed.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shlex
import subprocess
import sys
import tempfile
import time

from benchmarks._common import load_average, machine, write_results
from benchmarks.solve_identity import compare_files

SPACES = ("single", "unrestricted")


def solve_timed(code_dir, argv):
    """Run ``qmsr_oracle.cli solve`` of the code in ``code_dir``: (wall seconds, JSON object)."""
    env = dict(os.environ, PYTHONPATH=str(code_dir))
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "qmsr_oracle.cli", "solve", *argv, "--json", "--quiet"],
                         cwd=code_dir, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"solve {' '.join(argv)} failed: {out.stderr.strip()}")
    return wall, json.loads(out.stdout)


def _stages(objs):
    """Sum of the stage timings over the runs of one process' JSON objects."""
    total = {}
    for o in objs:
        for key, v in o["timings"].items():
            total[key] = total.get(key, 0.0) + v
    return total


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stats", required=True, help="statistics file (from `reduce`)")
    p.add_argument("--before", default="cb0f11f", help="git revision of the earlier code (default: before issue 12 §2)")
    p.add_argument("--split", default="test")
    p.add_argument("--repeat", type=int, default=2, help="interleaved repetitions (the fastest of each is reported)")
    p.add_argument("--out-dir", default=None, help="where the targets files go (default: a temporary folder)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    root = pathlib.Path(__file__).resolve().parent.parent
    load_start = load_average()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        old_dir = tmp / "before"
        old_dir.mkdir()
        archive = subprocess.run(["git", "-C", str(root), "archive", args.before], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(old_dir)], input=archive.stdout, check=True)
        out_dir = pathlib.Path(args.out_dir) if args.out_dir else tmp
        out_dir.mkdir(parents=True, exist_ok=True)
        stats = str(pathlib.Path(args.stats).resolve())
        common = ["--cache", stats, "--split", args.split]
        # warm-up (page cache of the statistics file, bytecode compilation of both trees)
        solve_timed(old_dir, [*common, "--space", "raw"])
        solve_timed(root, [*common, "--space", "raw"])
        before, after = [], []
        for r in range(args.repeat):
            for which in (("old", "new") if r % 2 == 0 else ("new", "old")):
                if which == "old":
                    walls, objs = [], []
                    for sp in SPACES:
                        w, o = solve_timed(old_dir, [*common, "--space", sp, "--out", str(out_dir / f"before-{sp}.h5")])
                        walls.append(w)
                        objs.append(o)
                    before.append((sum(walls), walls, objs))
                else:
                    w, o = solve_timed(root, [*common, "--space", ",".join(SPACES),
                                         "--out", str(out_dir / "after-{space}.h5")])
                    after.append((w, [w], o["runs"] + [{"timings": o["timings"]}]))
        for sp in SPACES:
            diff = compare_files(out_dir / f"before-{sp}.h5", out_dir / f"after-{sp}.h5")
            if diff:
                print(f"solve_speed: answer check FAILED: {sp} targets differ from {args.before}'s in "
                      f"{', '.join(diff)}", file=sys.stderr)
                return 1
    b = min(before, key=lambda x: x[0])
    a = min(after, key=lambda x: x[0])
    sb, sa = _stages(b[2]), _stages(a[2])
    report = {
        "machine": machine(), "command": "python -m benchmarks.solve_speed " + shlex.join(argv),
        "stats": stats, "split": args.split, "before": args.before, "repeat": args.repeat,
        "n_samples": a[2][0]["n_samples"],
        "before_seconds": b[0], "before_process_seconds": dict(zip(SPACES, b[1])), "before_stages": sb,
        "after_seconds": a[0], "after_stages": sa,
        "all_before_seconds": [x[0] for x in before], "all_after_seconds": [x[0] for x in after],
        "speedup": b[0] / a[0], "identical_targets": True,
        "load_average_start": load_start, "load_average_end": load_average(),
    }
    keys = ["load", "gather", "intervals", "search", "realise", "evaluate", "write"]
    md = [f"# Exact solve of both spaces: this code against `{args.before}` ({machine()})", "",
          f"`{report['command']}`", "",
          f"statistics `{stats}`, split `{args.split}`: {report['n_samples']} samples. Before: two processes "
          f"(`solve --space single`, `solve --space unrestricted`); after: one (`solve --space "
          f"single,unrestricted`). Whole processes, the fastest of {args.repeat} interleaved runs each "
          f"(all: before {', '.join(f'{x:.1f}' for x in report['all_before_seconds'])} s; after "
          f"{', '.join(f'{x:.1f}' for x in report['all_after_seconds'])} s).", "",
          f"**before {b[0]:.1f} s, after {a[0]:.1f} s: {report['speedup']:.2f}x**; the four targets files are "
          f"identical bit for bit.", "",
          "| stage (s, both spaces) | " + " | ".join(keys) + " |",
          "|---|" + "---|" * len(keys),
          "| before | " + " | ".join(f"{sb.get(k, 0.0):.2f}" for k in keys) + " |",
          "| after | " + " | ".join(f"{sa.get(k, 0.0):.2f}" for k in keys) + " |",
          "| ratio | " + " | ".join((f"{sb[k] / sa[k]:.1f}x" if sa.get(k) and sb.get(k) else "—") for k in keys) + " |",
          "",
          f"load average (1, 5, 15 min) at the start {load_start}, at the end {report['load_average_end']}: this "
          "machine's 2 cores are shared with other work; both codes ran interleaved under the same load."]
    write_results("solve_speed", report, md)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
