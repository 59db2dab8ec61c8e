"""``qmsr-oracle report router``: the router's studies in one report (issue 11 §5).

Writes ``router.md``, ``router.json`` and ``router.png`` (expert use and the
distribution of rho) for a trained router on one split:

* **Table 1**: Raw, the best fixed expert, Uniform, the image-query shared
  router (``shared``, a router trained with ``train --variant shared``),
  the router and the exact unrestricted oracle (N@5, N@10, Top1, R@1, R@3),
  and the share of the oracle's gain the router captures
  (:func:`qmsr_oracle.router.evaluate_router`; the shared row is scored by
  the same evaluated scores, :func:`qmsr_oracle.router.train.routed_scores`);
* **Table 2** (unseen categories), when the cache is category-disjoint and
  the split is ``test`` (``evaluate_router(..., by_category=True)``);
* **Table 3** (routing transfer, :mod:`qmsr_oracle.router.transfer`) of an
  ``analysis`` router;
* the router's **expert use** (candidates sent to each expert, and kept at
  Raw below ``tau_rho``) and the **distribution of rho** (before the Raw
  fall-back), as counts in 20 bins on [0, 1].

A piece that cannot be made (no shared or analysis router given, a cache
that is not category-disjoint) is listed under ``missing`` with the reason,
in the JSON and in the Markdown; nothing is filled in for it. Every number
of the Markdown is formatted from the JSON object written beside it.

Table 3 is also the report of ``analyze transfer``
(:func:`qmsr_oracle.reports.analyses.table3_markdown`). The routers each
option takes come from the variants' registry
(:data:`qmsr_oracle.router.variants.VARIANTS`, ``report_option``).
"""

from __future__ import annotations

import math
import pathlib

import numpy as np

from qmsr_oracle import metrics
from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.stats import STATS_FORMAT, file_format, load_stats
from qmsr_oracle.reports._render import METRIC_HEAD, METRIC_KEYS, fmt, pct, pyplot, write_report
from qmsr_oracle.analyses.learnable import learnable_share, visible_rule
from qmsr_oracle.cache import open_cache
from qmsr_oracle.reports.analyses import table3_markdown
from qmsr_oracle.router.data import load_split
from qmsr_oracle.router.evaluate import category_parts, evaluate_router
from qmsr_oracle.router.io import load_router
from qmsr_oracle.router.train import routed_scores
from qmsr_oracle.router.transfer import transfer_of_router
from qmsr_oracle.router.variants import DEFAULT_VARIANT, variant_of_option

__all__ = ["router_report", "router_report_data", "router_markdown", "RHO_BINS"]

RHO_BINS = 20

def _pct(x) -> str:
    """A share in this report: 2 decimals (as Table 3's top-10 losses)."""
    return pct(x, 2)


def _metric_row(label, m) -> str:
    return f"| {label} | " + " | ".join(fmt(m[k]) for k in METRIC_KEYS) + " |"


def _rho_histogram(rho: np.ndarray) -> dict:
    counts, edges = np.histogram(rho, bins=RHO_BINS, range=(0.0, 1.0))
    q = np.quantile(rho, [0.1, 0.5, 0.9]) if rho.size else [math.nan] * 3
    return {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts], "n": int(rho.size),
            "mean": float(rho.mean()) if rho.size else math.nan,
            "p10": float(q[0]), "median": float(q[1]), "p90": float(q[2])}


