"""Speed of the expert-removal analysis with and without reuse across subsets.

Seeded (the cache is fixed), with a warm-up, the answer checked (the reused
values equal the fresh runs' bitwise) and two baselines timed in the same
run: every subset solved from scratch (``fresh``) and the sample rule alone
(``samples``: a sample whose realised weights survive is kept, every other
one solved from scratch), against both rules (``reuse``: intervals reused
per candidate, issue 9 §1).

    python -m benchmarks.analyses_reuse [--cache FILE] [--space unrestricted] [--split test]

Prints a Markdown report and writes
``benchmarks/results/analyses_reuse_<space>.{json,md}`` (with the command
and the load average before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

from benchmarks._common import machine
from qmsr_oracle.stats import load_stats
from qmsr_oracle.analyses import SubsetGame, removal_curves

RESULTS = pathlib.Path(__file__).parent / "results"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=None, help="cache or statistics file (default: the built-in `small` data)")
    p.add_argument("--space", default="unrestricted", choices=["unrestricted", "single"])
    p.add_argument("--split", default="test")
    args = p.parse_args(argv)
    if args.cache is None:
        from qmsr_oracle.datasets import default_cache

        args.cache = default_cache(progress=False)
    stats = load_stats(args.cache)
    warm = SubsetGame(stats, space=args.space, split=args.split)  # warm-up: imports, first solves
    warm.value(1)
    rows = {}
    load = [os.getloadavg()[0]]
    for name, reuse in (("fresh", False), ("samples", "samples"), ("reuse", True)):
        t0 = time.perf_counter()
        game = SubsetGame(stats, space=args.space, split=args.split, reuse=reuse)
        curves = removal_curves(game)
        rows[name] = {"seconds": time.perf_counter() - t0, **game.counts(), "curves": curves.as_dict()}
        del game
    load.append(os.getloadavg()[0])
    fresh = rows["fresh"]["curves"]
    for name in ("samples", "reuse"):
        for key in ("full", "leave_one_out", "backward", "forward"):
            if fresh[key] != rows[name]["curves"][key]:
                raise SystemExit(f"answer check failed: `{key}` differs between the fresh and the `{name}` runs")
    command = "python -m benchmarks.analyses_reuse " + " ".join(argv if argv is not None else sys.argv[1:])
    out = {"command": command.strip(), "cache": str(args.cache), "space": args.space, "split": args.split,
           "machine": machine(), "loadavg_1min": {"before": load[0], "after": load[1]},
           "rows": {k: {kk: vv for kk, vv in v.items() if kk != "curves"} for k, v in rows.items()},
           "speedup": rows["fresh"]["seconds"] / rows["reuse"]["seconds"],
           "speedup_over_samples": rows["samples"]["seconds"] / rows["reuse"]["seconds"]}
    RESULTS.mkdir(exist_ok=True)
    stem = RESULTS / f"analyses_reuse_{args.space}"
    stem.with_suffix(".json").write_text(json.dumps(out, indent=2) + "\n")
    lines = [f"# Expert removal with and without reuse ({args.space}, split {args.split})", "",
             f"`{out['command']}`", "",
             f"Cache `{args.cache}`; {out['machine']}; load average {load[0]:.1f} before, {load[1]:.1f} after "
             "(a shared machine). Values identical in the three runs (checked).", "",
             "| run | seconds | subsets | interval solves | search solves |", "|---|---|---|---|---|"]
    for k, v in out["rows"].items():
        lines.append(f"| {k} | {v['seconds']:.1f} | {v['subsets_solved']} | {v['interval_solves']} | {v['search_solves']} |")
    lines += ["", f"Speed-up {out['speedup']:.2f}x over fresh runs, {out['speedup_over_samples']:.2f}x over the "
              "sample rule alone."]
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
