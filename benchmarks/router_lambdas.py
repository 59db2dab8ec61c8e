"""The loss weights of Eq. 16 chosen on validation: a short sequential search (issue 10).

The paper gives no lambda values. This benchmark searches them on the val
split with a small, fixed budget (the first ``--n-train`` train samples of
the targets file, ``--epochs`` epochs, early stopping and ``tau_rho`` on the
first ``--n-val`` val samples; the test split is never read):

* **stage A** (seed 0): the current default, then one lambda at a time moved
  away from it: soft 0 (the soft-rank branch off); distill 0 and 1 (off,
  x10: how much the student should imitate the teacher's expert choice);
  rho 5 (x5); prior 0.5 (x10). ``center`` stays 0.01 (a small regulariser
  of the logit offsets): the budget of the shared machine (about a quarter
  of one core for most of the run) allowed six settings. ``hard`` stays 1: it sets the scale of the
  loss, to which AdamW is invariant up to its epsilon and weight decay.
* **stage B**: every stage-A move that beat the default, combined into one
  setting (seed 0); then the best setting of A and B and the default again
  at seeds 1 and 2.

A setting replaces the default only when its 3-seed mean val NDCG@10 beats
the default's by more than the larger of the two seed-to-seed standard
deviations (so a difference is claimed only where it exceeds the spread).
Checked inside: each trained router, re-scored on val by ``evaluate``'s hard
actions, reproduces the val NDCG@10 recorded at its ``tau_rho`` exactly.

    python -m benchmarks.router_lambdas --cache medium-seed0.h5 \
        --targets targets-single-exact-train.h5 [--n-train 2000] [--n-val 500] [--epochs 1] \
        [--jobs 2] [--runs-dir runs]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from benchmarks._common import load_average, machine
from benchmarks._students import run_many, seed_spread, stats_path_of

RESULTS = pathlib.Path(__file__).parent / "results"
LAMBDA_KEYS = ("hard", "soft", "distill", "rho", "prior", "center")

STAGE_A = (
    ("default", {}),
    ("soft 0", {"soft": 0.0}),
    ("distill 0", {"distill": 0.0}),
    ("distill 1", {"distill": 1.0}),
    ("rho 5", {"rho": 5.0}),
    ("prior 0.5", {"prior": 0.5}),
)


def _combine(stage_a, base_val):
    """One setting holding every stage-A move that beat the default (the better move per lambda)."""
    best_per_key = {}
    for name, over, rec in stage_a:
        if not over or rec["val_ndcg@10"] <= base_val:
            continue
        (key, value), = over.items()
        if key not in best_per_key or rec["val_ndcg@10"] > best_per_key[key][1]:
            best_per_key[key] = (value, rec["val_ndcg@10"])
    return {k: v for k, (v, _) in best_per_key.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", help="the v1 cache (features); required unless --render")
    ap.add_argument("--stats", help="its statistics file (default: CACHE with .stats.h5)")
    ap.add_argument("--targets", help="train-split targets (the default teacher: exact single); required unless --render")
    ap.add_argument("--n-train", type=int, default=2000)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--n-val", type=int, default=500, help="first val samples used (early stopping, tau_rho)")
    ap.add_argument("--runs-dir", help="store of trained routers to reuse (benchmarks/_students.py); none: train all")
    ap.add_argument("--jobs", type=int, default=2, help="runs side by side (one torch thread each)")
    ap.add_argument("--out", default=str(RESULTS / "router_lambdas"))
    ap.add_argument("--render", metavar="JSON", help="only re-write the Markdown of an earlier results JSON")
    args = ap.parse_args(argv)
    if args.render:
        out = json.loads(pathlib.Path(args.render).read_text())
        pathlib.Path(args.render).with_suffix(".md").write_text(markdown(out))
        return 0
    if not args.cache or not args.targets:
        ap.error("--cache and --targets are required")
    from qmsr_oracle import load_stats
    from qmsr_oracle.oracle import solve_space
    from qmsr_oracle.router import LossWeights
    from qmsr_oracle.spaces import parse_space

    stats_path = stats_path_of(args.cache, args.stats)
    st = load_stats(stats_path)
    from benchmarks._students import with_val_subset
    st = with_val_subset(st, args.n_val)
    raw_val = solve_space(st, parse_space("raw", st.experts), split="val").summary.metrics["ndcg@10"]
    default = {k: getattr(LossWeights(), k) for k in LAMBDA_KEYS}
    common = dict(cache=args.cache, stats=str(stats_path), targets=args.targets, n_train=args.n_train,
                  epochs=args.epochs, splits=("val",), n_val=args.n_val, runs_dir=args.runs_dir)
    load0, t0 = load_average(), time.perf_counter()
    recs = run_many([dict(common, seed=0, lambdas=over, tag=name) for name, over in STAGE_A], jobs=args.jobs)
    stage_a = [(name, over, rec) for (name, over), rec in zip(STAGE_A, recs)]
    base_val = stage_a[0][2]["val_ndcg@10"]
    combo = _combine(stage_a, base_val)
    stage_b = []
    if len(combo) > 1:
        rec, = run_many([dict(common, seed=0, lambdas=combo, tag="combined")], jobs=1)
        stage_b.append(("combined", combo, rec))
    cands = stage_a + stage_b
    best_name, best_over, best_rec = max(cands, key=lambda c: (c[2]["val_ndcg@10"], c[0] == "default"))
    confirm = [("default", {})] + ([(best_name, best_over)] if best_over else [])
    more = run_many([dict(common, seed=s, lambdas=over, tag=name) for name, over in confirm for s in (1, 2)],
                    jobs=args.jobs)
    seconds = time.perf_counter() - t0
    for rec in recs + [r for *_, r in stage_b] + more:
        if rec["val"]["ndcg@10"] != rec["val_ndcg@10"]:
            raise SystemExit(f"{rec['tag']} seed {rec['seed']}: re-scored val NDCG@10 {rec['val']['ndcg@10']!r} "
                             f"differs from the recorded {rec['val_ndcg@10']!r}")
    per_seed = {name: [r for r in recs + [r for *_, r in stage_b] + more if r["tag"] == name]
                for name, _ in confirm}
    spread = {name: seed_spread([r["val_ndcg@10"] for r in sorted(v, key=lambda r: r["seed"])])
              for name, v in per_seed.items()}
    adopt = False
    if best_over:
        d, b = spread["default"], spread[best_name]
        adopt = b["mean"] - d["mean"] > max(d["sd"], b["sd"])
    chosen = dict(default, **best_over) if adopt else default
    out = {"machine": machine(), "load_average_start": load0, "load_average_end": load_average(),
           "command": "python -m benchmarks.router_lambdas " + " ".join(sys.argv[1:] if argv is None else argv),
           "budget": {"n_train": args.n_train, "epochs": args.epochs, "n_val": int(st.select("val").size),
                      "jobs": args.jobs, "threads_per_run": 1, "seconds_wall": seconds,
                      "run_seconds": sum(r["seconds_eval"] + (0 if r["reused"] else r["seconds_train"])
                                         for r in recs + [r for *_, r in stage_b] + more)},
           "targets": args.targets, "raw_val_ndcg@10": raw_val, "default": default,
           "stage_a": [{"name": n, "override": o, **r} for n, o, r in stage_a],
           "stage_b": [{"name": n, "override": o, **r} for n, o, r in stage_b],
           "confirm": [{"name": r["tag"], "override": dict(confirm)[r["tag"]], **r} for r in more],
           "seed_spread": spread, "best": best_name, "adopted": adopt, "chosen": chosen}
    stem = pathlib.Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(str(stem) + ".json").write_text(json.dumps(out, indent=2, default=float) + "\n")
    md = markdown(out)
    pathlib.Path(str(stem) + ".md").write_text(md)
    print(md)
    return 0


def markdown(out) -> str:
    """The results Markdown, from the results JSON alone (``--render``)."""
    b, raw_val, default = out["budget"], out["raw_val_ndcg@10"], out["default"]
    fmt = lambda lam: "(" + ", ".join(f"{lam[k]:g}" for k in LAMBDA_KEYS) + ")"  # noqa: E731
    over = {e["name"]: e["override"] for e in out["stage_a"] + out["stage_b"]}
    row = lambda r: (f"| {r['name']} | {fmt(dict(default, **r.get('override', over[r['name']])))} | {r['seed']} | {r['val_ndcg@10']:.4f} | "  # noqa: E731
                     f"{r['val_ndcg@10_tau0']:.4f} | {r['tau_rho']:g} | {r['val_ndcg@10'] - raw_val:+.4f} | "
                     f"{r['val']['raw_share']:.2f} | {r['val']['top_expert_share']:.2f} |")
    entries = out["stage_a"] + out["stage_b"] + out["confirm"]
    rows = "\n".join(row(r) for r in entries)
    sp = "\n".join(f"| {n} | {s['mean']:.4f} | {s['sd']:.4f} | {s['range']:.4f} | "
                   + ", ".join(f"{v:.4f}" for v in s["values"]) + " |" for n, s in out["seed_spread"].items())
    run_s = b.get("run_seconds", b.get("core_seconds"))
    return f"""# Loss weights (Eq. 16) on validation