def router_report_data(cache, router, *, shared=None, analysis=None, split="test", n_boot=1000, seed=0,
                       progress=False) -> tuple[dict, np.ndarray]:
    """The report's JSON object and the router's rho per pair (for the figure).

    Parameters
    ----------
    cache : path
        Feature cache (or its statistics file, beside the cache).
    router, shared, analysis : path or loaded router
        The router of Table 1, the image-query shared router (``variant``
        ``shared``) and the analysis router of Table 3 (``variant`` ``analysis``);
        ``shared`` and ``analysis`` may be None (stated under ``missing``).
    """
    if split not in ("test", "val", "train", "all"):
        raise ValueError(f"`--split` must be one of test, train, val, all; found `{split}`")
    loaded = {}
    for name, r in (("--router", router), ("--shared", shared), ("--analysis", analysis)):
        if r is None:
            continue
        r = r if hasattr(r, "meta") else load_router(r)
        variant = getattr(r.config, "variant", DEFAULT_VARIANT)
        want = None if name == "--router" else variant_of_option(name).name   # --router: any variant
        if want is not None and variant != want:
            raise ValueError(f"`{name}` is a `{variant}` router; it must be a `{want}` router "
                             f"(`qmsr-oracle train --variant {want}`)")
        loaded[name] = r
    router = loaded["--router"]
    cache_path = None if file_format(cache) == STATS_FORMAT else pathlib.Path(cache)
    stats = load_stats(cache, progress=progress)   # every row: the router's loader indexes the cache's rows
    samples = stats.select(split)
    if samples.size == 0:
        raise ValueError(f"`--split` {split}: the cache has no `{split}` samples")
    missing = []
    by_category = False
    if split != "test":
        missing.append(f"Table 2: it reports the test split (seen and unseen labels); this report is on `{split}`")
    else:
        try:
            category_parts(stats, router, samples, split)
            by_category = True
        except ValueError as exc:
            missing.append(f"Table 2: {exc}")
    ev = evaluate_router(stats, router, split=split, progress=progress, cache_path=cache_path, by_category=by_category)
    table1 = ev.as_json()
    rows = {k: table1[k] for k in ("raw", "best_fixed", "uniform")}
    if "--shared" in loaded:
        sh = loaded["--shared"]
        cols = np.array([0] + [stats.experts.index(e) + 1 for e in sh.meta["experts"]], dtype=np.int64)
        data = load_split(stats, samples, cols=cols, cache_path=cache_path)
        s, iou, _, _ = routed_scores(sh, data, float(sh.meta["tau_rho"]))
        rows["shared"] = dict(metrics.evaluate(s, iou, data.pair_offsets).metrics)
    else:
        missing.append("Table 1, Image-Query Shared row: no shared router given (`--shared ROUTER`, "
                       "trained with `train --variant shared`)")
    rows["router"] = table1["router"]
    rows["oracle"] = table1["oracle"]
    learnable = _learnable(stats, cache_path or stats.cache_path, split, rows, ev.restricted)
    if learnable is not None:
        rows["visible_rule"] = learnable.pop("metrics")
    out = {"split": split, "cache": str(cache), "learnable": learnable,
           "variant": table1["variant"], "n_samples": table1["n_samples"], "n_scored": table1["n_scored"],
           "table1": {"rows": rows, "oracle_gain_share": table1["oracle_gain_share"]},
           "table2": ({k: table1[k] for k in ("seen", "unseen", "best_fixed_chosen_on")} if by_category else None),
           "table3": None, "expert_use": table1["expert_use"], "raw_share": table1["raw_share"],
           "tau_rho": table1["tau_rho"]}
    if "--analysis" in loaded:
        res = transfer_of_router(stats, loaded["--analysis"], split=split, n_boot=n_boot, seed=seed,
                                 cache_path=cache_path)
        out["table3"] = res.as_json()
    else:
        missing.append("Table 3: no analysis router given (`--analysis ROUTER`, trained with `train --variant analysis`)")
    cols = np.array([0] + [stats.experts.index(e) + 1 for e in router.meta["experts"]], dtype=np.int64)
    data = load_split(stats, samples, cols=cols, cache_path=cache_path)
    _, _, _, rho = routed_scores(router, data, float(router.meta["tau_rho"]))
    out["rho"] = _rho_histogram(np.asarray(rho, dtype=np.float64))
    out["missing"] = missing
    return out, rho


def _learnable(stats, cache_path, split, rows, restricted):
    """The visible rule's row and the learnable share, for a synthetic cache with its ground truth (else None)."""
    if cache_path is None or restricted:
        return None
    with open_cache(cache_path) as c:
        truth = c.visible_ground_truth()
    if truth is None or stats.select("val").size == 0:
        return None
    rule = visible_rule(stats, truth[0], split=split)
    n10 = lambda key: rows[key]["ndcg@10"]  # noqa: E731
    return {"rho": rule.rho, "metrics": rule.metrics,
            **learnable_share(n10("raw"), rule.metrics["ndcg@10"], n10("oracle"), n10("router"))}


