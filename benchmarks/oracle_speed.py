"""Speed and memory of the exact oracle, from the HDF5 cache to both targets files.

Seeded, with a warm-up, the answer checked, and the paper's method written
plainly (per sample, Adam with torch autograd on the full D-dimensional
features, LambdaNDCG@10 with the surrogate's own default hyper-parameters;
``benchmarks/_common.plain_paper_baseline``) timed in the same run on a
seeded subsample of scored samples.

    python -m benchmarks.oracle_speed --cache paper-test.h5 --jobs 2

The answer is checked (``benchmarks/_checks.check_exact_answer``): ``verify``
on both targets files written, realised NDCG@10 against the certificate, and
a seeded subsample against an independent exact reference (MILP, or brute
force on samples of at most 8 candidates) and a dense sampling of weights
scored from the D-dimensional features. A failed check prints one line and
exits with status 1, writing no results.

Writes ``benchmarks/results/oracle_speed.json`` and ``oracle_speed.md``
(the printed report) and the targets files ``targets-single.h5`` and
``targets-unrestricted.h5`` (next to the cache unless ``--out-dir``).
"""

from __future__ import annotations

import argparse
import pathlib
import shlex
import sys
import time

import numpy as np

from benchmarks._checks import AnswerMismatch, check_exact_answer
from benchmarks._common import load_average, machine, peak_rss_gb, plain_paper_baseline, surrogate_defaults, write_results
from qmsr_oracle.cache import open_cache
from qmsr_oracle.execution import Execution
from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.oracle import solve_space, solve_spaces
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import targets_of_run, write_targets


def baseline_runs(cache_path, samples, *, steps=None):
    """Plain per-sample baseline on ``samples`` (the surrogate's defaults unless ``steps``): (ndcg, seconds) arrays."""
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