Machine: {out['machine']}; one torch thread per run, {b['jobs']} run(s) side by side; load average
{out['load_average_start']} at the start, {out['load_average_end']} at the end. {b['seconds_wall'] / 60:.1f} min wall;
{run_s / 60:.1f} min of run time summed over the runs trained or scored here (wall clock, one thread each, on
the shared machine: not CPU time).

Command: `{out['command']}`

Budget per run: the first {b['n_train']} train samples of `{out['targets']}`, {b['epochs']} epoch(s)
(the best epoch by val NDCG@10 kept), `tau_rho` from the val grid; val = the first {b['n_val']} val
samples, Raw on them: NDCG@10 {raw_val:.4f}. The test split is never read. Runs whose router was reused
from an identical earlier training (the teacher study's; training is deterministic bit for bit):
{sum(r['reused'] for r in entries)} of {len(entries)}.
Lambdas are (hard, soft, distill, rho, prior, center). "val N@10" is at the chosen `tau_rho`,
"tau 0" at tau_rho = 0 (early stopping's number); "at Raw" the share of val candidates kept at Raw
(rho below tau_rho); "top expert" the share of the routed ones sent to the most used expert.

| setting | lambdas | seed | val N@10 | tau 0 | tau_rho | vs Raw | at Raw | top expert |
|---|---|---|---|---|---|---|---|---|
{rows}

Seed-to-seed spread (seeds 0, 1, 2; val NDCG@10 at tau_rho):

| setting | mean | sd | range | values |
|---|---|---|---|---|
{sp}

Best setting: **{out['best']}**; adopted as the new default: **{out['adopted']}** (rule: 3-seed mean above the
default's by more than the larger seed sd). Chosen lambdas: {fmt(out['chosen'])}.
"""


if __name__ == "__main__":
    raise SystemExit(main())
