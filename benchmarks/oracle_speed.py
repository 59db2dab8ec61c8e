"""Speed and memory of the exact oracle, from the HDF5 cache to both targets files.

Seeded, with a warm-up, the answer checked, and the paper's method written
plainly (per sample, Adam with torch autograd on the full D-dimensional
features, LambdaNDCG@10; ``benchmarks/_common.plain_paper_baseline``) timed
in the same run on a subsample.

    python -m benchmarks.oracle_speed --cache paper-test.h5 [--baseline-samples 30]

Prints a Markdown report and writes ``benchmarks/results/oracle_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from benchmarks._common import machine, peak_rss_gb, plain_paper_baseline
from qmsr_oracle.cache import open_cache
from qmsr_oracle._stats import reduce_cache
from qmsr_oracle.oracle import SEPARATION_TOL, solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import targets_of_run, write_targets

RESULTS = pathlib.Path(__file__).parent / "results"


def _baseline(cache_path, samples, *, steps, rng):
    """Plain per-sample baseline on ``samples``: (ndcg list, seconds list)."""
    nd, secs = [], []
    with open_cache(cache_path) as c:
        for s in samples:
            img, q = c.sample_image[s], c.sample_query[s]
            raw, ex = c.read_candidates(int(c.candidate_offsets[img]), int(c.candidate_offsets[img + 1]))
            text = c.read_text(np.array([q]))[0]
            iou = c.iou[c.iou_offsets[s]:c.iou_offsets[s + 1]]
            v, t = plain_paper_baseline(raw, ex, text, iou, steps=steps)
            nd.append(v)
            secs.append(t)
    return np.array(nd), np.array(secs)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--out-dir", default=None, help="where the two targets files go (default: next to the cache)")
    p.add_argument("--baseline-samples", type=int, default=30)
    p.add_argument("--baseline-steps", type=int, default=100)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    cache = pathlib.Path(args.cache)
    out_dir = pathlib.Path(args.out_dir) if args.out_dir else cache.parent
    rng = np.random.default_rng(args.seed)

    # warm-up: imports, allocator, the solver's first calls, on a few samples
    with open_cache(cache) as c:
        n_total = c.n_samples
    t_all = time.perf_counter()
    stats = reduce_cache(cache)
    stage = {"read": stats.timings["read"], "reduce": stats.timings["reduce"]}
    warm = stats.select(args.split)[:50]
    for sp in ("single", "unrestricted"):
        solve_space(stats, parse_space(sp, stats.experts), samples=warm)

    rows, checks = {}, {}
    for sp in ("single", "unrestricted"):
        t0 = time.perf_counter()
        run = solve_space(stats, parse_space(sp, stats.experts), split=args.split, n_jobs=args.jobs)
        t_solve = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_targets(targets_of_run(run, cache_path=cache), out_dir / f"targets-{sp}.h5")
        t_write = time.perf_counter() - t0
        rows[sp] = {**{k: v for k, v in run.timings.items()}, "write": t_write, "solve_total": t_solve,
                    "ndcg@10": run.summary.metrics["ndcg@10"], "bound@10": run.mean_bound,
                    "n_samples": run.summary.n_samples, "n_tight": run.n_tight}
        ok = np.isfinite(run.bound)
        wide = ok & (run.margin > SEPARATION_TOL)
        checks[sp] = {
            "realised_equals_bound_where_wide": bool(np.all(np.abs(run.ndcg[wide] - run.bound[wide]) <= 1e-12)),
            "never_above_bound": bool(np.all(run.ndcg[ok] <= run.bound[ok] + 1e-12)),
            "n_wide": int(wide.sum()), "n_scored": int(ok.sum()),
        }
        if not (checks[sp]["realised_equals_bound_where_wide"] and checks[sp]["never_above_bound"]):
            raise SystemExit(f"check failed for {sp}: {checks[sp]}")
    total = time.perf_counter() - t_all
    n_split = rows["single"]["n_samples"]

    # baseline on a seeded subsample of scored samples, same run
    test_rows = stats.select(args.split)
    scored_rows = [s for s in test_rows if stats.iou[stats.iou_offsets[s]:stats.iou_offsets[s + 1]].max() > 0]
    sub = np.sort(rng.choice(scored_rows, size=min(args.baseline_samples, len(scored_rows)), replace=False))
    _baseline(cache, sub[:2], steps=5, rng=rng)  # warm-up of torch
    base_nd, base_s = _baseline(cache, sub, steps=args.baseline_steps, rng=rng)
    exact_sub = solve_space(stats, parse_space("unrestricted", stats.experts), samples=sub)
    per_sample_exact = total / (2 * n_split)  # whole process, both spaces, per sample and space
    ratio = base_s.mean() / per_sample_exact
    report = {
        "machine": machine(), "cache": str(cache), "n_samples_cache": n_total, "split": args.split,
        "n_samples": n_split, "total_seconds_both_spaces": total, "stages_shared": stage, "spaces": rows,
        "checks": checks, "peak_rss_gb": peak_rss_gb(),
        "baseline": {"n": int(sub.size), "steps": args.baseline_steps, "seconds_per_sample": float(base_s.mean()),
                     "ndcg@10_mean": float(np.nanmean(base_nd)),
                     "exact_bound@10_mean_same_samples": float(np.nanmean(exact_sub.bound)),
                     "exact_seconds_per_sample_and_space_whole_process": per_sample_exact,
                     "speedup_per_sample": float(ratio)},
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "oracle_speed.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"# Exact oracle speed ({machine()})\n")
    print(f"cache `{cache}`, split `{args.split}`: {n_split} samples; both spaces from the HDF5 cache to both "
          f"targets files in **{total:.1f} s**; peak RSS {report['peak_rss_gb']:.2f} GB\n")
    print(f"shared stages: read {stage['read']:.1f} s, reduce {stage['reduce']:.1f} s\n")
    print("| space | gather | intervals | search | realise | evaluate | write | NDCG@10 realised | certified | tight |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for sp, r in rows.items():
        print(f"| {sp} | {r.get('gather', 0):.2f} | {r.get('intervals', 0):.2f} | {r.get('search', 0):.2f} | "
              f"{r.get('realise', 0):.2f} | {r.get('evaluate', 0):.2f} | {r['write']:.2f} | {r['ndcg@10']:.4f} | "
              f"{r['bound@10']:.4f} | {r['n_tight']} |")
    b = report["baseline"]
    print(f"\nplain baseline (Adam on D-dim features, {b['steps']} steps, {b['n']} samples): "
          f"{b['seconds_per_sample']:.3f} s/sample, NDCG@10 {b['ndcg@10_mean']:.4f} vs exact {b['exact_bound@10_mean_same_samples']:.4f} "
          f"on the same samples; exact whole process {b['exact_seconds_per_sample_and_space_whole_process'] * 1e3:.2f} ms per "
          f"sample and space: **{b['speedup_per_sample']:.0f}x** faster")


if __name__ == "__main__":
    main()
