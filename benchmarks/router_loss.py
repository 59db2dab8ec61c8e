"""The rank loss's form on two kinds of world (issue 19 §2): ``paper`` against ``raw-normalised``.

Worlds (generated here, seeded; small stand-ins, sized for a 2-core machine):

* ``medium-standin``: the calibrated latent model of ``medium`` (sources in equal shares), D = 128,
  --n-train / --n-val / --n-test samples (test: COU, UIIS10K, USIS10K);
* ``misrank-standin``: the ``misrank`` preset's model (:data:`qmsr_oracle.synth.MISRANK_MODEL`:
  Raw misranks most weighted pairs), the same sizes.

For each world, exact single-expert targets of the train split; for each loss form and seed the
default training at gamma :data:`STUDY_GAMMA` or the form's ``:gG`` (``TrainConfig(loss=..., gamma=..., seed=...)``,
one thread), then ``evaluate`` on val and
test: NDCG@10 of the router and of Raw, the paired difference router - Raw on test with its SE,
the oracle gain share, the chosen ``tau_rho``. The default form is the one with the higher mean
val NDCG@10 over seeds and worlds (val only: test never picks).

    python -m benchmarks.router_loss --out benchmarks/results/router_loss.json --md benchmarks/results/router_loss.md \
        --seeds 2 --n-train 160 --n-val 60 --n-test 120
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time


#: The gamma of a form given without ``:gG`` (``paper``, ``raw-normalised``): 100, the training's
#: default when the study ran, so that its committed command reproduces its committed rows.
STUDY_GAMMA = 100.0

def _world(name, n_train, n_val, n_test, dim):
    from qmsr_oracle import synth
    from qmsr_oracle.synth.presets import MISRANK_MODEL, cells as preset_cells
    split = lambda n: {"COU": (n // 4, 0), "TrashCan": (n // 4, 0), "UIIS10K": (n // 4, 0), "USIS10K": (n - 3 * (n // 4), 0)}
    cells = preset_cells({"train": split(n_train), "val": split(n_val),
                    "test": {"COU": (n_test // 3, 0), "UIIS10K": (n_test // 3, 0), "USIS10K": (n_test - 2 * (n_test // 3), 0)}})
    model = MISRANK_MODEL if name.startswith("misrank") else ()
    return synth.Preset(name, dim, "float32", cells, f"issue 19 loss study: {name}", model=model)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--md", default=None)
    ap.add_argument("--work", default="/tmp/router_loss")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--n-train", type=int, default=400)
    ap.add_argument("--n-val", type=int, default=120)
    ap.add_argument("--n-test", type=int, default=180)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--worlds", default="medium-standin,misrank-standin")
    ap.add_argument("--losses", default="paper,raw-normalised",
                    help="comma-separated forms; FORM:gG trains FORM at gamma G; a FORM alone trains at "
                         f"the study's baseline gamma {STUDY_GAMMA:g} (the training's default before the study chose 10)")
    ap.add_argument("--merge", default=None, help="a JSON of an earlier run whose runs are kept (other forms)")
    args = ap.parse_args(argv)
    import torch
    from qmsr_oracle import synth
    from qmsr_oracle.oracle import distillation_targets
    from qmsr_oracle.router import TrainConfig, evaluate_router, train_router
    from qmsr_oracle.targets import write_targets
    torch.set_num_threads(1)
    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    runs = []
    for wname in args.worlds.split(","):
        preset = _world(wname, args.n_train, args.n_val, args.n_test, args.dim)
        for old in (work / f"{wname}.h5", work / f"{wname}-t.h5"):
            old.unlink(missing_ok=True)
        cache = synth.generate(preset, seed=0, out=work / f"{wname}.h5")
        tg = write_targets(distillation_targets(cache, space="single", split="train"), work / f"{wname}-t.h5")
        for loss in args.losses.split(","):
            for seed in range(args.seeds):
                t0 = time.perf_counter()
                form, _, g = loss.partition(":g")         # "paper:g10": the paper's form at gamma 10
                kw = {"gamma": float(g) if g else STUDY_GAMMA}
                res = train_router(cache, tg, config=TrainConfig(loss=form, seed=seed, **kw), log=None)
                secs = time.perf_counter() - t0
                val = evaluate_router(cache, res.router, split="val")
                test = evaluate_router(cache, res.router, split="test")
                rec = {"world": wname, "loss": loss, "gamma": kw["gamma"], "seed": seed, "train_seconds": secs,
                       "tau_rho": res.meta["tau_rho"], "raw_fallback": res.meta["raw_fallback"],
                       "val_router": val.rows["router"]["ndcg@10"], "val_raw": val.rows["raw"]["ndcg@10"],
                       "test_router": test.rows["router"]["ndcg@10"], "test_raw": test.rows["raw"]["ndcg@10"],
                       "test_uniform": test.rows["uniform"]["ndcg@10"], "test_oracle": test.rows["oracle"]["ndcg@10"],
                       "test_minus_raw": test.paired["router-raw"], "test_minus_uniform": test.paired["router-uniform"],
                       "test_gain_share": test.oracle_gain_share, "raw_share": test.raw_share,
                       "epochs_run": res.meta["epochs_run"]}
                runs.append(rec)
                print(json.dumps(rec), file=sys.stderr, flush=True)
    if args.merge:
        runs = json.loads(pathlib.Path(args.merge).read_text())["runs"] + runs
    summary = {}
    for loss in sorted({r["loss"] for r in runs}, key=lambda k: (k != "paper", k)):
        mine = [r for r in runs if r["loss"] == loss]
        summary[loss] = {"mean_val_ndcg@10": statistics.fmean(r["val_router"] for r in mine)}
    default = max(summary, key=lambda k: (summary[k]["mean_val_ndcg@10"], k == "paper"))
    out = {"args": vars(args), "runs": runs, "summary": summary, "chosen_on_val": default,
           "torch_threads": 1}
    pathlib.Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    if args.md:
        pathlib.Path(args.md).write_text(markdown(out))
    return 0


def markdown(out) -> str:
    lines = ["| world | loss | seeds | val N@10 router | val N@10 Raw | test N@10 router | test Raw | test Uniform "
             "| test oracle | test router - Raw (paired SE) | gain share | Raw wins (seeds) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["world"], r["loss"]) for r in out["runs"]}, key=lambda k: (k[0], k[1] != "paper"))
    for w, loss in keys:
        rs = [r for r in out["runs"] if r["world"] == w and r["loss"] == loss]
        m = lambda k: statistics.fmean(r[k] for r in rs)
        d = ", ".join(f"{r['test_minus_raw']['mean']:+.4f} ({r['test_minus_raw']['se']:.4f})" for r in rs)
        lines.append(f"| {w} | {loss} | {len(rs)} | {m('val_router'):.4f} | {m('val_raw'):.4f} | {m('test_router'):.4f} "
                     f"| {m('test_raw'):.4f} | {m('test_uniform'):.4f} | {m('test_oracle'):.4f} | {d} "
                     f"| {m('test_gain_share'):.1%} | {sum(r['raw_fallback'] for r in rs)} |")
    lines.append("")
    lines.append("Mean val NDCG@10 over worlds and seeds: " + ", ".join(
        f"{k} {v['mean_val_ndcg@10']:.4f}" for k, v in out["summary"].items()) + f"; chosen on val: `{out['chosen_on_val']}`.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