def scored_rows(stats, split):
    """Rows of ``split`` with a positive IoU (IDCG > 0)."""
    rows = stats.select(split)
    return np.array([s for s in rows if stats.iou[stats.iou_offsets[s]:stats.iou_offsets[s + 1]].max() > 0],
                    dtype=np.int64)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True, help="v1 feature cache (the D-dimensional features: the run reduces it)")
    p.add_argument("--split", default="test")
    p.add_argument("--out-dir", default=None, help="where the two targets files go (default: next to the cache)")
    p.add_argument("--baseline-samples", type=int, default=30, help="seeded scored samples of the plain baseline")
    p.add_argument("--check-samples", type=int, default=8,
                   help="seeded certified samples per space checked against MILP / brute force and dense sampling")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    cache = pathlib.Path(args.cache)
    out_dir = pathlib.Path(args.out_dir) if args.out_dir else cache.parent
    rng = np.random.default_rng(args.seed)
    load_start = load_average()

    with open_cache(cache) as c:
        n_total, dim = c.n_samples, c.D
    t_all = time.perf_counter()
    stats = reduce_cache(cache)
    stage = {"read": stats.timings["read"], "reduce": stats.timings["reduce"]}
    # warm-up: the solver's first calls (imports, allocator, joblib) on a few samples, inside the total
    warm = stats.select(args.split)[:50]
    for sp in ("single", "unrestricted"):
        solve_space(stats, parse_space(sp, stats.experts), samples=warm)

    rows, runs, paths = {}, {}, {}
    # both spaces as `solve --space single,unrestricted` runs them: one gather, the Gram checks once
    t0 = time.perf_counter()
    both = solve_spaces(stats, [parse_space(sp, stats.experts) for sp in ("single", "unrestricted")],
                        split=args.split, execution=Execution(jobs=args.jobs))
    t_both = time.perf_counter() - t0
    for sp, run in zip(("single", "unrestricted"), both):
        t_solve = sum(v for key, v in run.timings.items())  # its share of t_both
        t0 = time.perf_counter()
        paths[sp] = write_targets(targets_of_run(run, cache_path=cache), out_dir / f"targets-{sp}.h5")
        t_write = time.perf_counter() - t0
        runs[sp] = run
        rows[sp] = {**run.timings, "write": t_write, "solve_total": t_solve,
                    "ndcg@10": run.summary.metrics["ndcg@10"], "bound@10": run.mean_bound,
                    "n_samples": run.summary.n_samples, "n_tight": run.n_tight, "status": run.status,
                    "n_certified": run.n_certified, "n_bounded": run.n_bounded, "mean_gap": run.mean_gap}
    total = time.perf_counter() - t_all
    peak = peak_rss_gb()
    n_split = rows["single"]["n_samples"]

    # the answer, checked (not timed): verify, realised vs bound, subsample vs references
    checks = {}
    try:
        for sp in ("single", "unrestricted"):
            checks[sp] = check_exact_answer(stats, cache, runs[sp], paths[sp], n_check=args.check_samples,
                                            seed=args.seed)
    except AnswerMismatch as e:
        print(f"oracle_speed: answer check FAILED: {e}", file=sys.stderr)
        return 1

    # baseline on a seeded subsample of scored samples, same run
    scored = scored_rows(stats, args.split)
    sub = np.sort(rng.choice(scored, size=min(args.baseline_samples, scored.size), replace=False))
    baseline_runs(cache, sub[:2], steps=5)  # warm-up of torch
    base_nd, base_s = baseline_runs(cache, sub)
    exact_sub = solve_space(stats, parse_space("unrestricted", stats.experts), samples=sub)
    if np.any(base_nd > exact_sub.bound + 1e-9):
        print("oracle_speed: answer check FAILED: the plain baseline exceeds the exact bound", file=sys.stderr)
        return 1
    per_sample_exact = total / (2 * n_split)  # whole process, both spaces, per sample and space
    ratio = base_s.mean() / per_sample_exact
    d = surrogate_defaults()
    v = checks["single"]["verify"]
    report = {
        "machine": machine(), "command": "python -m benchmarks.oracle_speed " + shlex.join(argv),
        "cache": str(cache), "n_samples_cache": n_total, "dim": dim, "split": args.split,
        "n_samples": n_split, "total_seconds_both_spaces": total, "solve_seconds_both_spaces": t_both,
        "stages_shared": stage, "spaces": rows,
        "peak_rss_gb": peak, "checks": checks,
        "verify_single": {"command": f"qmsr-oracle verify --cache {cache.name} --targets {paths['single'].name}",
                          "output": v["verdict"], "seconds": v["seconds"]},
        "baseline": {"n": int(sub.size), "samples": sub.tolist(),
                     "settings": {**{k: d[k] for k in ("gamma", "lr", "max_iter", "k", "truncate")},
                                  "betas": list(d["betas"]), "eps": d["eps"]},
                     "seconds_per_sample": float(base_s.mean()),
                     "ndcg@10_mean": float(np.nanmean(base_nd)),
                     "exact_bound@10_mean_same_samples": float(np.nanmean(exact_sub.bound)),
                     "exact_seconds_per_sample_and_space_whole_process": per_sample_exact,
                     "speedup_per_sample": float(ratio)},
        "load_average_start": load_start, "load_average_end": load_average(),
    }
    b = report["baseline"]
    md = [f"# Exact oracle speed ({machine()})", "",
          f"`{report['command']}`", "",
          f"cache `{cache}`, split `{args.split}`: {n_split} samples; both spaces from the HDF5 cache to both "
          f"targets files in **{total:.1f} s** (warm-up included); peak RSS {peak:.2f} GB", "",
          f"shared stages: read {stage['read']:.1f} s, reduce {stage['reduce']:.1f} s; exact solve of both spaces "
          f"(`solve_spaces`, one gather) {t_both:.1f} s", "",
          "| space | gather | intervals | search | realise | evaluate | write | NDCG@10 realised | bound | certified | bounded | status |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for sp, r in rows.items():
        md.append(f"| {sp} | {r.get('gather', 0):.2f} | {r.get('intervals', 0):.2f} | {r.get('search', 0):.2f} | "
                  f"{r.get('realise', 0):.2f} | {r.get('evaluate', 0):.2f} | {r['write']:.2f} | {r['ndcg@10']:.4f} | "
                  f"{r['bound@10']:.4f} | {r['n_certified']} | {r['n_bounded']} | {r['status']} |")
    md += ["", "## Answer checks (not timed)", ""]
    for sp, c in checks.items():
        sc = c["subsample"]
        refs = ", ".join(f"{n} {name}" for name, n in sc["reference"].items())
        rv = c["realised_vs_bound"]
        md.append(f"- {sp}: {rv['n_certified']} of {rv['n_scored']} scored samples certified ({rv['n_bounded']} "
                  f"bounded), realised = bound on each certified one and never above a bound; "
                  f"`{paths[sp].name}`: {c['verify']['verdict']} ({c['verify']['seconds']:.1f} s); "
                  f"{sc['n_checked']} seeded samples: certified bound = exact reference over the intervals "
                  f"({refs}; max difference {sc['max_abs_reference_minus_bound']:.1e}), {sc['n_draws']} random "
                  f"weights per candidate scored from the features inside every interval (max excess "
                  f"{sc['max_interval_violation']:.1e}) and never above the bound (max sampled NDCG@10 minus "
                  f"bound {sc['max_sampled_ndcg_minus_bound']:+.4f}); skipped {sc['skipped_degenerate']} degenerate, "
                  f"{sc['skipped_tied_ends']} with tied ends")
    md += ["", f"`{report['verify_single']['command']}` (the same check as the CLI, timed as the library call): "
               f"`{v['verdict']}` ({v['seconds']:.1f} s)", "",
           "## Plain baseline (same run)", "",
           f"The paper's method written plainly: per sample, `torch.optim.Adam` on W [C, K] over the D = "
           f"{dim}-dimensional features, LambdaNDCG@{d['k']} with the surrogate's "
           f"defaults (gamma {d['gamma']:g}, lr {d['lr']:g}, {d['max_iter']} steps, betas {tuple(d['betas'])}, "
           f"eps {d['eps']:g}, truncation {d['truncate']}), capped-simplex projection, best iterate kept; "
           f"{b['n']} seeded scored samples.", "",
           f"{b['seconds_per_sample']:.3f} s/sample, NDCG@10 {b['ndcg@10_mean']:.4f} vs exact "
           f"{b['exact_bound@10_mean_same_samples']:.4f} on the same samples; exact whole process "
           f"{b['exact_seconds_per_sample_and_space_whole_process'] * 1e3:.2f} ms per sample and space: "
           f"**{b['speedup_per_sample']:.0f}x** faster", "",
           f"load average (1, 5, 15 min) at the start {load_start}, at the end {report['load_average_end']}: this "
           f"machine's 2 cores are shared with other work, so times are noisier (2-3x) than on an idle machine."]
    write_results("oracle_speed", report, md)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
