"""Which teacher makes the better student? Paper Table 5, extended to the exact oracle (issue 11 §4).

Students are trained with the same code, seed and budget from four teachers
(train-split targets of ``qmsr-oracle solve --split train --out``):

* ``single / surrogate``: the paper's single-expert teacher;
* ``unrestricted / surrogate``: the paper's unrestricted soft teacher;
* ``single / exact`` and ``unrestricted / exact``: the certified oracle's
  realised weights (Raw kept where it already satisfies its constraints,
  scores at the widest common separation of the certified ranking).

Each with and without the soft-rank branch (Eq. 13; "Soft Rank: No" is the
hard branch alone, lambda_soft = 0, which ``train`` exposes as
``--no-soft-rank``), seeds 0, 1, 2. Budget per student: the first
``--n-train`` samples of each targets file (the same samples for every
teacher), ``--epochs`` epochs, early stopping and ``tau_rho`` on the first
``--n-val`` val samples, then the whole test split scored once with the hard actions of
``evaluate``. Raw and the best fixed expert on test are computed in the same
run. A difference between two rows is claimed only where the gap of their
3-seed means exceeds the larger of their seed-to-seed standard deviations.

Checked inside: every teacher covers the same samples with the same pair
counts (so the students see the same data), each student's recorded val
NDCG@10 is reproduced by re-scoring it, and the teachers' own train NDCG@10
is re-computed from their stored scores.

    python -m benchmarks.teachers --cache medium-seed0.h5 --targets-dir teachers \
        [--n-train 2000] [--n-val 500] [--epochs 1] [--jobs 2] [--runs-dir runs]

``--targets-dir`` holds ``targets-{single,unrestricted}-{surrogate,exact}-train.h5`` (``solve --split
train --out``); with ``--solve-missing`` a missing one is solved on the first ``--n-train`` train samples
only and kept as ``targets-SPACE-SOLVER-train-first{N}.h5`` (what a student of that budget reads).
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import sys
import time

import numpy as np

from benchmarks._common import load_average, machine
from benchmarks._students import run_many, seed_spread, stats_path_of, subset_targets

RESULTS = pathlib.Path(__file__).parent / "results"
TEACHERS = (("single", "surrogate"), ("unrestricted", "surrogate"), ("single", "exact"), ("unrestricted", "exact"))
PAPER = {("single", "surrogate", False): 0.57253, ("unrestricted", "surrogate", False): 0.57336,
         ("unrestricted", "surrogate", True): 0.57857}   # paper Table 5 (test NDCG@10, one run each)


def teacher_profile(stats, tg) -> dict:
    """What a teacher asks of the student: its train NDCG@10 and the shape of rho* and q*."""
    from qmsr_oracle import metrics

    rows, off = stats.pairs_of(np.asarray(tg.index, dtype=np.int64))
    iou = stats.iou[rows]
    nd = metrics.evaluate(np.asarray(tg.score, dtype=np.float64), iou, off).metrics["ndcg@10"]
    rho = np.asarray(tg.rho, dtype=np.float64)
    q = np.asarray(tg.q, dtype=np.float64)
    on = rho > 0
    qa = q[on]
    ent = -(np.where(qa > 0, qa * np.log(np.where(qa > 0, qa, 1.0)), 0.0)).sum(axis=1)
    top = qa.argmax(axis=1) if qa.size else np.zeros(0, dtype=np.int64)
    use = np.bincount(top, minlength=stats.K) / max(1, top.size)
    rel = iou > 0
    return {"train_ndcg@10": nd, "stored_ndcg@10_mean": float(np.nanmean(tg.ndcg)),
            "active_share": float(on.mean()), "rho_mean_active": float(rho[on].mean()) if on.any() else 0.0,
            "rho_at_1_share": float((rho >= 1 - 1e-9).mean()),
            "active_share_relevant": float(on[rel].mean()) if rel.any() else float("nan"),
            "active_share_irrelevant": float(on[~rel].mean()) if (~rel).any() else float("nan"),
            "q_entropy_mean_active": float(ent.mean()) if ent.size else 0.0,
            "q_one_hot_share_active": float((qa.max(axis=1) >= 1 - 1e-6).mean()) if qa.size else 0.0,
            "top_expert_use": {e: float(u) for e, u in zip(stats.experts, use)}}


def targets_path(stats, tdir, space, solver, n_train, *, solve=False, surrogate="paper"):
    """The teacher's targets: ``targets-SPACE-SOLVER-train.h5`` (the whole train split), else
    ``targets-SPACE-SOLVER-train-first{n_train}.h5`` (the first ``n_train`` train samples, seed 0),
    solved and written when ``solve`` and absent; None when neither exists and ``solve`` is off.

    A surrogate teacher solved here uses the options preset `surrogate` (``SURROGATE_PRESETS``;
    ``paper``, the paper's plain method, by default: Table 5 compares with the paper); a preset other
    than ``paper`` is named in the file (``targets-SPACE-surrogate-PRESET-train...``)."""
    from qmsr_oracle.oracle import solve_space
    from qmsr_oracle.spaces import parse_space
    from qmsr_oracle.targets import targets_of_run, write_targets
    from solvers.surrogate import surrogate_preset

    tag = solver if solver != "surrogate" or surrogate == "paper" else f"{solver}-{surrogate}"
    full = tdir / f"targets-{space}-{tag}-train.h5"
    if full.is_file():
        return full
    part = tdir / f"targets-{space}-{tag}-train-first{n_train}.h5"
    if part.is_file() or not solve:
        return part if part.is_file() else None
    rows = stats.select("train")[:n_train]
    options = surrogate_preset(surrogate).as_dict() if solver == "surrogate" else {}
    run = solve_space(stats, parse_space(space, stats.experts), solver=solver, split="train", samples=rows,
                      rng=0, **options)
    write_targets(targets_of_run(run, cache_path=stats.cache_path), part)
    return part


def compare(summary, a, b, metric="test_ndcg@10") -> dict:
    """Gap of the seed means of rows ``a`` and ``b``; claimed only where it exceeds the larger seed sd."""
    x, y = summary[a][metric], summary[b][metric]
    d = x["mean"] - y["mean"]
    spread = max(x["sd"], y["sd"])
    return {"a": a, "b": b, "diff": d, "spread": spread, "claimed": bool(abs(d) > spread)}


def _key(rec):
    return f"{rec['space']}/{rec['solver']}/{'soft' if rec['soft_rank'] else 'hard'}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", help="the v1 cache (features); required unless --render")
    ap.add_argument("--stats", help="its statistics file (default: CACHE with .stats.h5)")
    ap.add_argument("--targets-dir", help="folder of targets-{space}-{solver}-train.h5; required unless --render")
    ap.add_argument("--n-train", type=int, default=2000)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--n-val", type=int, default=500, help="first val samples used (early stopping, tau_rho)")
    ap.add_argument("--runs-dir", help="store of trained routers to reuse (benchmarks/_students.py); none: train all")
    ap.add_argument("--jobs", type=int, default=2, help="students side by side (one torch thread each)")
    ap.add_argument("--solve-missing", action="store_true",
                    help="solve a missing teacher on the first --n-train train samples only (seed 0)")
    ap.add_argument("--surrogate", default="paper", choices=("paper", "default"),
                    help="options preset of the surrogate teachers solved by --solve-missing (default: %(default)s, "
                         "the paper's method)")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (at least 2, for the spread)")
    ap.add_argument("--out", default=str(RESULTS / "teachers"))
    ap.add_argument("--render", metavar="JSON", help="only re-write the Markdown of an earlier results JSON")
    args = ap.parse_args(argv)
    if args.render:
        out = json.loads(pathlib.Path(args.render).read_text())
        pathlib.Path(args.render).with_suffix(".md").write_text(markdown(out))
        return 0
    if not args.cache or not args.targets_dir:
        ap.error("--cache and --targets-dir are required")
    try:
        seeds = tuple(int(x) for x in args.seeds.split(","))
    except ValueError:
        seeds = ()
    if len(seeds) < 2 or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        print(f"benchmarks.teachers: `--seeds` must be at least 2 distinct integers >= 0; found `{args.seeds}`",
              file=sys.stderr)
        return 2
    from qmsr_oracle import load_stats, read_targets
    from qmsr_oracle.oracle import solve_space
    from qmsr_oracle.router import LossWeights
    from qmsr_oracle.spaces import parse_space

    stats_path = stats_path_of(args.cache, args.stats)
    from benchmarks._students import with_val_subset
    st = with_val_subset(load_stats(stats_path), args.n_val)
    tdir = pathlib.Path(args.targets_dir)
    if not tdir.is_dir():
        print(f"benchmarks.teachers: `--targets-dir` {tdir} is not a folder", file=sys.stderr)
        return 2
    paths = {t: targets_path(st, tdir, *t, args.n_train, solve=args.solve_missing, surrogate=args.surrogate)
             for t in TEACHERS}
    missing = [str(tdir / f"targets-{t[0]}-{t[1]}-train.h5") for t, p in paths.items() if p is None]
    if missing:
        print(f"benchmarks.teachers: `--targets-dir` lacks {', '.join(missing)} (or pass --solve-missing)",
              file=sys.stderr)
        return 2
    subs = {t: subset_targets(read_targets(p), args.n_train) for t, p in paths.items()}
    ref = subs[TEACHERS[0]]
    for t, tg in subs.items():
        if (tg.space, tg.solver) != t:
            raise SystemExit(f"{paths[t]}: holds space {tg.space} / solver {tg.solver}, not {t[0]} / {t[1]}")
        if not (np.array_equal(tg.index, ref.index) and np.array_equal(tg.offsets, ref.offsets)):
            raise SystemExit(f"{paths[t]}: its first {args.n_train} samples differ from {paths[TEACHERS[0]]}'s")
    profiles = {f"{t[0]}/{t[1]}": teacher_profile(st, tg) for t, tg in subs.items()}
    for name, prof in profiles.items():
        if abs(prof["train_ndcg@10"] - prof["stored_ndcg@10_mean"]) > 1e-9:
            raise SystemExit(f"teacher {name}: re-scored train NDCG@10 {prof['train_ndcg@10']} differs from the "
                             f"stored {prof['stored_ndcg@10_mean']}")
    base = {}
    for split in ("val", "test"):
        runs = {n: solve_space(st, parse_space(n, st.experts), split=split).summary.metrics
                for n in ["raw"] + [f"fixed:{e}" for e in st.experts]}
        best = max((n for n in runs if n != "raw"), key=lambda n: (runs[n]["ndcg@10"], n))
        base[split] = {"n": int(st.select(split).size), "raw": runs["raw"]["ndcg@10"], "best_fixed": runs[best]["ndcg@10"],
                       "best_fixed_name": best.removeprefix("fixed:")}
    default = {k: getattr(LossWeights(), k) for k in ("hard", "soft", "distill", "rho", "prior", "center")}
    tasks = []
    for (space, solver), soft, seed in itertools.product(TEACHERS, (True, False), seeds):
        lam = {} if soft else {"soft": 0.0}
        tasks.append(dict(cache=args.cache, stats=str(stats_path), targets=str(paths[(space, solver)]),
                          n_train=args.n_train, epochs=args.epochs, seed=seed, lambdas=lam,
                          splits=("val", "test"), n_val=args.n_val, runs_dir=args.runs_dir, tag=f"{space}/{solver}/{'soft' if soft else 'hard'}"))
    load0, t0 = load_average(), time.perf_counter()
    recs = run_many(tasks, jobs=args.jobs)
    seconds = time.perf_counter() - t0
    for rec, task in zip(recs, tasks):
        rec["soft_rank"] = not task["lambdas"]
        if rec["val"]["ndcg@10"] != rec["val_ndcg@10"]:
            raise SystemExit(f"{rec['tag']} seed {rec['seed']}: re-scored val NDCG@10 differs from the recorded one")
        if rec["fingerprint"] != recs[0]["fingerprint"]:
            raise SystemExit(f"{rec['tag']}: trained on other data than {recs[0]['tag']}")
    groups = {}
    for rec in recs:
        groups.setdefault(_key(rec), []).append(rec)
    summary = {}
    for key, rs in groups.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        summary[key] = {"test_ndcg@10": seed_spread([r["test"]["ndcg@10"] for r in rs]),
                        "test_ndcg@10_tau0": seed_spread([r["test"]["ndcg@10_tau0"] for r in rs]),
                        "val_ndcg@10": seed_spread([r["val_ndcg@10"] for r in rs]),
                        "test_raw_share": seed_spread([r["test"]["raw_share"] for r in rs]),
                        "test_top_expert_share": seed_spread([r["test"]["top_expert_share"] for r in rs])}

    pairs = [("unrestricted/surrogate/hard", "single/surrogate/hard"),      # the paper's teacher row
             ("unrestricted/surrogate/soft", "unrestricted/surrogate/hard"),  # the paper's soft-rank row
             ("single/exact/soft", "single/surrogate/soft"), ("single/exact/hard", "single/surrogate/hard"),
             ("unrestricted/exact/soft", "unrestricted/surrogate/soft"),
             ("unrestricted/exact/hard", "unrestricted/surrogate/hard"),
             ("unrestricted/exact/soft", "single/exact/soft"), ("single/exact/soft", "single/exact/hard"),
             ("unrestricted/exact/soft", "unrestricted/exact/hard"), ("single/surrogate/soft", "single/surrogate/hard")]
    comparisons = [compare(summary, a, b) for a, b in pairs]
    vs_raw = {k: {"diff": s["test_ndcg@10"]["mean"] - base["test"]["raw"], "sd": s["test_ndcg@10"]["sd"],
                  "claimed": abs(s["test_ndcg@10"]["mean"] - base["test"]["raw"]) > s["test_ndcg@10"]["sd"]}
              for k, s in summary.items()}
    out = {"machine": machine(), "load_average_start": load0, "load_average_end": load_average(),
           "command": "python -m benchmarks.teachers " + " ".join(sys.argv[1:] if argv is None else argv),
           "budget": {"n_train": args.n_train, "epochs": args.epochs, "seeds": list(seeds),
                      "jobs": args.jobs, "threads_per_run": 1, "seconds_wall": seconds,
                      "run_seconds": sum(r["seconds_eval"] + (0 if r["reused"] else r["seconds_train"]) for r in recs),
                      "n_val": int(st.select("val").size), "reused": sum(r["reused"] for r in recs)},
           "lambdas_soft_rank": default, "lambdas_no_soft_rank": dict(default, soft=0.0),
           "baselines": base, "teachers": profiles, "paper_table5": {f"{s}/{v}/{'soft' if r else 'hard'}": x
                                                                    for (s, v, r), x in PAPER.items()},
           "summary": summary, "comparisons": comparisons, "vs_raw": vs_raw, "runs": recs}
    stem = pathlib.Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(str(stem) + ".json").write_text(json.dumps(out, indent=2, default=float) + "\n")
    pathlib.Path(str(stem) + ".md").write_text(markdown(out))
    print(markdown(out))
    return 0


def markdown(out) -> str:
    b, base = out["budget"], out["baselines"]
    label = {"single/surrogate": "Single-expert teacher (surrogate)",
             "unrestricted/surrogate": "Unrestricted soft teacher (surrogate, the paper's)",
             "single/exact": "Exact single-expert teacher", "unrestricted/exact": "Exact unrestricted teacher"}
    rows = []
    for t in TEACHERS:
        for soft in (False, True):
            key = f"{t[0]}/{t[1]}/{'soft' if soft else 'hard'}"
            s = out["summary"][key]
            te, va = s["test_ndcg@10"], s["val_ndcg@10"]
            paper = out["paper_table5"].get(key)
            rows.append(f"| {label[f'{t[0]}/{t[1]}']} | {'Yes' if soft else 'No'} | {te['mean']:.4f} | {te['sd']:.4f} | "
                        + ", ".join(f"{v:.4f}" for v in te["values"])
                        + f" | {te['mean'] - base['test']['raw']:+.4f} | {s['test_ndcg@10_tau0']['mean']:.4f} | {va['mean']:.4f} | "
                        f"{s['test_raw_share']['mean']:.2f} | {'' if paper is None else f'{paper:.5f}'} |")
    comp = "\n".join(f"| {c['a']} − {c['b']} | {c['diff']:+.4f} | {c['spread']:.4f} | "
                     f"{'yes' if c['claimed'] else 'no (within the spread)'} |" for c in out["comparisons"])
    prof = "\n".join(f"| {label[n]} | {p['train_ndcg@10']:.4f} | {p['active_share']:.3f} | "
                     f"{p['active_share_relevant']:.3f} / {p['active_share_irrelevant']:.3f} | {p['rho_mean_active']:.3f} | "
                     f"{p['rho_at_1_share']:.3f} | {p['q_entropy_mean_active']:.3f} | {p['q_one_hot_share_active']:.3f} | "
                     f"{max(p['top_expert_use'], key=p['top_expert_use'].get)} "
                     f"{max(p['top_expert_use'].values()):.2f} |" for n, p in out["teachers"].items())
    lam = out["lambdas_soft_rank"]
    return f"""# Which teacher? Paper Table 5 on `medium`, with the exact oracle's teachers

Machine: {out['machine']}; one torch thread per student, {b['jobs']} side by side; load average
{out['load_average_start']} at the start, {out['load_average_end']} at the end. {b['seconds_wall'] / 60:.1f} min wall,
{b.get('run_seconds', b.get('core_seconds')) / 60:.1f} min of student run time summed ({len(out['runs'])} students; wall clock, one thread each,
on the shared machine: not CPU time).

Command: `{out['command']}`

Budget per student (the same for all): the first {b['n_train']} train samples (identical for the four
teachers, checked), {b['epochs']} epoch(s), best epoch and `tau_rho` on the first {b['n_val']} val samples, seeds
{b['seeds']}; {b['reused']} of the students reused the router of an identical earlier training (the lambda search's).
Lambdas (hard, soft, distill, rho, prior, center) = ({', '.join(f'{lam[k]:g}' for k in lam)}); Soft Rank No:
soft = 0 (the hard branch alone). Test split (all {base['test']['n']} samples): Raw NDCG@10 {base['test']['raw']:.4f}, best fixed
({base['test']['best_fixed_name']}) {base['test']['best_fixed']:.4f}; val Raw {base['val']['raw']:.4f}.

## Table 5 (test NDCG@10 of the hard Top-1 student)

| Teacher | Soft Rank | mean | sd | per seed | vs Raw | tau 0 | val mean | at Raw | paper |
|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}

"tau 0": test NDCG@10 of the same students without the Raw fallback (tau_rho = 0), mean over seeds.
"at Raw": share of test candidates the student keeps at Raw (rho below its val `tau_rho`). "paper": the
paper's Table 5 (its own benchmark and budget, one run each; not comparable in level).

## Differences (claimed only where the gap of the means exceeds the larger seed sd)

| a − b | gap | spread | claimed |
|---|---|---|---|
{comp}

## The teachers (on the same {b['n_train']} train samples)

| Teacher | train N@10 | active (rho* > 0) | active rel. / irrel. | mean rho* (active) | rho* = 1 | q* entropy | q* one-hot | most chosen expert |
|---|---|---|---|---|---|---|---|---|
{prof}
"""


if __name__ == "__main__":
    raise SystemExit(main())
