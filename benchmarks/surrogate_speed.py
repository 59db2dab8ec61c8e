"""Speed of the surrogate oracle: seconds per sample and per sample-step, against the plain loop.

On a cache's statistics (``paper-test`` for the README): the batched
surrogate (``solve_space(..., solver="surrogate")``, defaults) for both
spaces on a seeded subsample of a split, timed against the paper's plain
method (the ``paper`` preset, the defaults before issue 20) on the same
samples in the same process (alternated, ``--repeats`` each, medians), its mean NDCG@10 checked against
the exact oracle's bound on the same samples (never above it), and the
paper's method written plainly (per sample, Adam with torch autograd on the
D-dimensional features, ``benchmarks/_common.plain_paper_baseline``) timed in
the same process on a few of those samples. Seeded, with a warm-up.

    python -m benchmarks.surrogate_speed --cache paper-test.h5 [--samples 512] [--baseline-samples 8]
        [--stress-cache stress.stats.h5 --stress-samples 150]

``--samples 0`` runs the whole split. ``--against REV`` (a git revision, e.g.
``main`` before a change) also runs REV's surrogate and this tree's on the
same samples, each space in fresh processes (``benchmarks/_surrogate_dump.py``
with that tree first on ``PYTHONPATH``; REV checked out by ``git archive``
into a temporary folder), alternating old and new, and compares their
weights, scores and NDCG@10 bit for bit: the run fails, naming the space,
the array and the first sample that differs, unless every byte is equal
(``--against-only`` skips the rest of the benchmark). Both trees run the
options of the preset ``--against-surrogate`` (``default``, or ``paper``
for a revision before the default change: its defaults were the paper preset), passed
explicitly. ``--cli-jobs 1,2`` also
times ``qmsr-oracle solve --solver surrogate --split SPLIT --jobs N`` of each
space as whole processes (as a user runs it; wall and CPU seconds of the
process tree) and checks that the job counts' targets files are equal
dataset by dataset (``benchmarks.parallel``'s check). Other work may share the machine: the
report records ``os.getloadavg()`` before and after, and times taken under a
load above the core count are slower than on an idle machine.
Writes ``benchmarks/results/surrogate_speed.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import pathlib
import shlex
import subprocess
import sys
import tarfile
import tempfile
import time

import numpy as np

from benchmarks._common import machine, peak_rss_gb
from benchmarks.oracle_speed import baseline_runs
from qmsr_oracle.stats import load_stats
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space
from solvers.surrogate import SURROGATE_PRESETS, TUNABLE, SurrogateOptions

RESULTS = pathlib.Path(__file__).parent / "results"
ROOT = pathlib.Path(__file__).resolve().parent.parent

#: Slack of the "never above the exact bound" check: NDCG values lie in [0, 1]
#: and two evaluations of one ranking agree to ~1e-15.
BOUND_SLACK = 1e-12


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True, help="a cache or its statistics file (X.stats.h5)")
    p.add_argument("--split", default="test")
    p.add_argument("--samples", type=int, default=512, help="seeded subsample of the split (0: all)")
    p.add_argument("--baseline-samples", type=int, default=8)
    p.add_argument("--baseline-steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=2,
                   help="timed runs of the defaults and of the paper preset, alternated (the median is reported)")
    p.add_argument("--stress-cache", default=None,
                   help="statistics of a `synth --preset stress` cache: default against vertex starts")
    p.add_argument("--stress-samples", type=int, default=150, help="seeded subsample of the stress test split")
    p.add_argument("--out", default=str(RESULTS / "surrogate_speed"), help="path stem of the .md/.json results")
    p.add_argument("--against", default=None, metavar="REV",
                   help="git revision whose surrogate must give the same bits (timed in the same run)")
    p.add_argument("--against-only", action="store_true", help="with --against: only the before/after comparison")
    p.add_argument("--against-surrogate", default="default", choices=tuple(SURROGATE_PRESETS),
                   help="with --against: the preset both trees run, its tunable options passed to each explicitly "
                        "(`paper` for a revision before the default change to 2 restarts of 40 steps, whose defaults it equals)")
    p.add_argument("--spaces", default="single,unrestricted", help="comma-separated spaces")
    p.add_argument("--cli-jobs", default=None, help="comma-separated --jobs values: time whole CLI solves of the split")
    p.add_argument("--cli-only", action="store_true", help="with --cli-jobs: only the CLI timings")
    args = p.parse_args(argv)
    args.command = "python -m benchmarks.surrogate_speed " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    if args.against_only and not args.against:
        p.error("--against-only needs --against REV")
    if args.cli_only and not args.cli_jobs:
        p.error("--cli-only needs --cli-jobs")
    rng = np.random.default_rng(args.seed)
    load_before = os.getloadavg()
    stats = load_stats(args.cache)
    features = stats.cache_path or pathlib.Path(args.cache)
    rows = stats.select(args.split)
    if args.samples and args.samples < rows.size:
        rows = np.sort(rng.choice(rows, size=args.samples, replace=False))
    opts = SurrogateOptions()
    names = [sp for sp in args.spaces.split(",") if sp]
    against = None
    if args.against:
        preset = SURROGATE_PRESETS[args.against_surrogate]
        options = {name: getattr(preset, name) for name in TUNABLE}
        against = {"rev": args.against, "commit": _commit(args.against), "surrogate": args.against_surrogate,
                   "options": options, "runs": []}
        against["runs"] += _against(against["commit"], args.cache, rows, names, args.seed, "benchmark samples",
                                    options)
        if args.stress_cache:
            srows = _stress_rows(args, np.random.default_rng(args.seed))
            against["runs"] += _against(against["commit"], args.stress_cache, srows, names, args.seed,
                                        "stress samples", options)
    cli = _cli_runs(args, names) if args.cli_jobs else None
    if args.cli_only or args.against_only:
        _write(args, {"machine": machine(), "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
                      "cache": str(args.cache), "split": args.split, "n_samples": int(rows.size), "seed": args.seed,
                      "against": against, "cli": cli},
               (_against_lines(against, load_before) if against else _header_lines(load_before))
               + (_cli_lines(cli) if cli else []))
        return
    for sp in names:  # warm-up: imports, allocator, first calls
        solve_space(stats, parse_space(sp, stats.experts), solver="surrogate", samples=rows[:32], max_iter=5)

    spaces = {}
    for sp in names:
        space = parse_space(sp, stats.experts)
        ex = solve_space(stats, space, samples=rows)
        # today's defaults and the paper's plain method (the defaults before issue 20), alternated
        paper = {k: v for k, v in SURROGATE_PRESETS["paper"].as_dict().items() if k != "track_loss"}
        t_new, t_paper = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            su_p = solve_space(stats, space, solver="surrogate", samples=rows, rng=args.seed, **paper)
            t_paper.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            su = solve_space(stats, space, solver="surrogate", samples=rows, rng=args.seed)
            t_new.append(time.perf_counter() - t0)
        secs, secs_paper = float(np.median(t_new)), float(np.median(t_paper))
        ok = np.isfinite(ex.bound)
        excess = float(np.max(su.ndcg[ok] - ex.bound[ok], initial=0.0))
        if excess > BOUND_SLACK:
            raise SystemExit(f"surrogate above the exact bound in `{sp}` by {excess:.3g}")
        steps = (opts.max_iter + 1) * (opts.restarts + 1)  # evaluations per sample (an upper bound: early stops)
        spaces[sp] = {"seconds": secs, "seconds_per_sample": secs / rows.size,
                      "seconds_per_sample_step": secs / (rows.size * steps),
                      "ndcg@10": su.summary.metrics["ndcg@10"], "exact_ndcg@10": ex.mean_bound,
                      "ratio_to_exact": su.summary.metrics["ndcg@10"] / ex.mean_bound,
                      "max_excess_over_bound": excess,
                      "paper_seconds": secs_paper, "time_ratio_to_paper": secs / secs_paper,
                      "paper_ndcg@10": su_p.summary.metrics["ndcg@10"],
                      "paper_ratio_to_exact": su_p.summary.metrics["ndcg@10"] / ex.mean_bound,
                      "seconds_all": t_new, "paper_seconds_all": t_paper}

    scored = [s for s in rows if stats.iou[stats.iou_offsets[s]:stats.iou_offsets[s + 1]].max() > 0]
    bsub = np.sort(rng.choice(scored, size=min(args.baseline_samples, len(scored)), replace=False))
    baseline_runs(features, bsub[:2], steps=5)  # warm-up
    b_nd, b_s = baseline_runs(features, bsub, steps=args.baseline_steps)
    ex_b = solve_space(stats, parse_space("unrestricted", stats.experts), samples=bsub)
    excess_b = float(np.max(b_nd - ex_b.bound, initial=0.0))
    if excess_b > BOUND_SLACK:
        raise SystemExit(f"plain baseline above the exact bound by {excess_b:.3g}")
    t0 = time.perf_counter()
    paper = {k: v for k, v in SURROGATE_PRESETS["paper"].as_dict().items() if k != "track_loss"}
    su_b = solve_space(stats, parse_space("unrestricted", stats.experts), solver="surrogate", samples=bsub,
                       rng=args.seed, **paper)  # the plain loop's settings
    t_b = time.perf_counter() - t0
    baseline = {"n": int(bsub.size), "steps": args.baseline_steps, "seconds_per_sample": float(b_s.mean()),
                "seconds_per_sample_step": float(b_s.mean() / args.baseline_steps),
                "ndcg@10": float(np.nanmean(b_nd)),
                "surrogate_seconds_per_sample_same_samples": t_b / bsub.size,
                "surrogate_ndcg@10_same_samples": float(np.nanmean(su_b.ndcg))}
    stress = _stress(args, rng) if args.stress_cache else None
    report = {"machine": machine(), "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
              "cache": str(args.cache), "split": args.split, "n_samples": int(rows.size), "seed": args.seed,
              "max_iter": opts.max_iter, "spaces": spaces, "baseline": baseline, "stress": stress,
              "against": against, "cli": cli, "peak_rss_gb": peak_rss_gb()}
    lines = [f"# Surrogate speed ({report['machine']})", "",
             f"cache `{args.cache}`, split `{args.split}`, {rows.size} seeded samples (seed {args.seed}); "
             f"load average before {load_before[0]:.1f} / after {report['loadavg_after'][0]:.1f} "
             f"on {os.cpu_count()} cores (other work shares this machine); peak RSS {report['peak_rss_gb']:.2f} GB", "",
             f"Defaults against the paper's plain method (`--surrogate paper`, the defaults before issue 20) on "
             f"the same samples, alternated, median of {args.repeats} runs each:", "",
             "| space | surrogate s | paper s | time ratio | ms/sample | µs/sample-step | NDCG@10 | paper NDCG@10 "
             "| exact | ratio | paper ratio |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for sp, r in spaces.items():
        lines.append(f"| {sp} | {r['seconds']:.1f} | {r['paper_seconds']:.1f} | {r['time_ratio_to_paper']:.2f} | "
                     f"{r['seconds_per_sample'] * 1e3:.1f} | "
                     f"{r['seconds_per_sample_step'] * 1e6:.0f} | {r['ndcg@10']:.4f} | {r['paper_ndcg@10']:.4f} | "
                     f"{r['exact_ndcg@10']:.4f} | {r['ratio_to_exact'] * 100:.1f}% | "
                     f"{r['paper_ratio_to_exact'] * 100:.1f}% |")
    b = baseline
    lines += ["", f"plain per-sample Adam loop ({b['n']} samples, {b['steps']} steps, autograd on D-dim features): "
              f"{b['seconds_per_sample']:.3f} s/sample, {b['seconds_per_sample_step'] * 1e6:.0f} µs/sample-step, "
              f"NDCG@10 {b['ndcg@10']:.4f}; batched surrogate (paper preset, the same settings) on the same samples "
              f"{b['surrogate_seconds_per_sample_same_samples'] * 1e3:.1f} ms/sample, NDCG@10 "
              f"{b['surrogate_ndcg@10_same_samples']:.4f} (tiny batches: little of the batching pays off)", ""]
    if stress:
        lines += [f"stress world (`{stress['cache']}`, {stress['n_samples']} seeded test samples; Raw NDCG@10 "
                  f"{stress['raw_ndcg@10']:.4f}): mean NDCG@10 and its ratio to the exact mean; no exact information "
                  "enters the surrogate", "",
                  "| space | setting | NDCG@10 | exact | ratio | s |", "|---|---|---|---|---|---|"]
        for r in stress["rows"]:
            lines.append(f"| {r['space']} | {r['setting']} | {r['ndcg@10']:.4f} | {r['exact_ndcg@10']:.4f} | "
                         f"{r['ratio_to_exact'] * 100:.1f}% | {r['seconds']:.1f} |")
        lines.append("")
    if against:
        lines += _against_lines(against, None)[2:]
    if cli:
        lines += _cli_lines(cli)
    _write(args, report, lines)


def _header_lines(load_before):
    return [f"# Surrogate speed, whole processes ({machine()})", "",
            f"load average before {load_before[0]:.1f} / after {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
            "(other work shares this machine)", ""]


def _cli_runs(args, names):
    """Whole-process surrogate solves of the split per space and ``--jobs`` value; job counts checked equal."""
    from benchmarks.parallel import run_cli, same_h5

    jobs = [int(j) for j in args.cli_jobs.split(",") if j]
    out = []
    with tempfile.TemporaryDirectory(prefix="surrogate-cli-") as tmp:
        tmp = pathlib.Path(tmp)
        for sp in names:
            files = {}
            for j in jobs:
                files[j] = tmp / f"{sp}-{j}.h5"
                cmd = ["solve", "--cache", args.cache, "--space", sp, "--solver", "surrogate", "--split", args.split,
                       "--seed", str(args.seed), "--out", files[j], "--jobs", j]
                wall, cpu = run_cli(*cmd)
                out.append({"space": sp, "jobs": j, "seconds": wall, "cpu_seconds": cpu,
                            "loadavg_after": os.getloadavg()[0],
                            "command": "qmsr-oracle " + " ".join(str(c) for c in cmd[:-4]) + f" --out OUT --jobs {j}"})
            for j in jobs[1:]:
                if not same_h5(files[jobs[0]], files[j]):
                    raise SystemExit(f"surrogate `{sp}`: --jobs {j} gave other numbers than --jobs {jobs[0]}")
            for r in out:
                if r["space"] == sp:
                    r["same_as_first_jobs"] = True
    return out


def _cli_lines(cli):
    lines = ["whole-process `qmsr-oracle solve --solver surrogate` of the split (wall and CPU seconds of the process "
             "tree, workers included); the targets files of the job counts are equal dataset by dataset", "",
             "| space | --jobs | wall s | CPU s | load after | same numbers |", "|---|---|---|---|---|---|"]
    for r in cli:
        lines.append(f"| {r['space']} | {r['jobs']} | {r['seconds']:.1f} | {r['cpu_seconds']:.1f} | "
                     f"{r['loadavg_after']:.1f} | {'yes' if r.get('same_as_first_jobs') else 'no'} |")
    lines += ["", f"command: `{cli[0]['command']}` (per space and job count)", ""]
    return lines


def _write(args, report, lines):
    report["command"] = args.command
    text = "\n".join(lines + [f"Command: `{args.command}`", ""])
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    out.with_suffix(".md").write_text(text)
    print(text)


def _commit(rev: str) -> str:
    proc = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"--against: `{rev}` is not a git revision of {ROOT}")
    return proc.stdout.strip()


def _dump(tree, stats_path, rows_file, space, seed, out, options=None) -> tuple[float, float]:
    """Wall and CPU seconds of a surrogate run of ``space`` (``options``) by the code in ``tree`` (a fresh process) into ``out``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "_surrogate_dump.py"),
                           "--stats", str(pathlib.Path(stats_path).resolve()),
                           "--rows", str(rows_file), "--space", space, "--seed", str(seed), "--out", str(out),
                           "--options", json.dumps(options or {})],
                          env=env, capture_output=True, text=True, cwd=str(tree))
    if proc.returncode != 0:
        raise SystemExit(f"surrogate run of `{space}` in {tree} failed ({proc.returncode}):\n{proc.stderr}")
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    for pkg in ("solvers", "qmsr_oracle"):
        if not pathlib.Path(info[pkg]).resolve().is_relative_to(pathlib.Path(tree).resolve()):
            raise SystemExit(f"the run meant for {tree} imported `{pkg}` from {info[pkg]}")
    if info.get("foreign_modules"):
        raise SystemExit(f"the run meant for {tree} loaded modules from elsewhere: {', '.join(info['foreign_modules'])}")
    return float(info["seconds"]), float(info["cpu_seconds"])


