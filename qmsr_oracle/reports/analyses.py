"""The reports of ``analyze NAME``: Markdown from each analysis' JSON object.

Each writer takes the JSON object that ``analyze NAME --json`` prints and
the command that made it, and returns the Markdown that ``analyze NAME``
prints and writes as ``DIR/NAME.md`` beside ``DIR/NAME.json``
(:func:`write_analysis`). They are the ``report`` of the registry entries
(:data:`qmsr_oracle.analyses.ANALYSES`: removal, shapley, complementarity;
:data:`qmsr_oracle.router.studies.ROUTER_ANALYSES`: transfer, whose Table 3,
:func:`table3_markdown`, ``report router`` shows too).

A leaf of the package: formatting only, it imports no analysis (the
command line's ``--help`` lists the analyses through these writers).
"""

from __future__ import annotations

import json
import pathlib

from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.reports._render import fmt, pct, write_text

__all__ = ["removal_markdown", "shapley_markdown", "complementarity_markdown", "table3_markdown",
           "transfer_markdown", "write_analysis"]

PART_LABEL = {"rho": "ρ", "q": "q", "rho+q": "ρ+q"}
SETTING_LABEL = {"cross_mask": "Cross-mask", "cross_query": "Cross-query"}


#: The mark of a value that is a lower bound (its subset holds bounded samples).
_BOUNDED = "†"


def _mark(n_bounded) -> str:
    return _BOUNDED if n_bounded else ""


def removal_markdown(data: dict, *, command: str, experts=None) -> str:
    """Markdown tables of ``analyze removal``'s JSON object (``experts``: its rows, default ``data["experts"]``)."""
    experts = data["experts"] if experts is None else experts
    lines = ["# Expert removal", "", f"`{command}`"]
    for space, d in (("unrestricted", data), ("single", data.get("single"))):
        if d is None:
            continue
        lines += ["", f"## {space}", "", f"all experts: {fmt(d['full'])}; Raw alone: {fmt(d.get('raw'))}",
                  "", "| expert | without it | backward: removed | after | forward: added | after |",
                  "|---|---|---|---|---|---|"]
        loo_nb = d.get("leave_one_out_n_bounded") or {}
        for i, e in enumerate(experts):
            b, f = d["backward"][i], d["forward"][i]
            lines.append(f"| {e} | {fmt(d['leave_one_out'][e])}{_mark(loo_nb.get(e))} | {b['removed']} | "
                         f"{fmt(b['ndcg@10'])}{_mark(b.get('n_bounded'))} | "
                         f"{f['added']} | {fmt(f['ndcg@10'])}{_mark(f.get('n_bounded'))} |")
        marked = [n for n in [d.get("n_bounded"), *loo_nb.values(), *(b.get("n_bounded") for b in d["backward"]),
                              *(f.get("n_bounded") for f in d["forward"])] if n]
        if marked:
            lines.append(f"\n{_BOUNDED}: a lower bound, its subset holds samples the oracle did not certify "
                         f"(at most {max(marked)} here; the value takes the best weights realised over its subsets)"
                         + (f"; all experts: {d['n_bounded']} bounded" if d.get("n_bounded") else ""))
        lines.append(f"\n{d.get('subsets_solved')} subsets, {d.get('interval_solves')} interval solves, "
                     f"{d.get('search_solves')} search solves, {d.get('seconds', 0):.1f} s")
    return "\n".join(lines) + "\n"


def shapley_markdown(data: dict, *, command: str) -> str:
    """Markdown table of ``analyze shapley``'s JSON object (values by decreasing size, intervals if sampled)."""
    ci = data.get("ci")
    lines = ["# Shapley values of the experts", "", f"`{command}`", "",
             f"method: {data['method']} ({data.get('choice', '')})", "",
             f"v(all) = {fmt(data['v_all'])}, v(Raw) = {fmt(data['v_raw'])}; the values sum to "
             f"{fmt(sum(data['values'].values()))} (v(all) - v(Raw) = {fmt(data['v_all'] - data['v_raw'])})", "",
             "| expert | Shapley value |" + (" 95% interval |" if ci else ""),
             "|---|---|" + ("---|" if ci else "")]
    for e, v in sorted(data["values"].items(), key=lambda kv: -kv[1]):
        lines.append(f"| {e} | {fmt(v)} |" + (f" [{fmt(ci[e][0])}, {fmt(ci[e][1])}] |" if ci else ""))
    if data.get("bounded_subsets"):
        nb = data["bounded_subsets"]
        lines.append(f"\n{_BOUNDED} {len(nb)} subsets' values are lower bounds (at most {max(nb.values())} samples "
                     f"not certified); the values above are Shapley values of that lower-bound game")
    extra = f", {data['n_permutations']} permutations" if data.get("n_permutations") else ""
    lines.append(f"\n{data['subsets_solved']} subsets solved{extra}, {data['seconds']:.1f} s")
    return "\n".join(lines) + "\n"


