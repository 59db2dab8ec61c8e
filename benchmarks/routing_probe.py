"""A probe of generator version 2's routing regime: one world, the default mask and shared routers.

The calibration search behind version 2's defaults (``docs/results/calibration.md``): a world of
``--n TRAIN,VAL,TEST`` samples (the four sources in equal shares, D = ``--dim``, float16) with the
given visible share and visible-signal weights, exact single-expert targets of its train split,
then the default training (``TrainConfig(variant=...)``, seed 0, one torch thread) of the mask
router and of the image-query shared router, each evaluated on the test split. One JSON line per
probe is appended to ``--results`` (``.jsonl``); ``--table`` prints the Markdown table of a file.
Every probe also records the test split's Raw, best fixed expert, Uniform, the exact unrestricted
oracle and the visible part of its gain (``benchmarks/learnable_share.py``). ``--routers none`` trains
nothing (seconds instead of minutes: the search's cheap first pass), and ``--eps-sd`` sets the scale of
the invisible per-mask error (the visible term's scale is ``eps_sd * sqrt(v / (1 - v))``).

    python -m benchmarks.routing_probe --v 0.85 --mask-weight 0.8 --query-weight 0.1 --cast 1.0 \\
        --results benchmarks/results/routing_probe.jsonl
    python -m benchmarks.routing_probe --table benchmarks/results/routing_probe.jsonl
    python -m benchmarks.routing_probe --v 0.96 --eps-sd 0.03 --routers none --n 200,400,800 \
        --results benchmarks/results/routing_proxy.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))


def probe(args) -> dict:
    import torch

    from qmsr_oracle import synth
    from qmsr_oracle.oracle import distillation_targets
    from qmsr_oracle.router import TrainConfig, evaluate_router, train_router
    from qmsr_oracle.synth.labels import SOURCES
    from qmsr_oracle.synth.presets import cells as preset_cells
    from qmsr_oracle.targets import write_targets

    torch.set_num_threads(1)
    n = dict(zip(("train", "val", "test"), (int(x) for x in args.n.split(","))))
    cells = preset_cells({split: {s: (k // len(SOURCES), 0) for s in SOURCES} for split, k in n.items()})
    model = (("version", 2), ("visible_share", args.v), ("visible_mask_weight", args.mask_weight),
             ("visible_query_weight", args.query_weight), ("cast", args.cast))
    if args.eps_sd is not None:
        model += (("eps_sd", args.eps_sd),)
    preset = synth.Preset("routing-probe", args.dim, "float16", cells, "routing probe", model=model)
    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cache = synth.generate(preset, seed=args.seed, out=work / "probe.h5")
    targets = write_targets(distillation_targets(cache, space="single", split="train"), work / "probe-targets.h5")
    out = {"v": args.v, "mask_weight": args.mask_weight, "query_weight": args.query_weight, "cast": args.cast,
           "eps_sd": preset.latent_model(2).eps_sd, "n": args.n, "dim": args.dim, "seed": args.seed, "prepare_seconds": round(time.perf_counter() - t0, 1),
           "load_start": [round(x, 2) for x in os.getloadavg()]}
    out["baselines"], out["visible"] = _baselines(cache)
    for variant in args.routers:
        t0 = time.perf_counter()
        res = train_router(cache, targets, config=TrainConfig(variant=variant), log=None)
        ev = evaluate_router(cache, res.router, split="test")
        out[variant] = {"share": ev.oracle_gain_share, "router_minus_raw": ev.paired["router-raw"],
                        "ndcg@10": {k: v["ndcg@10"] for k, v in ev.rows.items()}, "tau_rho": ev.tau_rho,
                        "seconds": round(time.perf_counter() - t0, 1)}
    out["load_end"] = [round(x, 2) for x in os.getloadavg()]
    return out


def _baselines(cache):
    """Test-split Raw, best fixed, Uniform and the exact unrestricted oracle; the visible part of its gain."""
    from benchmarks.learnable_share import study
    from qmsr_oracle import load_stats, parse_space, solve_space

    stats = load_stats(cache)
    fixed = {e: solve_space(stats, parse_space(f"fixed:{e}", stats.experts), split="test").summary.metrics["ndcg@10"]
             for e in stats.experts}
    best = max(fixed, key=fixed.get)
    uniform = solve_space(stats, parse_space("uniform", stats.experts), split="test").summary.metrics["ndcg@10"]
    s = study(cache)
    base = {"raw": s["test"]["raw"], "best_fixed": fixed[best], "best_fixed_expert": best, "uniform": uniform,
            "oracle": s["test"]["oracle_unrestricted"]}
    return base, {"rule": s["test"]["visible_rule"], "rho": s["rho_chosen_on_val"], "part": s["visible_part"]}


def proxy_table(rows) -> str:
    """The Markdown table of probes without routers (``--routers none``): baselines, oracle, visible part."""
    head = ("| eps_sd | v | visible scale | mask weight | query weight | cast | seed | Raw | best fixed (vs Raw) "
            "| Uniform (vs Raw) | oracle | visible rule | visible part |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        b, v = r["baselines"], r["visible"]
        scale = r["eps_sd"] * (r["v"] / (1.0 - r["v"])) ** 0.5
        lines.append(f"| {r['eps_sd']} | {r['v']} | {scale:.3f} | {r['mask_weight']} | {r['query_weight']} | {r['cast']} "
                     f"| {r['seed']} | {b['raw']:.4f} | {b['best_fixed']:.4f} {b['best_fixed_expert']} "
                     f"({b['best_fixed'] / b['raw'] - 1:+.2%}) | {b['uniform']:.4f} ({b['uniform'] / b['raw'] - 1:+.2%}) "
                     f"| {b['oracle']:.4f} | {v['rule']:.4f} | {v['part']:.1%} |")
    return "\n".join(lines) + "\n"


def table(path) -> str:
    rows = [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line.strip()]
    if rows and "mask" not in rows[0]:
        return proxy_table(rows)
    lines = ["| v | mask weight | query weight | cast | samples | Raw | best fixed | Uniform | oracle | mask router "
             "| share | shared router | share | shared / mask |", "|" + "---|" * 14]
    for r in rows:
        m, s = r["mask"], r["shared"]
        n = m["ndcg@10"]
        lines.append(f"| {r['v']} | {r['mask_weight']} | {r['query_weight']} | {r['cast']} | {r['n'].replace(',', ' / ')} "
                     f"| {n['raw']:.4f} | {n['best_fixed']:.4f} | {n['uniform']:.4f} | {n['oracle']:.4f} "
                     f"| {n['router']:.4f} | {m['share']:.1%} | {s['ndcg@10']['router']:.4f} | {s['share']:.1%} "
                     f"| {s['share'] / m['share']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--v", type=float, help="visible_share")
    ap.add_argument("--mask-weight", type=float, default=0.8)
    ap.add_argument("--query-weight", type=float, default=0.1)
    ap.add_argument("--cast", type=float, default=1.0)
    ap.add_argument("--eps-sd", type=float, default=None, help="scale of the per-mask expert error (default: version 2's)")
    ap.add_argument("--routers", default="mask,shared",
                    help="routers trained, comma-separated (`none`: only the baselines, the oracle and the visible part)")
    ap.add_argument("--n", default="2000,400,600", help="train, val and test samples")
    ap.add_argument("--dim", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="/tmp/routing-probe")
    ap.add_argument("--results", help="append the probe's JSON line to this .jsonl file")
    ap.add_argument("--table", help="print the Markdown table of a .jsonl file and exit")
    args = ap.parse_args(argv)
    if args.table:
        print(table(args.table), end="")
        return 0
    if args.v is None:
        ap.error("--v is required (or --table)")
    args.routers = () if args.routers == "none" else tuple(args.routers.split(","))
    out = probe(args)
    line = json.dumps(out)
    print(line)
    if args.results:
        with open(args.results, "a") as f:
            f.write(line + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
