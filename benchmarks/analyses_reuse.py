"""Speed of the expert-removal analysis with and without reuse across subsets.

Seeded (the cache is fixed), with a warm-up, the answer checked (the reused
values equal the fresh runs' bitwise) and the baseline (every subset solved
from scratch) timed in the same run.

    python -m benchmarks.analyses_reuse [--cache FILE] [--space unrestricted]

Prints a Markdown report and writes ``benchmarks/results/analyses_reuse.json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from benchmarks._common import machine
from qmsr_oracle._stats import load_stats
from qmsr_oracle.analyses import SubsetGame, removal_curves

RESULTS = pathlib.Path(__file__).parent / "results"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=None, help="cache or statistics file (default: the built-in `small` data)")
    p.add_argument("--space", default="unrestricted", choices=["unrestricted", "single"])
    p.add_argument("--split", default="test")
    args = p.parse_args(argv)
    if args.cache is None:
        from qmsr_oracle._defaults import default_cache

        args.cache = default_cache(progress=False)
    stats = load_stats(args.cache)
    warm = SubsetGame(stats, space=args.space, split=args.split)  # warm-up: imports, first solves
    warm.value(1)
    rows = {}
    for reuse in (False, True):
        t0 = time.perf_counter()
        game = SubsetGame(stats, space=args.space, split=args.split, reuse=reuse)
        curves = removal_curves(game)
        rows["reuse" if reuse else "fresh"] = {"seconds": time.perf_counter() - t0, **game.counts(),
                                               "curves": curves.as_dict()}
    fresh, reused = rows["fresh"]["curves"], rows["reuse"]["curves"]
    for key in ("full", "leave_one_out", "backward", "forward"):
        if fresh[key] != reused[key]:
            raise SystemExit(f"answer check failed: `{key}` differs between the fresh and the reused runs")
    out = {"cache": str(args.cache), "space": args.space, "split": args.split, "machine": machine(),
           "rows": {k: {kk: vv for kk, vv in v.items() if kk != "curves"} for k, v in rows.items()},
           "speedup": rows["fresh"]["seconds"] / rows["reuse"]["seconds"]}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "analyses_reuse.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = [f"# Expert removal with and without reuse ({args.space}, split {args.split})", "",
             f"Cache `{args.cache}`; {out['machine']}. Values identical in both runs (checked).", "",
             "| run | seconds | subsets | interval solves | search solves |", "|---|---|---|---|---|"]
    for k, v in out["rows"].items():
        lines.append(f"| {k} | {v['seconds']:.1f} | {v['subsets_solved']} | {v['interval_solves']} | {v['search_solves']} |")
    lines += ["", f"Speed-up {out['speedup']:.2f}x."]
    (RESULTS / "analyses_reuse.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
