"""The cost of the degenerate fallback in the analyses' 9-expert subset game.

The exact solver gives every degenerate sample it cannot prove the best weights known (the inner list's
realisation, the surrogate's with its default and its paper options on the sample alone, or Raw:
``qmsr_oracle.oracle._exact._best_known``). This measures what that costs in the Shapley game over subsets of the
9 experts, on the built-in `small` data (no degenerate sample: the fallback never runs) and on a copy of it where,
on every image, one candidate (seeded) has one expert (seeded) equal to -Raw (the issue's degenerate world: the
segment from Raw to that expert meets the origin). Three runs of the same sampled Shapley game (``--permutations``
orders, seed 0):

- ``plain``: `small` as it is;
- ``degenerate``: the copy, the fallback on (the default);
- ``no fallback``: the copy, the fallback replaced by keeping the inner list's realisation (what the solver did
  before §4, minus parking at Raw), the baseline for the fallback's time.

Checked: the fallback's subset values are at least the baseline's (it takes the best of its options, the inner
list's realisation among them), and on `small` it is never called.

    python -m benchmarks.degenerate_cost [--cache FILE] [--permutations 2] [--space unrestricted]

Writes ``benchmarks/results/degenerate-cost-<space>.{json,md}`` (with the command and the load average before and
after); the copy of the cache goes to a temporary directory (``--work`` to keep it).
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import sys
import tempfile
import time

import h5py
import numpy as np

from benchmarks._common import load_average, machine, warm_file, write_results
import qmsr_oracle.oracle._exact as exact_mod
from qmsr_oracle.analyses.shapley import expert_shapley
from qmsr_oracle.stats import load_stats


def degenerate_copy(cache, out, *, seed=0):
    """``out``: a copy of ``cache`` where on every image one candidate's expert equals -Raw; returns the count."""
    shutil.copyfile(cache, out)
    rng = np.random.default_rng(seed)
    with h5py.File(out, "r+") as f:
        off = f["images/candidate_offsets"][()]
        raw, ex = f["candidates/raw"], f["candidates/experts"]
        K = ex.shape[1]
        picked = {}
        for i in range(off.size - 1):
            if off[i + 1] > off[i]:
                picked[int(off[i] + rng.integers(off[i + 1] - off[i]))] = int(rng.integers(K))
        rows = np.array(sorted(picked), dtype=np.int64)
        step = ex.chunks[0] if ex.chunks else 4096
        for b0 in range(0, ex.shape[0], step):  # one block of rows at a time, rewritten whole
            here = rows[(rows >= b0) & (rows < b0 + step)]
            if here.size:
                block, rblock = ex[b0:b0 + step], raw[b0:b0 + step]
                for c in here.tolist():
                    block[c - b0, picked[c]] = -rblock[c - b0]  # negation is exact in every float format
                ex[b0:b0 + step] = block
        n = int(rows.size)
    return n


class _Timed:
    """Wraps ``_best_known``: calls, samples handed to it and seconds spent."""

    def __init__(self, fn):
        self.fn, self.calls, self.samples, self.seconds = fn, 0, 0, 0.0

    def __call__(self, *args, **kw):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kw)
        finally:
            self.seconds += time.perf_counter() - t0
            self.calls += 1
            self.samples += len(args[7])


def _run(stats, space, permutations, fallback):
    timed = _Timed(exact_mod._best_known if fallback else (lambda *a, **kw: None))
    saved = exact_mod._best_known
    exact_mod._best_known = timed
    try:
        t0 = time.perf_counter()
        res = expert_shapley(stats, space=space, method="permutation", n_permutations=permutations, seed=0)
        wall = time.perf_counter() - t0
    finally:
        exact_mod._best_known = saved
    return res, dict(seconds=round(wall, 2), subsets=res.subsets_solved, per_subset=round(wall / res.subsets_solved, 3),
                     fallback_calls=timed.calls, fallback_samples=timed.samples,
                     fallback_seconds=round(timed.seconds, 2) if fallback else 0.0,
                     fallback_share=round(timed.seconds / wall, 4) if fallback else 0.0,
                     v_all=res.v_all, v_raw=res.v_raw, n_bounded=res.n_bounded, values=res.values)


