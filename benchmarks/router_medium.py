"""The student router on ``medium``: default training, time per epoch, peak memory, Table 1.

Trains with the defaults of ``qmsr-oracle train`` (seed 0) on the train-split
targets, saves the router, reloads it and evaluates it on the test split
against Raw, the best fixed expert and Uniform (computed in the same run),
with the share of the exact unrestricted oracle's gain.

Checked inside the benchmark: the reloaded router reproduces the trained
one's test metrics exactly, its ``tau_rho`` came from the val grid, and the
router row is recomputed from the saved weights.

    python -m benchmarks.router_medium --cache medium-seed0.h5 \
        --targets medium-seed0.targets-single-train.h5 [--threads 1] [--epochs N]

Prerequisites (once): ``qmsr-oracle synth --preset medium --seed 0 --out medium-seed0.h5``,
``qmsr-oracle reduce --cache medium-seed0.h5 --out medium-seed0.stats.h5``,
``qmsr-oracle solve --cache medium-seed0.stats.h5 --space single --split train --out targets.h5``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import torch

from benchmarks._common import machine, peak_rss_gb
from qmsr_oracle import load_stats
from qmsr_oracle.router import TrainConfig, evaluate_router, load_router, save_router, train_router
from qmsr_oracle.router.evaluate import format_table

RESULTS = pathlib.Path(__file__).parent / "results"
KEYS = ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="the v1 cache (features)")
    ap.add_argument("--stats", help="its statistics file (default: CACHE with .stats.h5)")
    ap.add_argument("--targets", required=True)
    ap.add_argument("--out", default=str(RESULTS / "router_medium"), help="stem of the .json/.md results")
    ap.add_argument("--router-out", default="router-medium", help="router folder to write (default: %(default)s)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: the machine is shared)")
    ap.add_argument("--epochs", type=int, default=None, help="default: the CLI's default")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cache = pathlib.Path(args.cache)
    stats_path = pathlib.Path(args.stats) if args.stats else cache.with_name(cache.name.removesuffix(".h5") + ".stats.h5")
    t0 = time.perf_counter()
    stats = load_stats(stats_path if stats_path.is_file() else cache)
    t_stats = time.perf_counter() - t0
    cfg = TrainConfig() if args.epochs is None else TrainConfig(epochs=args.epochs)
    t0 = time.perf_counter()
    res = train_router(stats, args.targets, config=cfg, cache_path=cache, progress=False)
    t_train = time.perf_counter() - t0
    save_router(res.router, dict(res.meta, seconds=t_train), args.router_out)
    t0 = time.perf_counter()
    ev = evaluate_router(stats, res.router, split="test", cache_path=cache)
    t_eval = time.perf_counter() - t0
    back = evaluate_router(stats, load_router(args.router_out), split="test", cache_path=cache)
    if back.rows["router"] != ev.rows["router"]:
        raise SystemExit("reloaded router does not reproduce the test metrics")
    if str(res.meta["tau_rho"]) not in res.meta["tau_grid"]:
        raise SystemExit("tau_rho not from the validation grid")
    epochs = [h["seconds"] for h in res.history]
    rows = ev.rows
    verdict = {
        "above_best_fixed": rows["router"]["ndcg@10"] > rows["best_fixed"]["ndcg@10"],
        "above_raw": rows["router"]["ndcg@10"] > rows["raw"]["ndcg@10"],
        "above_uniform": rows["router"]["ndcg@10"] > rows["uniform"]["ndcg@10"],
    }
    out = {
        "machine": machine(), "threads": args.threads, "cache": str(cache), "targets": str(args.targets),
        "train_config": res.meta["training"], "lambdas": res.meta["lambdas"],
        "n_train": res.meta["targets"]["n_samples"], "n_val": res.meta["n_val"],
        "epochs_run": res.meta["epochs_run"], "best_epoch": res.meta["best_epoch"],
        "val_ndcg@10": res.meta["val_ndcg@10"], "tau_rho": res.meta["tau_rho"], "tau_grid": res.meta["tau_grid"],
        "seconds": {"stats": t_stats, "load_features": res.meta["load_seconds"], "train_total": t_train,
                    "per_epoch_mean": sum(epochs) / len(epochs), "per_epoch": epochs, "evaluate": t_eval},
        "peak_rss_gb": peak_rss_gb(),
        "history": res.history,
        "test": ev.as_json(), "verdict": verdict,
    }
    stem = pathlib.Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(str(stem) + ".json").write_text(json.dumps(out, indent=2, default=float) + "\n")
    hist = "\n".join(f"| {h['epoch']} | {h['total']:.4f} | {h['rank_hard']:.4f} | {h.get('rank_soft', float('nan')):.4f} | "
                     f"{h['distill']:.4f} | {h['rho']:.4f} | {h['val_ndcg@10']:.4f} | {h['seconds']:.0f} |" for h in res.history)
    md = f"""# Student router on `medium` (seed 0, default `train`)

Machine: {machine()}; torch threads: {args.threads} (the machine was shared with other jobs).
Train {out['n_train']} samples (targets: exact single-expert oracle), val {out['n_val']}, test {ev.n_samples}.

Training: {out['epochs_run']} epochs run (best {out['best_epoch']}), {t_train:.0f} s in all,
{out['seconds']['per_epoch_mean']:.0f} s per epoch (validation included), feature loading
{res.meta['load_seconds']:.1f} s; peak RSS {out['peak_rss_gb']:.2f} GB. tau_rho = {res.meta['tau_rho']} (val grid).

| epoch | loss | rank hard | rank soft | distill | rho | val NDCG@10 | s |
|---|---|---|---|---|---|---|---|
{hist}

## Table 1 (test split)

```
{format_table(ev)}
```

Router above best fixed: {verdict['above_best_fixed']}; above Raw: {verdict['above_raw']}; above Uniform: {verdict['above_uniform']}.
"""
    pathlib.Path(str(stem) + ".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
