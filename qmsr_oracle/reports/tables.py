"""Table 1 baselines and Table 4 gain coverage (Markdown, JSON, PNG).

* :func:`baselines_report` — the paper's Table 1 rows that need no routing:
  Raw, every fixed expert, Uniform (N@5, N@10, Top1, R@1, R@3).
* :func:`coverage_report` — the paper's Table 4 (Raw, Raw + Single Expert,
  Raw + all experts, gain coverage
  ``(single - raw) / (unrestricted - raw)``, Eq. 17) for each solver,
  the per-sample distribution of NDCG@10 per space (PNG), and the
  breakdown per source data set.
"""

from __future__ import annotations

import math
import pathlib
import time

import numpy as np

from qmsr_oracle.stats import load_stats
from qmsr_oracle.oracle import SEPARATION_TOL, SOLVERS, solve_space
from qmsr_oracle.reports._render import METRIC_HEAD, METRIC_KEYS, fmt, pct, pyplot, write_report
from qmsr_oracle.spaces import parse_space

__all__ = ["baselines_report", "coverage_report", "gain_coverage", "solvers_iv", "COVERAGE_DEFINITION"]


def gain_coverage(raw: float, single: float, unrestricted: float) -> float:
    """Share of the unrestricted gain over Raw that the single space keeps (paper Eq. 17).

    >>> round(gain_coverage(0.46548, 0.74982, 0.75482), 3)
    0.983
    """
    gain = unrestricted - raw
    return float("nan") if gain <= 0 else (single - raw) / gain


COVERAGE_DEFINITION = ("Gain coverage (paper Eq. 17) = (single − Raw) / (unrestricted − Raw): the share of "
                       "the NDCG@10 gain over Raw of the unrestricted space (Raw + all experts) that the single "
                       "space (Raw + one expert per candidate) keeps; — where Raw already reaches the "
                       "unrestricted value (no gain to cover).")


def solvers_iv(solvers) -> list[str]:
    """The ``--solvers`` list: comma-separated (or a sequence), known, each once, at least one."""
    names = [s.strip() for s in solvers.split(",")] if isinstance(solvers, str) else [str(s).strip() for s in solvers]
    names = [s for s in names if s]
    if not names:
        raise ValueError(f"`--solvers`: empty list {solvers!r}; give one or more of {', '.join(sorted(SOLVERS))}")
    unknown = [s for s in names if s not in SOLVERS]
    if unknown:
        raise ValueError(f"`--solvers`: unknown solver `{unknown[0]}`; choose from {', '.join(sorted(SOLVERS))}")
    if len(set(names)) != len(names):
        raise ValueError(f"`--solvers`: `{next(s for s in names if names.count(s) > 1)}` is listed twice")
    return names


def _stats_iv(cache, split, progress):
    """Statistics of ``cache`` with at least one sample in ``split``."""
    if split not in ("test", "train", "val", "all"):
        raise ValueError(f"`--split` must be one of test, train, val, all; found `{split}`")
    stats = load_stats(cache, split=split, progress=progress)  # only the split's rows are read
    if stats.select(split).size == 0:
        raise ValueError(f"`--split`: split '{split}' has no samples in {cache}")
    return stats


def baselines_report(cache, out_dir, *, split="test", execution=None, progress=False) -> dict:
    """Write ``baselines.md`` / ``baselines.json`` (Table 1's fixed rows)."""
    stats = _stats_iv(cache, split, progress)
    names = ["raw"] + [f"fixed:{e}" for e in stats.experts] + ["uniform"]
    rows = []
    for name in names:
        run = solve_space(stats, parse_space(name, stats.experts), split=split)
        rows.append({"space": name, "metrics": dict(run.summary.metrics),
                     "n_samples": run.summary.n_samples, "n_scored": run.summary.n_scored})
    raw10 = rows[0]["metrics"]["ndcg@10"]
    lines = [f"# Baselines (Table 1 rows), split `{split}`", "",
             f"Cache: `{cache}`; {rows[0]['n_samples']} samples, {rows[0]['n_scored']} scored.", "",
             "| Method | " + " | ".join(METRIC_HEAD) + " | N@10 vs Raw |",
             "|---|" + "---|" * (len(METRIC_HEAD) + 1)]
    for r in rows:
        m = r["metrics"]
        label = {"raw": "Raw", "uniform": f"Uniform-{stats.K}"}.get(r["space"], r["space"].removeprefix("fixed:"))
        rel = (m["ndcg@10"] / raw10 - 1) * 100 if raw10 else float("nan")
        rel_text = f"{rel:+.2f}%" if math.isfinite(rel) else "—"
        lines.append(f"| {label} | " + " | ".join(fmt(m[k]) for k in METRIC_KEYS) + f" | {rel_text} |")
    fixed = rows[1:-1]
    best = max(fixed, key=lambda r: r["metrics"]["ndcg@10"])
    lines += ["", f"Best fixed expert: {best['space'].removeprefix('fixed:')} "
              f"({fmt(best['metrics']['ndcg@10'])} NDCG@10)."]
    data = {"split": split, "cache": str(cache), "rows": rows, "best_fixed": best["space"]}
    return write_report(pathlib.Path(out_dir), "baselines", "\n".join(lines) + "\n", data)