def _one_solve(args, plain, deg, n_deg, load0, work, argv):
    """One solve of the 9 experts' space on each world (plain; degenerate with and without the fallback)."""
    from qmsr_oracle import parse_space, solve_space

    rows = {}
    for name, stats, fallback in (("plain", plain, True), ("degenerate", deg, True), ("no fallback", deg, False)):
        timed = _Timed(exact_mod._best_known if fallback else (lambda *a, **kw: None))
        saved = exact_mod._best_known
        exact_mod._best_known = timed
        try:
            t0 = time.perf_counter()
            run = solve_space(stats, parse_space(args.space, stats.experts), split="test")
            wall = time.perf_counter() - t0
        finally:
            exact_mod._best_known = saved
        rows[name] = dict(seconds=round(wall, 2), fallback_samples=timed.samples,
                          fallback_seconds=round(timed.seconds, 2) if fallback else 0.0,
                          fallback_share=round(timed.seconds / wall, 4) if fallback else 0.0,
                          n_samples=int(run.samples.size), n_certified=int(run.certified.sum()),
                          n_degenerate=int(run.n_degenerate), mean_ndcg=float(np.nanmean(run.ndcg)))
    assert rows["plain"]["fallback_samples"] == 0, rows["plain"]
    assert rows["degenerate"]["mean_ndcg"] >= rows["no fallback"]["mean_ndcg"] - 1e-12, rows
    report = dict(command="python -m benchmarks.degenerate_cost " + " ".join(sys.argv[1:] if argv is None else argv),
                  machine=machine(), load_before=load0, load_after=load_average(), cache=pathlib.Path(args.cache).name,
                  space=args.space, degenerate_candidates=n_deg, runs=rows)
    lines = [f"# The degenerate fallback's cost in one solve of the 9 experts ({args.space})", "",
             f"`{report['command']}` on {report['machine']}; load {load0} before, {report['load_after']} after.",
             f"Cache `{report['cache']}`; the degenerate copy has one expert = -Raw on {n_deg} candidates (one per image).", "",
             "| run | wall s | fallback samples | fallback s | share | certified | degenerate left | mean NDCG@10 |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['seconds']:.1f} | {r['fallback_samples']} | {r['fallback_seconds']:.1f} | "
                     f"{100 * r['fallback_share']:.1f}% | {r['n_certified']}/{r['n_samples']} | {r['n_degenerate']} | "
                     f"{r['mean_ndcg']:.4f} |")
    js, md = write_results(f"degenerate-cost-one-solve-{args.space}", report, lines)
    print("\n".join(lines))
    print(f"wrote {js} and {md}", file=sys.stderr)
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=None, help="a cache (default: the built-in `small` data)")
    p.add_argument("--permutations", type=int, default=2)
    p.add_argument("--space", default="unrestricted", choices=["unrestricted", "single"])
    p.add_argument("--work", default=None, help="directory for the degenerate copy (default: a temporary one)")
    p.add_argument("--one-solve", action="store_true",
                   help="time one solve of all 9 experts (the game's largest subset) instead of the game")
    args = p.parse_args(argv)
    if args.cache is None:
        from qmsr_oracle.datasets import default_cache
        args.cache = str(default_cache(statistics=False))
    load0 = load_average()
    work = pathlib.Path(args.work or tempfile.mkdtemp(prefix="degcost-"))
    work.mkdir(parents=True, exist_ok=True)
    copy = work / "degenerate.h5"
    n_deg = degenerate_copy(args.cache, copy)
    plain = load_stats(args.cache, split="test")
    deg = load_stats(copy, split="test")  # reduced from the copy's features
    warm_file(args.cache)
    if args.one_solve:
        return _one_solve(args, plain, deg, n_deg, load0, work, argv)
    rows = {}
    results = {}
    for name, stats, fallback in (("plain", plain, True), ("degenerate", deg, True), ("no fallback", deg, False)):
        results[name], rows[name] = _run(stats, args.space, args.permutations, fallback)
    # the answer checked
    assert rows["plain"]["fallback_calls"] == 0 or rows["plain"]["fallback_samples"] == 0, rows["plain"]
    game_with, game_without = results["degenerate"], results["no fallback"]
    assert game_with.v_all >= game_without.v_all - 1e-12, (game_with.v_all, game_without.v_all)
    extra = rows["degenerate"]["seconds"] - rows["no fallback"]["seconds"]
    report = dict(command="python -m benchmarks.degenerate_cost " + " ".join(sys.argv[1:] if argv is None else argv),
                  machine=machine(), load_before=load0, load_after=load_average(), cache=pathlib.Path(args.cache).name,
                  space=args.space, permutations=args.permutations, degenerate_candidates=n_deg, runs=rows,
                  fallback_extra_seconds=round(extra, 2),
                  fallback_extra_per_subset=round(extra / rows["degenerate"]["subsets"], 3))
    lines = [f"# The degenerate fallback's cost in the 9-expert Shapley game ({args.space})", "",
             f"`{report['command']}` on {report['machine']}; load {load0} before, {report['load_after']} after.",
             f"Cache `{report['cache']}`; the degenerate copy has one expert = -Raw on {n_deg} candidates (one per image).",
             f"Sampled Shapley, {args.permutations} orders, seed 0.", "",
             "| run | subsets | wall s | s / subset | fallback calls | samples | fallback s | share | v(all) | v(Raw) | bounded |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['subsets']} | {r['seconds']:.1f} | {r['per_subset']:.2f} | {r['fallback_calls']} | "
                     f"{r['fallback_samples']} | {r['fallback_seconds']:.1f} | {100 * r['fallback_share']:.1f}% | "
                     f"{r['v_all']:.4f} | {r['v_raw']:.4f} | {r['n_bounded']} |")
    lines += ["", f"The fallback adds {extra:.1f} s to the game ({report['fallback_extra_per_subset']:.2f} s per subset "
              f"solved; the exact game solves {(1 << 9) - 2} subsets besides the two ends)."]
    js, md = write_results(f"degenerate-cost-{args.space}", report, lines)
    print("\n".join(lines))
    print(f"wrote {js} and {md}", file=sys.stderr)
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