def complementarity_markdown(data: dict, *, command: str) -> str:
    """Markdown table of ``analyze complementarity``'s JSON object (per expert: events, harmful alone, rescued)."""
    lines = ["# Complementary rescue", "", f"`{command}`", "",
             f"targets: {data['space']} ({data['solver']}); events with weight >= {data['min_weight']:g}", "",
             f"{data['events']} events, {data['harmful_alone']} harmful alone, {data['rescued']} rescued "
             f"(rate {fmt(data['rate'])})", "",
             "| expert | events | harmful alone | rescued | rate |", "|---|---|---|---|---|"]
    for e, d in data["per_expert"].items():
        rate = d["rescued"] / d["harmful_alone"] if d["harmful_alone"] else float("nan")
        lines.append(f"| {e} | {d['events']} | {d['harmful_alone']} | {d['rescued']} | {fmt(rate)} |")
    return "\n".join(lines) + "\n"


def _ci(ci, fmt) -> str:
    return "—" if ci is None or ci[0] is None else f"[{fmt(ci[0])}, {fmt(ci[1])}]"


def _loss(x) -> str:
    """A top-10 loss: a percentage with 2 decimals."""
    return pct(x, 2)


def table3_markdown(data: dict) -> list[str]:
    """Table 3 lines from ``analyze transfer``'s JSON object (ΔRank 3 decimals, losses in %)."""
    d3 = lambda x: fmt(x, 3)  # noqa: E731
    lines = ["| Setting | Transferred part | ΔRank | 95% CI | Top-10 loss | 95% CI | events | image groups |",
             "|---|---|---|---|---|---|---|---|"]
    for setting in ("cross_mask", "cross_query"):
        s = data[setting]
        for part in ("rho", "q", "rho+q"):
            p = s[part]
            lines.append(f"| {SETTING_LABEL[setting]} | {PART_LABEL[part]} | {d3(p['delta_rank'])} | "
                         f"{_ci(p['delta_rank_ci'], d3)} | {_loss(p['top10_loss'])} | {_ci(p['top10_loss_ci'], _loss)} | "
                         f"{s['events']} | {s['groups']} |")
    extra = []
    for setting in ("cross_mask", "cross_query"):
        s = data[setting]
        if s.get("mean_rho_change") is not None:
            extra.append(f"{SETTING_LABEL[setting]}: the donors' rho differs from the target's by "
                         f"{fmt(s['mean_rho_change'])} on average, their q by a total variation of "
                         f"{fmt(s['mean_q_change'])}")
    if "n_samples" in data:
        extra.append(f"{data['n_samples']} samples, {data['n_targets']} targets (IoU above the sample's median "
                     "positive IoU)")
    if "bootstrap" in data:
        extra.append(f"{data['bootstrap']} image-grouped bootstrap replicates (seed {data['seed']})")
    return lines + ([""] + ["; ".join(extra) + "."] if extra else [])


def transfer_markdown(data: dict, *, command: str) -> str:
    """The Markdown report of ``analyze transfer`` (Table 3 of its JSON object)."""
    return "\n".join(["# Routing transfer (Table 3)", "", f"`{command}`", ""] + table3_markdown(data)) + "\n"


def write_analysis(out_dir, name: str, data: dict, md: str) -> tuple[pathlib.Path, pathlib.Path]:
    """Write ``OUT/NAME.json`` (``data``, strict JSON) and ``OUT/NAME.md``; the folder is created only now."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = out_dir / f"{name}.json", out_dir / f"{name}.md"
    write_text(paths[0], json.dumps(clean_json(data), indent=2) + "\n")
    write_text(paths[1], md)
    return paths