def _by_source(values: np.ndarray, sources: np.ndarray) -> dict:
    out = {}
    for src in sorted(set(sources.tolist())):
        v = values[(sources == src) & np.isfinite(values)]
        out[src or "(none)"] = float(v.mean()) if v.size else float("nan")
    return out


def coverage_report(cache, out_dir, *, solvers="exact", split="test", execution=None, progress=False,
                    surrogate=None) -> dict:
    """Write ``coverage.md`` / ``coverage.json`` / ``coverage.png`` (Table 4).

    ``surrogate``: the surrogate's options (``SurrogateOptions`` fields; None:
    its defaults), recorded in the JSON as ``surrogate_options``.
    """
    solvers = solvers_iv(solvers)
    stats = _stats_iv(cache, split, progress)
    out_dir = pathlib.Path(out_dir)
    raw = solve_space(stats, parse_space("raw", stats.experts), split=split)
    sources = stats.source[raw.samples]
    columns, per_sample, runs = {}, {"Raw": raw.ndcg}, {}
    for solver in solvers:
        col = {}
        for space in ("single", "unrestricted"):
            t0 = time.perf_counter()
            run = solve_space(stats, parse_space(space, stats.experts), solver=solver, split=split,
                              execution=execution, progress=progress,
                              **((surrogate or {}) if solver == "surrogate" else {}))
            runs[(solver, space)] = run
            col[space] = {"ndcg@10": run.summary.metrics["ndcg@10"], "bound@10": run.mean_bound,
                          "n_tight": run.n_tight, "n_degenerate": run.n_degenerate,
                          "n_certified": run.n_certified, "n_bounded": run.n_bounded, "mean_gap": run.mean_gap,
                          "seconds": time.perf_counter() - t0, "by_source": _by_source(run.ndcg, sources)}
            per_sample[f"{space} ({solver})"] = run.ndcg
        r = raw.summary.metrics["ndcg@10"]
        col["coverage"] = gain_coverage(r, col["single"]["ndcg@10"], col["unrestricted"]["ndcg@10"])
        columns[solver] = col
    if "exact" in columns and "surrogate" in columns:
        for space in ("single", "unrestricted"):
            ex, su = runs[("exact", space)], runs[("surrogate", space)]
            gap = ex.bound - su.ndcg
            ok = np.isfinite(gap)
            columns["surrogate"][space]["gap_mean"] = float(gap[ok].mean()) if ok.any() else float("nan")
            columns["surrogate"][space]["share_optimal"] = float(np.mean(gap[ok] <= 1e-9)) if ok.any() else float("nan")
            per_sample[f"gap {space}"] = gap
    raw10 = raw.summary.metrics["ndcg@10"]
    if "exact" in solvers:
        provenance = (f"Exact values are the NDCG@10 the exact oracle's weights realise: the certified optimum on every "
                      "certified sample (realised = proven bound), a lower bound on the bounded ones (counts below); "
                      "surrogate values are the NDCG@10 its weights realise, lower bounds on the optimum."
                      if "surrogate" in solvers else
                      "Exact values are the NDCG@10 the exact oracle's weights realise: the certified optimum on every "
                      "certified sample (realised = proven bound), a lower bound on the bounded ones (counts below).")
    else:
        provenance = ("Surrogate values are the NDCG@10 its weights realise: lower bounds on each space's optimum, "
                      "not certified (run `--solvers exact,surrogate` for the certified values and the gap).")
    lines = [f"# Gain coverage (Table 4), split `{split}`", "",
             f"Cache: `{cache}`; {raw.summary.n_samples} samples, {raw.summary.n_scored} scored. "
             f"Realised NDCG@10 re-scored from the statistics. {provenance}", "",
             COVERAGE_DEFINITION, "",
             "| Action space | " + " | ".join(f"NDCG@10 ({s})" for s in solvers) + " | "
             + " | ".join(f"Gain coverage ({s})" for s in solvers) + " |",
             "|---|" + "---|" * (2 * len(solvers))]
    lines.append("| Raw | " + " | ".join(fmt(raw10) for _ in solvers) + " | " + " | ".join("—" for _ in solvers) + " |")
    for space, label in (("single", "Raw + Single Expert"), ("unrestricted", f"Raw + {stats.K} Experts")):
        vals = [fmt(columns[s][space]["ndcg@10"]) for s in solvers]
        covs = [_coverage_cell(columns[s], space) for s in solvers]
        lines.append(f"| {label} | " + " | ".join(vals) + " | " + " | ".join(covs) + " |")
    lines += _solver_notes(columns, solvers)
    lines += ["", "## Per source", "", "| Source | Raw | " + " | ".join(f"{sp} ({s})" for s in solvers for sp in ("single", "unrestricted")) + " |",
              "|---|---|" + "---|" * (2 * len(solvers))]
    raw_src = _by_source(raw.ndcg, sources)
    for src, v in raw_src.items():
        cells = [fmt(columns[s][sp]["by_source"][src]) for s in solvers for sp in ("single", "unrestricted")]
        lines.append(f"| {src} | {fmt(v)} | " + " | ".join(cells) + " |")
    lines += ["", "![per-sample NDCG@10](coverage.png)"]
    data = {"split": split, "cache": str(cache), "raw": {"ndcg@10": raw10, "by_source": raw_src},
            "solvers": columns, "n_samples": raw.summary.n_samples, "n_scored": raw.summary.n_scored,
            "coverage_definition": COVERAGE_DEFINITION}
    if "surrogate" in solvers:
        from qmsr_oracle.targets import surrogate_attrs  # h5py: a targets module import, loaded here already

        data["surrogate_options"] = surrogate_attrs(surrogate or {}, json=True)
    fig = _figure(per_sample)
    try:
        return write_report(out_dir, "coverage", "\n".join(lines) + "\n", data, png=fig)
    finally:
        pyplot().close(fig)


