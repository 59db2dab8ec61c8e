"""Speed, memory and quality of the surrogate oracle (the paper's LambdaNDCG@10 method).

On a cache or its statistics file (``paper-test`` for the README): the
surrogate for both spaces on the whole split, timed, with its peak RSS and
its ratio of mean NDCG@10 to the exact optimum (computed in the same run)
and the share of samples where it reaches the optimum; a table of the
effect of gamma, annealing, iterations and restarts on a seeded subsample;
and the plain per-sample baseline (``benchmarks/_common.plain_paper_baseline``,
the surrogate's own default hyper-parameters) timed in the same run against
the batched surrogate on the same samples.

    python -m benchmarks.surrogate_quality --cache paper-test.stats.h5
    python -m benchmarks.surrogate_quality --cache paper-test.stats.h5 --skip-full   # ablation and baseline only

The answer is checked: the surrogate (and the plain baseline) must never
exceed the exact bound on any sample (``benchmarks/_checks.check_surrogate_below_bound``);
a failure prints one line and exits with status 1, writing no results.
The baseline needs the D-dimensional features: with a statistics file it
reads the cache recorded in it.

Writes ``benchmarks/results/surrogate_quality.json`` and ``surrogate_quality.md``
(the printed report).
"""

from __future__ import annotations

import argparse
import pathlib
import shlex
import sys
import time

import numpy as np

from benchmarks._checks import AnswerMismatch, check_surrogate_below_bound
from benchmarks._common import (load_average, machine, peak_rss_gb, reset_peak_rss, surrogate_defaults,
                                write_results)
from benchmarks.oracle_speed import baseline_runs, scored_rows
from qmsr_oracle.stats import load_stats
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space


def _gap(exact, sur):
    ok = np.isfinite(exact.bound)
    gap = exact.bound[ok] - sur.ndcg[ok]
    return {"ratio_of_means": float(np.mean(sur.ndcg[ok]) / np.mean(exact.bound[ok])),
            "mean_gap": float(gap.mean()), "share_optimal": float(np.mean(gap <= 1e-9)),
            "max_excess_over_bound": float(max(0.0, -gap.min())) if gap.size else 0.0}


def paper_options() -> dict:
    """The ``paper`` preset's options (keyword arguments of ``solve_space``), ``track_loss`` left to the solver."""
    from solvers.surrogate import SURROGATE_PRESETS

    return {k: v for k, v in SURROGATE_PRESETS["paper"].as_dict().items() if k != "track_loss"}


