"""Speed and quality of the surrogate oracle (the paper's LambdaNDCG@10 method).

On a cache (``paper-test`` for the README): the surrogate for both spaces,
its ratio of mean NDCG@10 to the exact optimum (computed in the same run),
the share of samples where it reaches the optimum, a small table of the
effect of gamma annealing and restarts on a seeded subsample, peak memory,
and the plain per-sample baseline timed in the same run.

    python -m benchmarks.surrogate_quality --cache paper-test.h5 [--ablation-samples 300]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from benchmarks._common import machine, peak_rss_gb
from benchmarks.oracle_speed import _baseline
from qmsr_oracle._stats import load_stats
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space

RESULTS = pathlib.Path(__file__).parent / "results"


def _gap(exact, sur):
    ok = np.isfinite(exact.bound)
    gap = exact.bound[ok] - sur.ndcg[ok]
    return {"ratio_of_means": float(np.mean(sur.ndcg[ok]) / np.mean(exact.bound[ok])),
            "mean_gap": float(gap.mean()), "share_optimal": float(np.mean(gap <= 1e-9)),
            "max_excess_over_bound": float(max(0.0, -gap.min())) if gap.size else 0.0}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--ablation-samples", type=int, default=300)
    p.add_argument("--baseline-samples", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-full", action="store_true", help="only the ablation table")
    args = p.parse_args(argv)
    cache = pathlib.Path(args.cache)
    rng = np.random.default_rng(args.seed)
    stats = load_stats(cache)  # a cache, or its statistics file
    features = stats.cache_path or cache  # the baseline needs the D-dimensional features
    rows = stats.select(args.split)
    warm = rows[:32]
    for sp in ("single", "unrestricted"):  # warm-up
        solve_space(stats, parse_space(sp, stats.experts), solver="surrogate", samples=warm, max_iter=5)
    raw = solve_space(stats, parse_space("raw", stats.experts), split=args.split)
    full = {}
    if not args.skip_full:
        for sp in ("single", "unrestricted"):
            space = parse_space(sp, stats.experts)
            t0 = time.perf_counter()
            ex = solve_space(stats, space, split=args.split)
            t_ex = time.perf_counter() - t0
            t0 = time.perf_counter()
            su = solve_space(stats, space, solver="surrogate", split=args.split, rng=args.seed)
            t_su = time.perf_counter() - t0
            if np.any(su.ndcg[np.isfinite(ex.bound)] > ex.bound[np.isfinite(ex.bound)] + 1e-12):
                raise SystemExit(f"surrogate above the exact bound in {sp}")
            full[sp] = {"surrogate_ndcg@10": su.summary.metrics["ndcg@10"], "exact_ndcg@10": ex.mean_bound,
                        "seconds_surrogate": t_su, "seconds_exact": t_ex, **_gap(ex, su)}
        r = raw.summary.metrics["ndcg@10"]
        for solver in ("surrogate", "exact"):
            s, u = full["single"][f"{solver}_ndcg@10"], full["unrestricted"][f"{solver}_ndcg@10"]
            full[f"coverage_{solver}"] = (s - r) / (u - r)
    # ablation on a seeded subsample: gamma, annealing, restarts, iterations
    sub = np.sort(rng.choice(rows, size=min(args.ablation_samples, rows.size), replace=False))
    # the kernel's defaults: gamma 500, 150 iterations, lr 0.2, no restarts
    settings = [
        ("gamma 10", dict(gamma=10.0)),
        ("gamma 50", dict(gamma=50.0)),
        ("gamma 500 (default)", dict()),
        ("gamma 2000", dict(gamma=2000.0)),
        ("anneal gamma 50→2000", dict(gamma=50.0, gamma_final=2000.0)),
        ("gamma 500, 50 iterations", dict(max_iter=50)),
        ("gamma 500, 2 restarts", dict(restarts=2)),
    ]
    ablation = []
    for sp in ("single", "unrestricted"):
        space = parse_space(sp, stats.experts)
        ex = solve_space(stats, space, samples=sub)
        for name, opts in settings:
            t0 = time.perf_counter()
            su = solve_space(stats, space, solver="surrogate", samples=sub, rng=args.seed, **opts)
            ablation.append({"space": sp, "setting": name, "seconds": time.perf_counter() - t0, **_gap(ex, su),
                             "ndcg@10": su.summary.metrics["ndcg@10"], "exact": ex.mean_bound})
    scored = [s for s in rows if stats.iou[stats.iou_offsets[s]:stats.iou_offsets[s + 1]].max() > 0]
    bsub = np.sort(rng.choice(scored, size=min(args.baseline_samples, len(scored)), replace=False))
    _baseline(features, bsub[:2], steps=5, rng=rng)
    b_nd, b_s = _baseline(features, bsub, steps=150, rng=rng)
    t0 = time.perf_counter()
    su_b = solve_space(stats, parse_space("unrestricted", stats.experts), solver="surrogate", samples=bsub, rng=args.seed)
    t_sub = (time.perf_counter() - t0) / bsub.size
    report = {"machine": machine(), "cache": str(cache), "split": args.split, "n_samples": int(rows.size),
              "raw_ndcg@10": raw.summary.metrics["ndcg@10"], "full": full, "ablation": ablation,
              "baseline": {"n": int(bsub.size), "seconds_per_sample": float(b_s.mean()), "ndcg@10": float(np.nanmean(b_nd)),
                           "batched_surrogate_seconds_per_sample_same_samples": t_sub,
                           "batched_surrogate_ndcg@10_same_samples": float(np.nanmean(su_b.ndcg))},
              "peak_rss_gb": peak_rss_gb()}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "surrogate_quality.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"# Surrogate oracle ({machine()})\n\ncache `{cache}`, split `{args.split}`, {rows.size} samples; "
          f"Raw NDCG@10 {report['raw_ndcg@10']:.4f}; peak RSS {report['peak_rss_gb']:.2f} GB\n")
    if full:
        print("| space | surrogate | exact | ratio | share optimal | surrogate s | exact s |\n|---|---|---|---|---|---|---|")
        for sp in ("single", "unrestricted"):
            f = full[sp]
            print(f"| {sp} | {f['surrogate_ndcg@10']:.4f} | {f['exact_ndcg@10']:.4f} | {f['ratio_of_means'] * 100:.1f}% | "
                  f"{f['share_optimal'] * 100:.1f}% | {f['seconds_surrogate']:.1f} | {f['seconds_exact']:.1f} |")
        print(f"\ngain coverage: surrogate {full['coverage_surrogate'] * 100:.1f}%, exact {full['coverage_exact'] * 100:.1f}% "
              f"(paper, surrogate: 98.3%)\n")
    print(f"ablation on {sub.size} seeded samples:\n\n| space | setting | NDCG@10 | ratio to exact | share optimal | s |\n|---|---|---|---|---|---|")
    for a in ablation:
        print(f"| {a['space']} | {a['setting']} | {a['ndcg@10']:.4f} | {a['ratio_of_means'] * 100:.1f}% | "
              f"{a['share_optimal'] * 100:.1f}% | {a['seconds']:.1f} |")
    b = report["baseline"]
    print(f"\nplain baseline ({b['n']} samples, 150 Adam steps on D-dim features): {b['seconds_per_sample']:.3f} s/sample, "
          f"NDCG@10 {b['ndcg@10']:.4f}; batched surrogate on the same samples {b['batched_surrogate_seconds_per_sample_same_samples'] * 1e3:.1f} ms/sample, "
          f"NDCG@10 {b['batched_surrogate_ndcg@10_same_samples']:.4f}")


if __name__ == "__main__":
    main()