def _coverage_cell(col: dict, space: str) -> str:
    """Gain coverage of one solver's column: "—" when there is no gain over Raw to cover."""
    cov = col["coverage"]
    if isinstance(cov, float) and math.isnan(cov):
        return "—"
    return f"{cov * 100:.1f}%" if space == "single" else "100%"


def _solver_notes(columns: dict, solvers) -> list[str]:
    """The paragraphs under the table: certificates, the surrogate's gap and its inversions."""
    lines = []
    for s in solvers:
        c = columns[s]
        if s == "exact":
            lines += ["", f"Exact: certified optimum single {fmt(c['single']['bound@10'])}, unrestricted "
                      f"{fmt(c['unrestricted']['bound@10'])} (means over the certified samples); certified / bounded "
                      f"samples: {c['single']['n_certified']} / {c['single']['n_bounded']} (single), "
                      f"{c['unrestricted']['n_certified']} / {c['unrestricted']['n_bounded']} (unrestricted)"
                      + "".join(f"; mean gap of the bounded {sp} samples {fmt(c[sp]['mean_gap'])}"
                                for sp in ("single", "unrestricted") if c[sp]["n_bounded"])
                      + f"; samples with separations below {SEPARATION_TOL:g}: "
                      f"{c['single']['n_tight']} (single), {c['unrestricted']['n_tight']} (unrestricted)."]
        if s == "surrogate":
            single, unres = c["single"]["ndcg@10"], c["unrestricted"]["ndcg@10"]
            if single > unres:
                lines += ["", f"Surrogate: its single value ({fmt(single)}) exceeds its unrestricted value "
                          f"({fmt(unres)}), so its coverage exceeds 100%. This is the surrogate's optimisation "
                          "gap: the unrestricted space contains the single one, so its optimum is at least as "
                          "high; the exact oracle never shows this."]
            if "gap_mean" in c["single"]:
                lines += ["", "Surrogate optimality gap to the exact bound: "
                          + "; ".join(f"{sp}: mean {fmt(c[sp]['gap_mean'])}, optimal on "
                                      f"{pct(c[sp]['share_optimal'])} of samples" for sp in ("single", "unrestricted"))]
    return lines


def _figure(per_sample: dict):
    """Per-sample NDCG@10 distributions (steps) and, with both solvers, the gap histogram (log counts)."""
    plt = pyplot()
    gaps = {k: v for k, v in per_sample.items() if k.startswith("gap")}
    dists = {k: v for k, v in per_sample.items() if not k.startswith("gap")}
    n = 2 if gaps else 1
    fig, axes = plt.subplots(1, n, figsize=(6.5 * n, 5.0), squeeze=False)
    ax = axes[0, 0]
    for name, v in dists.items():
        v = np.sort(v[np.isfinite(v)])
        if v.size:
            # empirical CDF: a step function, flat between sample values
            ax.step(np.concatenate([[v[0]], v]), np.arange(v.size + 1) / v.size, where="post",
                    label=f"{name} (mean {v.mean():.3f})")
    ax.set_xlabel("per-sample NDCG@10")
    ax.set_ylabel("share of scored samples ≤ x")
    ax.set_title("Distribution of NDCG@10 per action space")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0, -0.16), ncol=2, frameon=False)  # clear of the curves
    if gaps:
        ax = axes[0, 1]
        for name, v in gaps.items():
            v = v[np.isfinite(v)]
            ax.hist(v, bins=40, alpha=0.6, label=name, log=True)
        ax.set_yscale("log")
        ax.set_xlabel("exact bound − surrogate NDCG@10")
        ax.set_ylabel("samples (log scale)")
        ax.set_title("Surrogate optimality gap")
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0, -0.16), ncol=2, frameon=False)
    fig.tight_layout()
    return fig
