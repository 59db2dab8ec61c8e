"""How much of the oracle's gain a router could learn: the gain split into its visible part and the rest.

On a synthetic cache of generator version 2 (``qmsr-oracle synth``; its optional ground truth
``samples/visible_expert``, ``docs/formats/cache.md``) this measures, on the test split:

* Raw, and the exact unrestricted oracle (the privileged optimum);
* the **visible rule**: every candidate fused with the expert whose *visible* effect on the
  query's label is the largest (a function of what a router sees: the mask's degradation, its
  image's water type, the query's category), at one strength rho for all, chosen on the val split
  from a grid (test never picks). It stands for the best routing that is a function of the router's
  inputs (a lower bound of it: a rule that also weighs how much the mask shows of the label could
  do better, but would need the privileged content);
* with ``--router DIR``, the trained router (``qmsr-oracle evaluate``'s numbers).

Then: the oracle's gain over Raw split into the visible rule's gain (its *visible part*) and the
rest (only the privileged oracle can take it), the router's share of the oracle's gain and of the
visible gain, each difference with its paired SE over the test samples.

    python -m benchmarks.learnable_share --cache medium-seed0.h5 --router router \\
        --out benchmarks/results/learnable_share-medium.json --md benchmarks/results/learnable_share-medium.md
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

def study(cache, *, router=None):
    """The numbers of the study (a dict, JSON-ready)."""
    from qmsr_oracle import load_stats, parse_space, solve_space
    from qmsr_oracle.analyses.learnable import GRID, learnable_share, read_visible_expert, visible_rule
    from qmsr_oracle.cache import open_cache
    from qmsr_oracle.router.evaluate import paired_difference

    try:
        expert = read_visible_expert(cache)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    with open_cache(cache) as c:
        version = c.generator_version
    stats = load_stats(cache)
    rule = visible_rule(stats, expert, split="test")
    samples = rule.samples
    raw_run = solve_space(stats, parse_space("raw", stats.experts), samples=samples)
    t0 = time.perf_counter()
    oracle_run = solve_space(stats, parse_space("unrestricted", stats.experts), samples=samples)
    raw, oracle, r_rule = (raw_run.summary.per_sample["ndcg@10"], np.asarray(oracle_run.ndcg, dtype=np.float64),
                           rule.per_sample["ndcg@10"])
    mean = lambda x: float(np.nanmean(x))  # noqa: E731
    out = {"cache": str(cache), "generator_version": version, "n_test": int(samples.size),
           "oracle_seconds": round(time.perf_counter() - t0, 1), "oracle_status": oracle_run.status,
           "rho_grid": list(GRID), "val_rule_ndcg@10": rule.val_ndcg, "rho_chosen_on_val": rule.rho,
           "test": {"raw": mean(raw), "visible_rule": mean(r_rule), "oracle_unrestricted": mean(oracle)},
           "paired": {"visible_rule-raw": paired_difference(r_rule, raw),
                      "oracle-visible_rule": paired_difference(oracle, r_rule)}}
    r = None
    if router is not None:
        from qmsr_oracle.metrics import evaluate
        from qmsr_oracle.router import load_router
        from qmsr_oracle.router.evaluate import router_split
        from qmsr_oracle.router.model import one_thread
        from qmsr_oracle.router.train import routed_scores
        path, router = str(router), load_router(router)
        _, r_samples, _, data = router_split(router, cache, "test")
        assert np.array_equal(r_samples, samples)
        with one_thread():                               # as `evaluate` scores it
            scores, iou, _, _ = routed_scores(router, data, float(router.meta["tau_rho"]))
        r = evaluate(scores, iou, data.pair_offsets).per_sample["ndcg@10"]
        out["router"] = {"path": path, "ndcg@10": mean(r), "tau_rho": float(router.meta["tau_rho"]),
                         "variant": router.config.variant}
        out["paired"]["router-raw"] = paired_difference(r, raw)
        out["paired"]["router-visible_rule"] = paired_difference(r, r_rule)
    out.update(learnable_share(mean(raw), mean(r_rule), mean(oracle), None if r is None else mean(r)))
    return out


def markdown(out) -> str:
    t = out["test"]
    p = out["paired"]
    se = lambda k: f"{p[k]['mean']:+.4f} ± {p[k]['se']:.4f}"  # noqa: E731
    lines = [f"Cache `{pathlib.Path(out['cache']).name}` (generator version {out['generator_version']}), "
             f"test split ({out['n_test']} samples); rho of the visible rule chosen on val: {out['rho_chosen_on_val']}.",
             "", "| | NDCG@10 | − Raw (paired SE) | share of the oracle's gain |", "|---|---|---|---|",
             f"| Raw | {t['raw']:.4f} | | |",
             f"| Visible rule (ground truth, rho {out['rho_chosen_on_val']}) | {t['visible_rule']:.4f} "
             f"| {se('visible_rule-raw')} | {out['visible_part']:.1%} |"]
    if "router" in out:
        r = out["router"]
        lines.append(f"| Router (`{r['variant']}`) | {r['ndcg@10']:.4f} | {se('router-raw')} "
                     f"| {out['router_share_of_oracle_gain']:.1%} |")
    lines.append(f"| Oracle (exact unrestricted, {out['oracle_status']}) | {t['oracle_unrestricted']:.4f} "
                 f"| {out['oracle_gain']:+.4f} | 100% |")
    lines += ["", f"Visible part of the oracle's gain: **{out['visible_part']:.1%}**; the rest "
              f"({out['rest']:.1%}) only the privileged oracle can take (oracle − visible rule {se('oracle-visible_rule')})."]
    if "router" in out:
        lines.append(f"The router takes **{out['router_share_of_visible_gain']:.1%} of the visible gain** "
                     f"(router − visible rule {se('router-visible_rule')}).")
    lines += ["", "Visible rule on val by rho: " + ", ".join(f"{r}: {v:.4f}" for r, v in out["val_rule_ndcg@10"].items())]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="a synthetic cache of generator version 2 (with its ground truth)")
    ap.add_argument("--router", default=None, help="a trained router folder (optional)")
    ap.add_argument("--out", default=None, help="JSON results file")
    ap.add_argument("--md", default=None, help="Markdown table file")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    out = study(args.cache, router=args.router)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["command"] = "python -m benchmarks.learnable_share " + " ".join(argv if argv is not None else sys.argv[1:])
    out["machine"] = f"{platform.machine()}, Python {platform.python_version()}"
    text = markdown(out)
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(out, indent=2, default=float) + "\n")
    if args.md:
        pathlib.Path(args.md).write_text(f"`{out['command']}`\n\n" + text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