def ablation_settings() -> list[tuple[str, dict]]:
    """(label, options of ``solve_surrogate``) of the ablation table: the paper's method (``paper`` preset) with one change each, and the defaults."""
    paper = paper_options()
    d = surrogate_defaults()
    g, it = d["gamma"], d["max_iter"]
    return [
        ("gamma 10", dict(paper, gamma=10.0)),
        ("gamma 50", dict(paper, gamma=50.0)),
        (f"gamma {g:g} (paper preset, {it} iterations)", dict(paper)),
        ("gamma 2000", dict(paper, gamma=2000.0)),
        ("annealed gamma 50 → 2000", dict(paper, gamma=50.0, gamma_final=2000.0)),
        (f"gamma {g:g}, 50 iterations", dict(paper, max_iter=50)),
        (f"gamma {g:g}, 2 restarts", dict(paper, restarts=2)),
        ("defaults (2 restarts, 40 iterations)", dict()),
    ]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True, help="v1 cache or its statistics file (`qmsr-oracle reduce`)")
    p.add_argument("--split", default="test")
    p.add_argument("--ablation-samples", type=int, default=300)
    p.add_argument("--baseline-samples", type=int, default=30, help="seeded scored samples of the plain baseline")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-full", action="store_true", help="skip the whole-split runs (ablation and baseline only)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    cache = pathlib.Path(args.cache)
    rng = np.random.default_rng(args.seed)
    load_start = load_average()
    stats = load_stats(cache)  # a cache, or its statistics file
    features = stats.cache_path or cache  # the baseline needs the D-dimensional features
    rows = stats.select(args.split)
    warm = rows[:32]
    for sp in ("single", "unrestricted"):  # warm-up
        solve_space(stats, parse_space(sp, stats.experts), solver="surrogate", samples=warm, max_iter=5)
    raw = solve_space(stats, parse_space("raw", stats.experts), split=args.split)
    full, checks = {}, {}
    try:
        if not args.skip_full:
            for sp in ("single", "unrestricted"):
                space = parse_space(sp, stats.experts)
                t0 = time.perf_counter()
                ex = solve_space(stats, space, split=args.split)
                t_ex = time.perf_counter() - t0
                rss_reset = reset_peak_rss()
                t0 = time.perf_counter()
                su = solve_space(stats, space, solver="surrogate", split=args.split, rng=args.seed)
                t_su = time.perf_counter() - t0
                checks[f"full {sp}"] = check_surrogate_below_bound(ex, su)
                full[sp] = {"surrogate_ndcg@10": su.summary.metrics["ndcg@10"], "exact_ndcg@10": ex.mean_bound,
                            "seconds_surrogate": t_su, "seconds_exact": t_ex,
                            "peak_rss_gb_surrogate": peak_rss_gb() if rss_reset else None, **_gap(ex, su)}
            r = raw.summary.metrics["ndcg@10"]
            for solver in ("surrogate", "exact"):
                s, u = full["single"][f"{solver}_ndcg@10"], full["unrestricted"][f"{solver}_ndcg@10"]
                full[f"coverage_{solver}"] = (s - r) / (u - r)
        # ablation on a seeded subsample: gamma, annealing, restarts, iterations
        sub = np.sort(rng.choice(rows, size=min(args.ablation_samples, rows.size), replace=False))
        ablation = []
        for sp in ("single", "unrestricted"):
            space = parse_space(sp, stats.experts)
            ex = solve_space(stats, space, samples=sub)
            for name, opts in ablation_settings():
                t0 = time.perf_counter()
                su = solve_space(stats, space, solver="surrogate", samples=sub, rng=args.seed, **opts)
                seconds = time.perf_counter() - t0
                checks[f"ablation {sp} {name}"] = check_surrogate_below_bound(ex, su)
                ablation.append({"space": sp, "setting": name, "options": opts, "seconds": seconds, **_gap(ex, su),
                                 "ndcg@10": su.summary.metrics["ndcg@10"], "exact": ex.mean_bound})
        scored = scored_rows(stats, args.split)
        bsub = np.sort(rng.choice(scored, size=min(args.baseline_samples, scored.size), replace=False))
        baseline_runs(features, bsub[:2], steps=5)  # warm-up of torch
        b_nd, b_s = baseline_runs(features, bsub)
        space = parse_space("unrestricted", stats.experts)
        t0 = time.perf_counter()
        su_b = solve_space(stats, space, solver="surrogate", samples=bsub, rng=args.seed, **paper_options())
        t_sub = (time.perf_counter() - t0) / bsub.size
        ex_b = solve_space(stats, space, samples=bsub)
        checks["baseline samples, surrogate"] = check_surrogate_below_bound(ex_b, su_b)
        excess = b_nd - ex_b.bound
        if np.any(excess > 1e-9):
            raise AnswerMismatch(f"unrestricted: the plain baseline reaches NDCG@10 {float(b_nd[np.argmax(excess)])!r} above "
                                 f"the exact bound {float(ex_b.bound[np.argmax(excess)])!r} on sample {int(bsub[np.argmax(excess)])}")
    except AnswerMismatch as e:
        print(f"surrogate_quality: answer check FAILED: {e}", file=sys.stderr)
        return 1
    d = surrogate_defaults()
    report = {"machine": machine(),
              "command": "python -m benchmarks.surrogate_quality " + shlex.join(argv),
              "cache": str(cache), "features": str(features), "split": args.split, "n_samples": int(rows.size),
              "raw_ndcg@10": raw.summary.metrics["ndcg@10"], "full": full, "ablation": ablation,
              "baseline": {"n": int(bsub.size), "samples": bsub.tolist(),
                           "settings": {**{k: d[k] for k in ("gamma", "lr", "max_iter", "k", "truncate")},
                                        "betas": list(d["betas"]), "eps": d["eps"]},
                           "seconds_per_sample": float(b_s.mean()), "ndcg@10": float(np.nanmean(b_nd)),
                           "exact_ndcg@10_same_samples": float(np.nanmean(ex_b.bound)),
                           "batched_surrogate_seconds_per_sample_same_samples": t_sub,
                           "batched_surrogate_ndcg@10_same_samples": float(np.nanmean(su_b.ndcg))},
              "checks": checks, "peak_rss_gb_process": peak_rss_gb(),
              "load_average_start": load_start, "load_average_end": load_average()}
    md = [f"# Surrogate oracle ({machine()})", "", f"`{report['command']}`", "",
          f"cache `{cache}`, split `{args.split}`, {rows.size} samples; Raw NDCG@10 {report['raw_ndcg@10']:.4f}; "
          f"paper preset (`--surrogate paper`): gamma {d['gamma']:g}, lr {d['lr']:g}, {d['max_iter']} iterations, "
          "one run from Raw; one torch thread", ""]
    if full:
        md += ["| space | surrogate NDCG@10 | exact | ratio | share optimal | mean gap | surrogate s | peak RSS (surrogate run) | exact s |",
               "|---|---|---|---|---|---|---|---|---|"]
        for sp in ("single", "unrestricted"):
            f = full[sp]
            rss = "—" if f["peak_rss_gb_surrogate"] is None else f"{f['peak_rss_gb_surrogate']:.2f} GB"
            md.append(f"| {sp} | {f['surrogate_ndcg@10']:.4f} | {f['exact_ndcg@10']:.4f} | "
                      f"{f['ratio_of_means'] * 100:.1f}% | {f['share_optimal'] * 100:.1f}% | {f['mean_gap']:.4f} | "
                      f"{f['seconds_surrogate']:.1f} | {rss} | {f['seconds_exact']:.1f} |")
        md += ["", f"gain coverage: surrogate {full['coverage_surrogate'] * 100:.1f}%, exact "
                   f"{full['coverage_exact'] * 100:.1f}% (paper, surrogate: 98.3%)", ""]
    md += [f"ablation on {sub.size} seeded samples:", "",
           "| space | setting | NDCG@10 | ratio to exact | share optimal | s |", "|---|---|---|---|---|---|"]
    for a in ablation:
        md.append(f"| {a['space']} | {a['setting']} | {a['ndcg@10']:.4f} | {a['ratio_of_means'] * 100:.1f}% | "
                  f"{a['share_optimal'] * 100:.1f}% | {a['seconds']:.1f} |")
    b = report["baseline"]
    worst = max(c["max_excess_over_bound"] for c in checks.values())
    md += ["", f"plain baseline ({b['n']} seeded scored samples; `torch.optim.Adam` on the D-dimensional features "
               f"with the paper preset's settings, {d['max_iter']} steps): {b['seconds_per_sample']:.3f} s/sample, "
               f"NDCG@10 {b['ndcg@10']:.4f}; batched surrogate (`unrestricted`, paper preset) on the same samples "
               f"{b['batched_surrogate_seconds_per_sample_same_samples'] * 1e3:.1f} ms/sample, NDCG@10 "
               f"{b['batched_surrogate_ndcg@10_same_samples']:.4f}; exact optimum {b['exact_ndcg@10_same_samples']:.4f}",
           "", f"check: the surrogate never exceeds the exact bound ({len(checks)} runs compared sample by sample, "
               f"largest excess {worst:.1e}); nor does the plain baseline",
           "", f"peak RSS of the whole process {report['peak_rss_gb_process']:.2f} GB",
           "", f"load average (1, 5, 15 min) at the start {load_start}, at the end {report['load_average_end']}: this "
               f"machine's 2 cores are shared with other work, so times are noisier (2-3x) than on an idle machine."]
    write_results("surrogate_quality", report, md)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
