"""``report all``: one self-contained web page with every table and plot.

The page (``report.html``) embeds its plots as PNG data URIs (no network,
no other file needed to open it) and is written from the same JSON object
as ``report.json`` and ``report.md``: every number shown in an HTML table
carries the JSON path it comes from (``data-key``), so a test can check the
page against the JSON. Contents:

* Table 1 baselines (:func:`qmsr_oracle.reports.tables.baselines_report`);
* Table 4 gain coverage, exact and surrogate (:func:`qmsr_oracle.reports.tables.coverage_report`);
* expert removal curves (:mod:`qmsr_oracle.analyses.removal`, plot);
* Shapley values with intervals (:mod:`qmsr_oracle.analyses.shapley`, bar chart);
* complementary rescue per expert for both solvers' targets (:mod:`qmsr_oracle.analyses.complementarity`,
  table and plot);
* the distribution of expert use and of :math:`\\rho^*` in the targets;
* the paper's Fig. 7 view: the change in text-image cosine relative to Raw
  under each expert, candidates ordered by IoU, for a few samples.

Every file is written atomically (:mod:`qmsr_oracle._util.atomic`), as every other output.
"""

from __future__ import annotations

import base64
import html
import json
import os
import pathlib
import time

import numpy as np

from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.analyses import SubsetGame, complementarity, expert_removal, expert_shapley
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.reports._render import fmt, html_table, md_table, pct, png_bytes, pyplot, write_bytes, write_text
from qmsr_oracle.reports.tables import baselines_report, coverage_report
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import targets_of_run
from solvers.intervals import score_of

__all__ = ["full_report", "summary", "GLOSSARY", "FIG7_SAMPLES"]

#: Samples shown in the Fig. 7 view, and candidates per sample (the best by IoU).
FIG7_SAMPLES = 3
FIG7_CANDIDATES = 20

# Run by the browser on load: every image must have decoded (a failure is a
# console error); the count lands on <body> for headless checks.
_CHECK_IMAGES = """<script>
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images), ok = 0;
  imgs.forEach(function (im) {
    if (im.complete && im.naturalWidth > 0) { ok += 1; } else { console.error("image failed to load: " + im.alt); }
  });
  document.body.setAttribute("data-images-loaded", ok + "/" + imgs.length);
});
</script>"""


# ----------------------------------------------------------------------------
# plots (from the report's JSON object only, so they show the tables' numbers)


def _plot_removal(data):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), squeeze=False)
    for ax, space in zip(axes[0], ("unrestricted", "single")):
        d = data["removal"][space]
        K = len(d["backward"])
        back = [d["full"]] + [s["ndcg@10"] for s in d["backward"]]
        fwd = [d["raw"]] + [s["ndcg@10"] for s in d["forward"]]
        # where the curves coincide both stay visible: large open circles under small filled squares
        ax.plot(range(K, -1, -1), back, "o-", color="#1f77b4", lw=2.4, ms=9, mfc="none", mew=1.6, zorder=3,
                label="backward elimination (remove the least costly)")
        ax.plot(range(0, K + 1), fwd, "s--", color="#d62728", lw=1.4, ms=4, zorder=4,
                label="forward selection (add the most useful)")
        for i, s in enumerate(d["backward"]):
            ax.annotate(s["removed"], (K - 1 - i, s["ndcg@10"]), fontsize=7, rotation=30,
                        textcoords="offset points", xytext=(3, 4))
        ax.set_xlabel("experts available")
        ax.set_ylabel("mean NDCG@10 (oracle)")
        ax.set_title(f"Expert removal: {space}", pad=14)
        ax.set_xticks(range(0, K + 1))
        ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    out = png_bytes(fig)
    plt.close(fig)
    return out


def _plot_shapley(data):
    plt = pyplot()
    sh = data["shapley"]
    names = sorted(sh["values"], key=lambda e: -sh["values"][e])
    vals = np.array([sh["values"][e] for e in names])
    fig, ax = plt.subplots(figsize=(8, 4.2))
    yerr = None
    if sh.get("ci"):
        lo = np.array([sh["ci"][e][0] for e in names])
        hi = np.array([sh["ci"][e][1] for e in names])
        yerr = np.stack([vals - lo, hi - vals])
    ax.bar(range(len(names)), vals, yerr=yerr, capsize=4, color="#4c72b0")
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("Shapley value (NDCG@10)")
    title = f"Shapley values of the experts ({sh['method']}"
    ax.set_title(title + (", 95% intervals)" if yerr is not None else ")"))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    out = png_bytes(fig)
    plt.close(fig)
    return out