def _first_difference(old, new):
    """``None`` if every array is equal byte for byte, else ``(array, first sample)``."""
    off = old["pair_offsets"]
    for name in ("weights", "scores", "ndcg"):
        a, b = old[name], new[name]
        if a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes():
            continue
        if a.shape != b.shape or a.dtype != b.dtype:
            return name, 0
        diff = (a.view(np.uint8).reshape(a.shape[0], -1) != b.view(np.uint8).reshape(b.shape[0], -1)).any(axis=1)
        first = int(np.flatnonzero(diff)[0])
        return name, first if name == "ndcg" else int(np.searchsorted(off, first, side="right") - 1)
    return None


def _against(commit, stats_path, rows, names, seed, label, options=None):
    """Old (``commit``) against new (this tree) on ``rows`` of ``stats_path``, both with ``options`` (None: each tree's defaults): seconds and bitwise equality."""
    out = []
    with tempfile.TemporaryDirectory(prefix="surrogate-against-") as tmp:
        tmp = pathlib.Path(tmp)
        old_tree = tmp / "old"
        old_tree.mkdir()
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", commit], capture_output=True,
                             check=True).stdout
        with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
            tf.extractall(old_tree, filter="data")
        rows_file = tmp / "rows.npy"
        np.save(rows_file, np.asarray(rows, dtype=np.int64))
        for sp in names:
            t_old, c_old = _dump(old_tree, stats_path, rows_file, sp, seed, tmp / "old.npz", options)
            t_new, c_new = _dump(ROOT, stats_path, rows_file, sp, seed, tmp / "new.npz", options)
            with np.load(tmp / "old.npz") as o, np.load(tmp / "new.npz") as n:
                diff = _first_difference(dict(o), dict(n))
            if diff is not None:
                raise SystemExit(f"`{sp}` on the {label} ({stats_path}): `{diff[0]}` differs from {commit[:10]}'s "
                                 f"bits, first at sample {diff[1]} of the {len(rows)}")
            out.append({"samples": label, "stats": str(stats_path), "n_samples": int(len(rows)), "space": sp,
                        "seconds_before": t_old, "seconds_after": t_new, "speedup": t_old / t_new,
                        "cpu_seconds_before": c_old, "cpu_seconds_after": c_new, "cpu_speedup": c_old / c_new,
                        "same_bits": True, "loadavg_after": os.getloadavg()[0]})
    return out