def router_markdown(data: dict, *, command: str | None = None) -> str:
    """The Markdown report of :func:`router_report_data`'s object (every number formatted from it)."""
    t1 = data["table1"]
    lines = [f"# Router report, split `{data['split']}`", ""]
    if command:
        lines += [f"`{command}`", ""]
    lines += [f"Cache: `{data['cache']}`; router variant `{data['variant']}`; {data['n_samples']} samples "
              f"({data['n_scored']} scored).", "", "## Table 1", "",
              "| Method | " + " | ".join(METRIC_HEAD) + " |", "|---|" + "---|" * len(METRIC_HEAD)]
    labels = [("raw", "Raw"), ("best_fixed", f"{t1['rows']['best_fixed']['name']} (best fixed)"),
              ("uniform", "Uniform"), ("shared", "Image-Query Shared"),
              ("visible_rule", "Visible rule (generator's ground truth)"), ("router", "Router (ours)"),
              ("oracle", "Oracle (exact unrestricted)")]
    for key, label in labels:
        if key in t1["rows"]:
            lines.append(_metric_row(label, t1["rows"][key]))
    lines += ["", f"Oracle gain share (router − Raw) / (oracle − Raw): {fmt(t1['oracle_gain_share'])}."]
    lr = data.get("learnable")
    if lr is not None:
        lines += ["", f"Learnable share (a synthetic cache's ground truth): the visible rule (every candidate to the "
                  f"expert whose visible effect is the largest, rho {lr['rho']:g} chosen on val) takes "
                  f"{_pct(lr['visible_part'])} of the oracle's gain, the part a router could learn from its inputs; "
                  f"the router takes {_pct(lr['router_share_of_visible_gain'])} of that visible gain."]
    if data["table2"] is not None:
        t2 = data["table2"]
        lines += ["", "## Table 2: unseen categories", "",
                  f"Best fixed expert chosen on the seen val split ({t2['best_fixed_chosen_on']['n_samples']} "
                  f"samples): {t2['seen']['best_fixed']['name']}.", "",
                  "| Part | Method | " + " | ".join(METRIC_HEAD) + " |", "|---|---|" + "---|" * len(METRIC_HEAD)]
        for part in ("seen", "unseen"):
            p = t2[part]
            for key, label in labels:
                if key == "best_fixed":  # Table 2's best fixed is chosen on the seen val split, not Table 1's
                    label = f"{p['best_fixed']['name']} (best fixed)"
                if key in p and key != "shared":
                    lines.append(f"| {part} ({p['n_scored']}) " + _metric_row(label, p[key]))
            lines.append(f"| {part} ({p['n_scored']}) | oracle gain share | {fmt(p['oracle_gain_share'])} |"
                         + " |" * (len(METRIC_HEAD) - 1))
    if data["table3"] is not None:
        lines += ["", "## Table 3: routing transfer (analysis router)", ""] + table3_markdown(data["table3"])
    use = data["expert_use"]
    total = sum(use.values())
    lines += ["", "## Expert use and rho", "",
              (f"Kept at Raw (rho < tau_rho = {data['tau_rho']:g}): {_pct(data['raw_share'])} of the candidates; "
               if data["tau_rho"] <= 1 else
               f"Kept at Raw: {_pct(data['raw_share'])} of the candidates (tau_rho = {data['tau_rho']:g}: Raw "
               "everywhere won on validation); ") + "the others per expert:", "", "| Expert | candidates | share |", "|---|---|---|"]
    for e, c in use.items():
        lines.append(f"| {e} | {c} | {_pct(c / total) if total else '—'} |")
    r = data["rho"]
    lines += ["", f"rho before the fall-back over {r['n']} candidates: mean {fmt(r['mean'])}, 10th percentile "
              f"{fmt(r['p10'])}, median {fmt(r['median'])}, 90th percentile {fmt(r['p90'])} (histogram: `router.png`, "
              "counts in `router.json`)."]
    if data["missing"]:
        lines += ["", "## Not in this report", ""] + [f"- {m}" for m in data["missing"]]
    return "\n".join(lines) + "\n"


def _figure(data: dict, rho: np.ndarray):
    plt = pyplot()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.2))
    use = data["expert_use"]
    n = data["rho"]["n"]
    names = ["Raw (rho < tau)"] + list(use)
    kept_raw = n - sum(use.values())                    # expert_use counts the candidates not kept at Raw
    counts = [kept_raw] + [use[e] for e in use]
    ax0.bar(range(len(names)), [c / n if n else 0 for c in counts], color=["#999999"] + ["#3b75af"] * len(use))
    ax0.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
    ax0.set_ylabel("share of candidates")
    ax0.set_title(f"expert use ({data['variant']} router, {data['split']})")
    edges = np.asarray(data["rho"]["edges"])
    ax1.bar(edges[:-1], data["rho"]["counts"], width=np.diff(edges), align="edge", color="#3b75af", edgecolor="white")
    if 0 < data["tau_rho"] <= 1:                       # above 1: Raw everywhere, no threshold on the axis
        ax1.axvline(data["tau_rho"], color="#c44e52", ls="--", label=f"tau_rho = {data['tau_rho']:g}")
        ax1.legend()
    ax1.set_xlabel("rho (before the Raw fall-back)")
    ax1.set_ylabel("candidates")
    ax1.set_title("distribution of rho")
    fig.tight_layout()
    return fig


def router_report(cache, out_dir, *, router, shared=None, analysis=None, split="test", n_boot=1000, seed=0,
                  progress=False, command=None) -> dict:
    """Write ``router.md``, ``router.json`` and ``router.png`` into ``out_dir``; returns their paths."""
    data, rho = router_report_data(cache, router, shared=shared, analysis=analysis, split=split, n_boot=n_boot,
                                   seed=seed, progress=progress)
    for key, val in (("router", router), ("shared", shared), ("analysis", analysis)):
        data[key] = None if val is None or hasattr(val, "meta") else str(val)
    if command:
        data["command"] = command
    data = clean_json(data)
    fig = _figure(data, rho)
    try:
        return write_report(pathlib.Path(out_dir), "router", router_markdown(data, command=command), data, png=fig)
    finally:
        pyplot().close(fig)