def _plot_complementarity(data):
    plt = pyplot()
    solvers = list(data["complementarity"])
    experts = list(data["experts"])
    fig, axes = plt.subplots(1, len(solvers), figsize=(6.5 * len(solvers), 4.2), squeeze=False)
    x = np.arange(len(experts))
    for ax, s in zip(axes[0], solvers):
        per = data["complementarity"][s]["per_expert"]
        ax.bar(x - 0.2, [per[e]["harmful_alone"] for e in experts], 0.4, label="harmful alone")
        ax.bar(x + 0.2, [per[e]["rescued"] for e in experts], 0.4, label="rescued in combination")
        ax.set_xticks(x, experts, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("events")
        ax.set_title(f"Complementary rescue, {s} targets")
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    out = png_bytes(fig)
    plt.close(fig)
    return out


def _plot_use(data):
    plt = pyplot()
    use = data["expert_use"]
    solvers = list(use)
    experts = list(data["experts"])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for s in solvers:
        h = use[s]["rho_hist"]
        centers = 0.5 * (np.array(h["edges"][:-1]) + np.array(h["edges"][1:]))
        axes[0].step(centers, h["counts"], where="mid", label=f"{s} (mean rho* {use[s]['rho_mean']:.3f})")
    axes[0].set_xlabel("rho* = sum of the expert weights")
    axes[0].set_ylabel("candidates")
    axes[0].set_yscale("symlog")
    axes[0].set_title("Distribution of rho* in the unrestricted targets")

    x = np.arange(len(experts))
    width = 0.8 / max(len(solvers), 1)
    for i, s in enumerate(solvers):
        axes[1].bar(x + (i - (len(solvers) - 1) / 2) * width, [use[s]["share_used"][e] for e in experts], width, label=s)
    axes[1].set_xticks(x, experts, rotation=30, ha="right", fontsize=8)
    axes[1].set_ylabel(f"share of candidates with W >= {data['min_weight']:g}")
    axes[1].set_title("Expert use in the targets")
    handles, labels = axes[0].get_legend_handles_labels()  # one legend, below both panels (same colours)
    fig.legend(handles, labels, loc="lower center", ncol=len(solvers), fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    out = png_bytes(fig)
    plt.close(fig)
    return out


def _plot_fig7(data):
    """Small multiples: one heat map per sample, experts by candidates (best IoU first), diverging at 0."""
    plt = pyplot()
    views = data["fig7"]
    experts = list(data["experts"])
    fig, axes = plt.subplots(len(views), 1, figsize=(11, 1.2 + (0.32 * len(experts) + 1.3) * len(views)),
                             squeeze=False)
    for ax, v in zip(axes[:, 0], views):
        delta = np.array(v["delta"], dtype=float).reshape(-1, len(experts))  # [candidates, K], ordered by IoU
        lim = float(np.nanmax(np.abs(delta))) if delta.size else 1.0
        im = ax.imshow(delta.T, aspect="auto", cmap="RdBu_r", vmin=-lim or -1, vmax=lim or 1,
                       interpolation="nearest")
        ax.set_yticks(range(len(experts)), experts, fontsize=8)
        ax.set_xticks(range(delta.shape[0]), [f"{u:.2f}" for u in v["iou"]], rotation=90, fontsize=8)
        ax.set_xlabel("candidates by IoU with the referred object (IoU shown, best first)", fontsize=8)
        who = f"sample {v['sample']}" + (f", query \"{v['query']}\"" if v.get("query") else "")
        ax.set_title(f"{who}: cos(expert alone, text) - cos(Raw, text)", fontsize=10)
        bar = fig.colorbar(im, ax=ax, fraction=0.025, pad=0.01)
        bar.ax.tick_params(labelsize=7)
    fig.tight_layout()
    out = png_bytes(fig)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------
# numbers


def _expert_use(run, experts, min_weight):
    rho = run.weights.sum(axis=1)
    counts, edges = np.histogram(rho, bins=20, range=(0.0, 1.0))
    return {"rho_mean": float(rho.mean()) if rho.size else float("nan"),
            "rho_zero_share": float(np.mean(rho == 0)) if rho.size else float("nan"),
            "rho_hist": {"edges": edges.tolist(), "counts": counts.tolist()},
            "share_used": {e: float(np.mean(run.weights[:, i] >= min_weight)) if rho.size else float("nan")
                           for i, e in enumerate(experts)}}


def _fig7(stats, run, n):
    """Per candidate of a few samples (by IoU): cos under each expert alone minus cos under Raw."""
    K = stats.K
    rows, offsets = stats.pairs_of(run.samples)
    pick = np.flatnonzero(np.isfinite(run.ndcg) & (np.diff(offsets) >= 3))[:n]  # the first scored samples
    out = []
    G, a = stats.gram[stats.pair_candidate[rows]], stats.a[rows]
    for s in pick:
        r0, r1 = offsets[s], offsets[s + 1]
        iou = stats.iou[rows[r0:r1]].astype(np.float64)
        order = np.lexsort((np.arange(r1 - r0), -iou))[:FIG7_CANDIDATES]
        cos = np.stack([score_of(G[r0:r1], a[r0:r1], np.eye(K + 1)[e]) for e in range(K + 1)], axis=1)
        delta = cos[order, 1:] - cos[order, :1]
        query = stats.query_labels[stats.sample_query[run.samples[s]]] if stats.query_labels is not None else None
        out.append({"sample": int(run.samples[s]), "iou": iou[order].tolist(), "delta": delta.tolist(),
                    "query": None if query is None else str(query)})
    return out


def _earlier(path, what, *, cache, split, check):
    """The JSON of an earlier ``what`` result for this cache and split (``check(data)``: more conditions)."""
    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"`--{what}`: cannot read `{path}` as JSON ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or "cache" not in data or "split" not in data:
        raise ValueError(f"`--{what}`: `{path}` is not the JSON of `{check.__doc__}` (no `cache`/`split`)")
    same = os.path.exists(data["cache"]) and os.path.samefile(data["cache"], cache)
    if not same or data["split"] != split:
        raise ValueError(f"`--{what}`: `{path}` is of cache `{data['cache']}`, split `{data['split']}`; "
                         f"this report is of `{cache}`, split `{split}`")
    problem = check(data)
    if problem:
        raise ValueError(f"`--{what}`: `{path}`: {problem}")
    return data


def earlier_removal(path, stats, cache, split):
    """``analyze removal --out`` JSON (exact, every expert) as the report's ``removal`` section."""
    def check(d):
        """qmsr-oracle analyze removal --out DIR"""
        if d.get("solver") != "exact" or d.get("experts") != list(stats.experts) or "single" not in d:
            return "it is not an exact removal over every expert of this cache"
        return None

    d = _earlier(path, "removal", cache=cache, split=split, check=check)
    keys = ("full", "leave_one_out", "backward", "forward", "raw", "subsets_solved", "interval_solves",
            "search_solves", "seconds")
    return {"unrestricted": {k: d[k] for k in keys}, "single": {k: d["single"][k] for k in keys},
            "from": str(path), "seconds_total": d.get("seconds_total")}


def earlier_coverage(path, cache, split, solvers, surrogate=None):
    """``report coverage --out`` JSON (with ``coverage.png`` beside it) as the report's Table 4.

    With the surrogate among ``solvers``, its recorded options must be ``surrogate``'s.
    """
    from qmsr_oracle.targets import surrogate_attrs  # start-up cost: h5py, not for --help

    def check(d):
        """qmsr-oracle report coverage --out DIR"""
        if list(d.get("solvers", {})) != list(solvers):
            return f"its solvers are {', '.join(d.get('solvers', {})) or 'none'}; the report needs {', '.join(solvers)}"
        want = surrogate_attrs(surrogate or {}, json=True)
        if "surrogate" in solvers and d.get("surrogate_options") != want:
            if not isinstance(d.get("surrogate_options"), dict):
                return "it records no surrogate options (written before issue 20); write it again"
            have = d["surrogate_options"]
            diff = ", ".join(f"{k} {have.get(k)!r} (this report: {want[k]!r})" for k in want if have.get(k) != want[k])
            return f"its surrogate options differ: {diff}"
        if not (pathlib.Path(path).parent / "coverage.png").is_file():
            return "no coverage.png beside it"
        return None

    return _earlier(path, "coverage", cache=cache, split=split, check=check)


def _seed_game(game, removal):
    """The removal curves' subsets (all, Raw, leave-one-out, both greedy chains) as known values of ``game``."""
    d = removal["unrestricted"]
    for mask, v in ((game._full, d["full"]), (0, d["raw"])):
        if v != game.value(mask):  # the earlier result must be this cache's oracle, bit for bit
            raise ValueError(f"`--removal`: its v({'all' if mask else 'Raw'}) = {v!r}, this oracle's {game.value(mask)!r}")
    for e, v in d["leave_one_out"].items():
        game.seed(game._full & ~game.mask_of([e]), v)
    cur = game._full
    for step in d["backward"]:
        cur &= ~game.mask_of([step["removed"]])
        game.seed(cur, step["ndcg@10"])
    cur = 0
    for step in d["forward"]:
        cur |= game.mask_of([step["added"]])
        game.seed(cur, step["ndcg@10"])


def _collect(stats, cache, out_dir, *, split, execution, progress, shapley_budget, shapley_permutations, solvers,
             min_weight, log, removal_from=None, coverage_from=None, surrogate=None):
    timings = {}
    t0 = time.perf_counter()
    # earlier results first: a wrong file stops the report before any work
    cov_earlier = None if coverage_from is None else earlier_coverage(coverage_from, cache, split, solvers, surrogate)
    games = {}
    if removal_from is not None:
        removal = earlier_removal(removal_from, stats, cache, split)
        games["unrestricted"] = SubsetGame(stats, space="unrestricted", split=split, execution=execution)
        _seed_game(games["unrestricted"], removal)
    timings["earlier"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    log("report: Table 1 baselines")
    base = json.loads(pathlib.Path(baselines_report(cache, out_dir, split=split, execution=execution)["json"]).read_text())
    timings["baselines"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if coverage_from is not None:
        log(f"report: Table 4 gain coverage from {coverage_from}")
        cov = cov_earlier
        png = pathlib.Path(coverage_from).parent / "coverage.png"
        if png.resolve() != (out_dir / "coverage.png").resolve():
            write_bytes(out_dir / "coverage.png", png.read_bytes())
    else:
        log(f"report: Table 4 gain coverage ({', '.join(solvers)})")
        cov = json.loads(pathlib.Path(coverage_report(cache, out_dir, solvers=",".join(solvers), split=split,
                                                      execution=execution, progress=progress,
                                                      surrogate=surrogate)["json"]).read_text())
    timings["coverage"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if removal_from is not None:
        log(f"report: expert removal (exact) from {removal_from}")
    else:
        log("report: expert removal (exact)")
        rem = expert_removal(stats, split=split, execution=execution, progress=progress, games=games)
        removal = {space: c.as_dict() for space, c in rem.items()}
        del games["single"]  # its intervals' memory back; Shapley plays the unrestricted game
    timings["removal"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    what = f"{shapley_permutations} orders" if shapley_permutations else f"budget {shapley_budget:g} s"
    log(f"report: Shapley values ({what}; the removal's {games['unrestricted'].subsets_solved} subsets reused)")
    shap = expert_shapley(stats, split=split, budget=shapley_budget, n_permutations=shapley_permutations,
                          method="permutation" if shapley_permutations else "auto", progress=progress, log=log,
                          game=games.pop("unrestricted")).as_dict()
    timings["shapley"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    comp, use = {}, {}
    runs = {}
    for solver in solvers:
        log(f"report: complementarity and expert use ({solver} targets)")
        run = solve_space(stats, parse_space("unrestricted", stats.experts), solver=solver, split=split,
                          execution=execution, progress=progress,
                          **((surrogate or {}) if solver == "surrogate" else {}))
        runs[solver] = run
        comp[solver] = complementarity(stats, targets_of_run(run), min_weight=min_weight)
        use[solver] = _expert_use(run, stats.experts, min_weight)
    timings["complementarity"] = time.perf_counter() - t0
    fig7 = _fig7(stats, runs[solvers[0]], FIG7_SAMPLES)
    return {"cache": str(cache), "split": split, "experts": list(stats.experts), "min_weight": min_weight,
            "baselines": base, "coverage": cov, "removal": removal, "shapley": shap, "complementarity": comp,
            "expert_use": use, "fig7": fig7, "timings": timings}


# ----------------------------------------------------------------------------
# rendering


def _cell(data, path, *, percent=False):
    """An HTML cell showing the number at JSON ``path`` (tuple of keys), tagged with it (``data-fmt``: its unit)."""
    x = data
    for k in path:
        x = x[k]
    key = ".".join(str(k) for k in path)
    if percent:
        return f'<td data-key="{html.escape(key)}" data-fmt="pct">{pct(x)}</td>'
    text = str(x) if isinstance(x, int) and not isinstance(x, bool) else fmt(x)
    return f'<td data-key="{html.escape(key)}">{text}</td>'


#: The page's glossary: (term, meaning).
GLOSSARY = (
    ("N@5, N@10", "NDCG@k: the discounted gain of the top k candidates with the IoUs as gains, divided by the "
     "best possible (1 = the ideal order)."),
    ("Top1", "IoU of the candidate ranked first."),
    ("R@1, R@3", "recall@k: share of the samples whose highest-IoU candidate is among the top k."),
    ("Raw", "the candidate's feature from the unenhanced image; fixed expert: that expert's feature alone; "
     "Uniform: the mean of the experts."),
    ("single, unrestricted", "action spaces: Raw plus one expert with a strength rho (single), or plus all "
     "experts with weights W in the capped simplex (unrestricted)."),
    ("exact, surrogate", "oracles: exact is the proven best NDCG@10 of the space with weights reaching it; "
     "surrogate minimises the paper's LambdaNDCG@10 loss (by default from Raw plus 2 restarts; "
     "`--surrogate paper`: the paper's own options), a lower bound of it."),
    ("certified, bounded", "a sample is certified when its weights, re-scored from the features, reach the "
     "proven optimum; otherwise it is bounded (upper and lower bound, with the gap)."),
    ("gain coverage", "(single - Raw) / (unrestricted - Raw) of the mean NDCG@10: the share of the unrestricted "
     "gain the single-expert space keeps."),
    ("rho*, W", "the targets' weights: W per expert, rho* = their sum (how far from Raw)."),
    ("rescue", "an expert event (candidate, expert with W >= the threshold) whose expert alone ranks worse than "
     "Raw, but whose removal from the combination ranks worse still."),
)


def _name(x):
    return "—" if x is None else str(x)


def summary(data) -> dict:
    """The page's headline numbers (from the report's JSON) and the two or three sentences stating them."""
    cov = data["coverage"]["solvers"]
    solver = "exact" if "exact" in cov else next(iter(cov))
    keep = cov[solver].get("coverage")
    values = data["shapley"]["values"]
    order = sorted(values, key=lambda e: (-values[e], e))
    comp = data["complementarity"].get(solver) or next(iter(data["complementarity"].values()))
    out = {"solver": solver, "coverage_single": keep, "most_valuable": order[0] if order else None,
           "least_valuable": order[-1] if order else None, "rescue_rate": comp["rate"],
           "rescued": comp["rescued"], "harmful_alone": comp["harmful_alone"]}
    text = [f"The single-expert space keeps {pct(keep)} of the unrestricted oracle's NDCG@10 gain over Raw "
            f"({solver} oracle: {fmt(cov[solver]['single']['ndcg@10'])} against "
            f"{fmt(cov[solver]['unrestricted']['ndcg@10'])}, Raw {fmt(data['coverage']['raw']['ndcg@10'])})."]
    if order:
        text.append(f"By Shapley value the most valuable expert is {_name(order[0])} "
                    f"({fmt(values[order[0]])} NDCG@10) and the least valuable {_name(order[-1])} "
                    f"({fmt(values[order[-1]])}).")
    if comp["harmful_alone"]:
        text.append(f"Of the {comp['harmful_alone']} expert events harmful alone, {comp['rescued']} "
                    f"({pct(comp['rate'])}) are rescued in combination ({solver} targets).")
    else:
        text.append(f"No expert event is harmful alone at its weight ({comp['events']} events, {solver} targets), "
                    "so there is nothing to rescue.")
    out["text"] = text
    return out


def _sections(data):
    """(title, intro, head, rows, image key) of every section, rows as (label, [cells])."""
    E = data["experts"]
    metric_keys = ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")
    out = []
    rows = []
    for i, r in enumerate(data["baselines"]["rows"]):
        label = {"raw": "Raw", "uniform": "Uniform"}.get(r["space"], r["space"].removeprefix("fixed:"))
        rows.append((label, [_cell(data, ("baselines", "rows", i, "metrics", k)) for k in metric_keys]))
    out.append(("Table 1: baselines", "Raw, each expert alone, and the uniform average (no routing).",
                ["Method", "N@5", "N@10", "Top1", "R@1", "R@3"], rows, None))
    solvers = list(data["coverage"]["solvers"])
    rows = [("Raw", [_cell(data, ("coverage", "raw", "ndcg@10")) for _ in solvers] + ["<td>—</td>" for _ in solvers])]
    for space, label in (("single", "Raw + Single Expert"), ("unrestricted", f"Raw + {len(E)} Experts")):
        cells = [_cell(data, ("coverage", "solvers", s, space, "ndcg@10")) for s in solvers]
        cells += [_cell(data, ("coverage", "solvers", s, "coverage"), percent=True) if space == "single"
                  else f"<td>{pct(1.0)}</td>" for s in solvers]
        rows.append((label, cells))
    out.append(("Table 4: gain coverage", "Oracle NDCG@10 of each action space and the share of the unrestricted "
                "gain over Raw that the single-expert space keeps (paper Eq. 17).",
                ["Action space"] + [f"NDCG@10 ({s})" for s in solvers] + [f"gain coverage, % ({s})" for s in solvers],
                rows, "coverage"))
    r = data["removal"]
    rows = [(e, [_cell(data, ("removal", space, "leave_one_out", e)) for space in ("unrestricted", "single")])
            for e in E]
    rows.append(("(none removed)", [_cell(data, ("removal", space, "full")) for space in ("unrestricted", "single")]))
    intro = (f"Exact oracle's mean NDCG@10 with every expert but one. All experts: unrestricted "
             f"{fmt(r['unrestricted']['full'])}, single {fmt(r['single']['full'])}; Raw alone "
             f"{fmt(r['unrestricted']['raw'])}" + (f" (from the earlier run {pathlib.Path(r['from']).name})."
                                                 if r.get("from") else "."))
    out.append(("Expert removal: leave one out", intro, ["Expert removed", "NDCG@10 (unrestricted)",
                                                         "NDCG@10 (single)"], rows, None))
    rows = []
    for i in range(len(E)):
        cells = []
        for space in ("unrestricted", "single"):
            cells += [f"<td>{html.escape(r[space]['backward'][i]['removed'])}</td>",
                      _cell(data, ("removal", space, "backward", i, "ndcg@10")),
                      f"<td>{html.escape(r[space]['forward'][i]['added'])}</td>",
                      _cell(data, ("removal", space, "forward", i, "ndcg@10"))]
        rows.append((str(i + 1), cells))
    out.append(("Expert removal: greedy curves", "Step i of backward elimination removes the expert whose removal "
                "costs least (NDCG@10 after the step); step i of forward selection adds the most useful one, from "
                "Raw alone.",
                ["Step"] + [f"{h} ({sp})" for sp in ("unrestricted", "single")
                            for h in ("backward: removed", "NDCG@10 after", "forward: added", "NDCG@10 after")],
                rows, "removal"))
    sh = data["shapley"]
    rows = []
    for e in sorted(sh["values"], key=lambda e: -sh["values"][e]):
        cells = [_cell(data, ("shapley", "values", e))]
        if sh.get("ci"):
            cells += [_cell(data, ("shapley", "ci", e, 0)), _cell(data, ("shapley", "ci", e, 1))]
        rows.append((e, cells))
    intro = (f"Game v(S) = oracle NDCG@10 (unrestricted) with the experts S; v(all) {fmt(sh['v_all'])}, v(Raw) "
             f"{fmt(sh['v_raw'])}; the values sum to v(all) - v(Raw). Method: {sh['method']}"
             + (f", {sh['n_permutations']} sampled orders with 95% intervals" if sh.get("n_permutations") else "")
             + ".")
    out.append(("Shapley values of the experts", intro,
                ["Expert", "Shapley value"] + (["95% low", "95% high"] if sh.get("ci") else []), rows, "shapley"))
    comp = data["complementarity"]
    rows = []
    for e in E:
        cells = []
        for s in comp:
            cells += [_cell(data, ("complementarity", s, "per_expert", e, k)) for k in ("events", "harmful_alone", "rescued")]
        rows.append((e, cells))
    rows.append(("all", [c for s in comp for c in
                         [_cell(data, ("complementarity", s, k)) for k in ("events", "harmful_alone", "rescued")]]))
    rows.append(("rate", [c for s in comp for c in ["<td></td>", "<td></td>", _cell(data, ("complementarity", s, "rate"))]]))
    out.append(("Complementary rescue", f"Events (candidate, expert) with W >= {data['min_weight']:g}; harmful alone: "
                "the expert alone at its weight ranks worse than Raw; rescued: harmful alone, and the combination "
                "without it ranks worse than with it.",
                ["Expert"] + [f"{h} ({s})" for s in comp for h in ("events", "harmful alone", "rescued")],
                rows, "complementarity"))
    use = data["expert_use"]
    rows = [(e, [_cell(data, ("expert_use", s, "share_used", e), percent=True) for s in use]) for e in E]
    rows.append(("none (rho* = 0, Raw kept)", [_cell(data, ("expert_use", s, "rho_zero_share"), percent=True)
                                               for s in use]))
    means = ", ".join(f"{fmt(use[s]['rho_mean'], 3)} ({s})" for s in use)
    out.append(("Expert use and rho* in the targets", "Share of the candidates whose unrestricted target gives the "
                f"expert a weight of at least {data['min_weight']:g}; mean rho* {means}.",
                ["Expert"] + [f"candidates using it, % ({s})" for s in use], rows, "use"))
    out.append(("Fig. 7 view", "Change in text-image cosine relative to Raw under each expert alone (red: the "
                "expert raises the candidate's score, blue: lowers it), for the "
                f"{FIG7_CANDIDATES} best candidates (by IoU) of the first {len(data['fig7'])} scored samples.",
                None, None, "fig7"))
    return out


_CSS = """body{font-family:system-ui,sans-serif;max-width:1250px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.6em 0;font-size:0.85em}th,td{border:1px solid #ccc;padding:3px 7px}
td{text-align:right;font-variant-numeric:tabular-nums}th{background:#f3f3f3;text-align:left}
img{max-width:100%;border:1px solid #eee}code{background:#f6f6f6;padding:1px 4px}
.summary{font-size:1.05em;background:#f5f8fc;border-left:4px solid #4c72b0;padding:0.6em 0.9em}
.meta{color:#555}dt{font-weight:600;margin-top:0.4em}dd{margin-left:1.5em}td.text{text-align:left}
details{margin:1.5em 0}summary{cursor:pointer;font-weight:600}"""


def _details(data):
    """The run's counters and timings (label, value), for the page's details section."""
    r, sh = data["removal"], data["shapley"]
    rows = [("cache", data["cache"]), ("split", data["split"])]
    for space in ("unrestricted", "single"):
        rows += [(f"removal ({space}): subsets solved", r[space].get("subsets_solved")),
                 (f"removal ({space}): interval solves", r[space].get("interval_solves")),
                 (f"removal ({space}): search solves", r[space].get("search_solves"))]
    if r.get("from"):
        rows.append(("removal taken from", r["from"]))
    rows += [("Shapley: method chosen", f"{sh['method']} ({sh.get('choice', '')})"),
             ("Shapley: subsets solved", sh.get("subsets_solved"))]
    if sh.get("subsets_shared"):
        rows.append(("Shapley: subsets known from the removal curves", sh["subsets_shared"]))
    rows.append(("Shapley: seconds", f"{sh['seconds']:.1f}"))
    rows += [(f"seconds: {k}", f"{v:.1f}") for k, v in data.get("timings", {}).items()]
    return [(k, "—" if v is None else str(v)) for k, v in rows]


def _page(data, images, command, *, when=None):
    """The HTML page and its Markdown twin: header, summary, glossary, the sections, the run's details."""
    from qmsr_oracle import __version__

    when = when or time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    cache = pathlib.Path(data["cache"]).name
    head = (f"qmsr-oracle {__version__}, {when}. Cache {cache}, split {data['split']}.")
    lines = summary(data)["text"]
    parts = [f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>qmsr-oracle report</title>"
             f"<style>{_CSS}</style></head><body>",
             "<h1>qmsr-oracle: the action space, analysed</h1>",
             f"<p class=\"meta\">{html.escape(head)} Made by <code>{html.escape(command)}</code>.</p>",
             "<h2>Summary</h2>", '<p class="summary">' + " ".join(html.escape(s) for s in lines) + "</p>"]
    md = ["# qmsr-oracle: the action space, analysed", "", f"{head} Made by `{command}`.", "", "## Summary", "",
          " ".join(lines)]
    for title, intro, table_head, rows, img in _sections(data):
        parts += [f"<h2>{html.escape(title)}</h2>", f"<p>{html.escape(intro)}</p>"]
        md += ["", f"## {title}", "", intro]
        if table_head is not None:
            parts.append(html_table(table_head, rows))
            md += ["", md_table(table_head, rows)]
        if img is not None:
            b64 = base64.b64encode(images[img]).decode()
            parts.append(f'<p><img alt="{html.escape(title)}" src="data:image/png;base64,{b64}"></p>')
            md += ["", f"![{title}]({img}.png)"]
    parts += ["<h2>Glossary</h2>", "<dl>"] + [f"<dt>{html.escape(k)}</dt><dd>{html.escape(v)}</dd>"
                                              for k, v in GLOSSARY] + ["</dl>"]
    md += ["", "## Glossary", ""] + [f"- **{k}**: {v}" for k, v in GLOSSARY]
    details = _details(data)
    parts += ["<details><summary>Run details (counters and timings)</summary>", "<table>"]
    parts += [f"<tr><th>{html.escape(k)}</th><td class=\"text\">{html.escape(v)}</td></tr>" for k, v in details]
    parts += ["</table></details>"]
    md += ["", "## Run details", "", "| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in details]
    parts.append(_CHECK_IMAGES + "</body></html>")
    return "\n".join(parts) + "\n", "\n".join(md) + "\n"


def full_report(stats, cache, out_dir, *, split="test", execution=None, progress=False, shapley_budget=900.0,
                shapley_permutations=None, solvers=("exact", "surrogate"), min_weight=0.05,
                command="qmsr-oracle report all", log=None, removal_from=None, coverage_from=None,
                surrogate=None) -> dict:
    """Write ``report.html`` (self-contained), ``report.md``, ``report.json`` and the PNGs to ``out_dir``.

    The Shapley values play the removal analysis' ``unrestricted`` game (its
    subsets are not solved twice): ``auto`` within ``shapley_budget``
    seconds, or exactly ``shapley_permutations`` sampled orders.

    ``removal_from`` / ``coverage_from``: the JSON of an earlier ``analyze
    removal --out`` / ``report coverage --out`` run on the same cache and
    split (checked: cache, split, exact solver and every expert, solvers;
    the removal's v(all) and v(Raw) must equal this oracle's bit for bit),
    used instead of computing the section again; the removal's subsets are
    then known values of the Shapley game.

    Returns
    -------
    dict
        Paths: ``html``, ``markdown``, ``json``, and one per image.
    """
    log = log or (lambda line: None)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = clean_json(_collect(stats, cache, out_dir, split=split, execution=execution, progress=progress,
                               shapley_budget=shapley_budget, shapley_permutations=shapley_permutations,
                               solvers=tuple(solvers), min_weight=min_weight, log=log, removal_from=removal_from,
                               coverage_from=coverage_from, surrogate=surrogate))
    data["summary"] = clean_json(summary(data))
    images = {"coverage": (out_dir / "coverage.png").read_bytes(), "removal": _plot_removal(data),
              "shapley": _plot_shapley(data), "complementarity": _plot_complementarity(data), "use": _plot_use(data),
              "fig7": _plot_fig7(data)}
    page, md = _page(data, images, command)
    paths = {"html": out_dir / "report.html", "markdown": out_dir / "report.md", "json": out_dir / "report.json"}
    for name, blob in images.items():
        if name != "coverage":
            write_bytes(out_dir / f"{name}.png", blob)
        paths[name] = out_dir / f"{name}.png"
    write_text(paths["json"], json.dumps(data, indent=2) + "\n")
    write_text(paths["markdown"], md)
    write_text(paths["html"], page)
    return paths