def _against_lines(against, load_before):
    lines = []
    if load_before is not None:
        lines += [f"# Surrogate before/after ({machine()})", "",
                  f"load average before {load_before[0]:.1f} / after {os.getloadavg()[0]:.1f} on {os.cpu_count()} "
                  "cores (other work shares this machine)", ""]
    else:
        lines += ["", ""]
    lines += [f"before: `{against['rev']}` ({against['commit'][:10]}), after: this tree; each a fresh process "
              "(one torch thread, a warm-up first), same samples and seed, both with the "
              f"`{against.get('surrogate', 'default')}` preset's options ({_options_text(against.get('options'))}); "
              "weights, scores and NDCG@10 compared byte for byte", "",
              "| samples | space | n | before s | after s | speed-up | before CPU s | after CPU s | CPU speed-up "
              "| same bits | load after |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in against["runs"]:
        lines.append(f"| {r['samples']} | {r['space']} | {r['n_samples']} | {r['seconds_before']:.1f} | "
                     f"{r['seconds_after']:.1f} | {r['speedup']:.2f}x | {r['cpu_seconds_before']:.1f} | "
                     f"{r['cpu_seconds_after']:.1f} | {r['cpu_speedup']:.2f}x | {'yes' if r['same_bits'] else 'no'} | "
                     f"{r['loadavg_after']:.1f} |")
    lines.append("")
    return lines


def _options_text(options) -> str:
    return "each tree's defaults" if not options else ", ".join(f"{k} {v}" for k, v in options.items())


#: Surrogate settings compared on the stress world (keyword options of ``solve_space``).
STRESS_SETTINGS = (("default", {}),
                   ("default + anneal gamma 50 -> 2000", {"gamma": 50.0, "gamma_final": 2000.0}),
                   ("default + vertex starts", {"vertex_starts": True}))


def _stress_rows(args, rng):
    rows = load_stats(args.stress_cache).select("test")
    if args.stress_samples and args.stress_samples < rows.size:
        rows = np.sort(rng.choice(rows, size=args.stress_samples, replace=False))
    return rows


def _stress(args, rng):
    stats = load_stats(args.stress_cache)
    rows = _stress_rows(args, rng)
    raw = solve_space(stats, parse_space("raw", stats.experts), samples=rows)
    out = []
    for sp in ("single", "unrestricted"):
        space = parse_space(sp, stats.experts)
        ex = solve_space(stats, space, samples=rows)
        ok = np.isfinite(ex.bound)
        for name, opts in STRESS_SETTINGS:
            t0 = time.perf_counter()
            su = solve_space(stats, space, solver="surrogate", samples=rows, rng=args.seed, **opts)
            secs = time.perf_counter() - t0
            excess = float(np.max(su.ndcg[ok] - ex.bound[ok], initial=0.0))
            if excess > BOUND_SLACK:
                raise SystemExit(f"surrogate ({name}) above the exact bound in `{sp}` by {excess:.3g}")
            out.append({"space": sp, "setting": name, "seconds": secs, "ndcg@10": float(np.mean(su.ndcg[ok])),
                        "exact_ndcg@10": float(np.mean(ex.bound[ok])),
                        "ratio_to_exact": float(np.mean(su.ndcg[ok]) / np.mean(ex.bound[ok]))})
    return {"cache": str(args.stress_cache), "n_samples": int(rows.size),
            "raw_ndcg@10": raw.summary.metrics["ndcg@10"], "rows": out}


if __name__ == "__main__":
    main()
