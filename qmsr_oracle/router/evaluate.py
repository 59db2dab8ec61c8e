"""Table 1 for a trained router: Raw, best fixed expert, Uniform and the router.

The router's hard actions (Eq. 6-8: ``e_c = argmax p_c``, ``rho_c`` set to 0
below the validation-calibrated ``tau_rho``) are scored in float64 from the
statistics by the function that scores the baselines, and ranked with the
same metrics (:func:`qmsr_oracle.metrics.evaluate`). The share of the
oracle's gain the router captures is

.. math::

    \\frac{\\mathrm{NDCG@10}_{router} - \\mathrm{NDCG@10}_{Raw}}
         {\\mathrm{NDCG@10}_{exact\\ unrestricted} - \\mathrm{NDCG@10}_{Raw}}

(the paper's student: (0.5786 - 0.4655) / (0.7548 - 0.4655) = 39 %).

Any router variant is evaluated the same way (the ``analysis`` router's
actions mix the experts by its soft preference, no Top-1).

Unseen categories (paper Table 2, issue 11 §2): on a category-disjoint cache
(``synth --split-mode category-disjoint``: no train or val sample carries one
of the eight held-out labels, :data:`qmsr_oracle.synth.HELD_OUT`), the test
split divides into *seen* samples (label seen in training) and *unseen* ones
(held-out label). ``by_category=True`` reports every Table 1 row on each
part, the best fixed expert chosen on the seen validation samples (not on
test). Each sample's metrics depend on that sample alone, so a part's metric
is the mean of the per-sample values over its scored samples.
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass

import numpy as np

from qmsr_oracle import metrics
from qmsr_oracle.stats import STATS_FORMAT, Stats, file_format, load_stats
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.router.data import held_out_samples, load_split, sample_labels
from qmsr_oracle.router.io import load_router
from qmsr_oracle.router.model import one_thread
from qmsr_oracle.router.train import routed_scores
from qmsr_oracle.router.variants import DEFAULT_VARIANT, VARIANTS
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.synth.labels import HELD_OUT

__all__ = ["RouterEvaluation", "evaluate_router", "oracle_gain_share", "category_parts", "router_split",
           "paired_difference", "PAIRED_KEYS"]

#: The paired differences ``evaluate`` reports (router minus each baseline, NDCG@10 per sample).
PAIRED_KEYS = ("router-raw", "router-uniform", "router-best_fixed")

METRIC_KEYS = ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")


def paired_difference(a, b) -> dict:
    """Mean and paired standard error of ``a - b`` over the samples both score (NaN: unscored).

    ``se`` is ``std(a - b, ddof=1) / sqrt(n)`` (NaN for fewer than two samples).

    >>> d = paired_difference(np.array([0.5, 0.7, np.nan]), np.array([0.4, 0.4, 0.1]))
    >>> d["n"], round(d["mean"], 3), round(d["se"], 3)
    (2, 0.2, 0.1)
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    d = (a - b)[np.isfinite(a) & np.isfinite(b)]
    n = int(d.size)
    mean = float(d.mean()) if n else math.nan
    se = float(d.std(ddof=1) / math.sqrt(n)) if n >= 2 else math.nan
    return {"mean": mean, "se": se, "n": n}


def oracle_gain_share(router: float, raw: float, oracle: float) -> float:
    """(router - Raw) / (oracle - Raw); NaN when the oracle gains nothing.

    >>> round(oracle_gain_share(0.5786, 0.4655, 0.7548), 2)
    0.39
    """
    gain = oracle - raw
    return float("nan") if not gain > 0 else (router - raw) / gain


@dataclass(frozen=True, eq=False)
class RouterEvaluation:
    """Result of :func:`evaluate_router`.

    Attributes
    ----------
    split : str
    n_samples, n_scored : int
    rows : dict
        ``router``, ``raw``, ``best_fixed`` (plus ``name``), ``uniform``,
        ``oracle`` (exact unrestricted): each a dict of the five metrics.
    oracle_gain_share : float
    expert_use : dict of str to int
        How many candidates the router sends to each expert (rho >= tau_rho).
    raw_share : float
        Share of candidates kept at Raw (rho below tau_rho).
    tau_rho : float
    paired : dict
        ``router-raw``, ``router-uniform``, ``router-best_fixed``: the mean
        NDCG@10 difference over the scored samples, its paired standard error
        and ``n`` (:func:`paired_difference`).
    baseline_experts : tuple of str
        The experts of Uniform, best fixed and the oracle: the router's.
    restricted : bool
        True when the cache has experts the router does not route (left out
        of every row).
    """

    split: str
    n_samples: int
    n_scored: int
    rows: dict
    oracle_gain_share: float
    expert_use: dict
    raw_share: float
    tau_rho: float
    variant: str = DEFAULT_VARIANT
    by_category: dict | None = None
    paired: dict | None = None
    baseline_experts: tuple = ()
    restricted: bool = False

    @classmethod
    def from_json(cls, obj: dict) -> "RouterEvaluation":
        """Rebuild from the object of :meth:`as_json` (``evaluate --json``), e.g. to print its table again."""
        parts = None
        if "seen" in obj:
            parts = {"seen": obj["seen"], "unseen": obj["unseen"], "best_fixed_chosen_on": obj.get("best_fixed_chosen_on")}
        return cls(split=obj["split"], n_samples=obj["n_samples"], n_scored=obj["n_scored"],
                   rows={k: obj[k] for k in ("router", "raw", "best_fixed", "uniform", "oracle")},
                   oracle_gain_share=obj["oracle_gain_share"], expert_use=obj["expert_use"],
                   raw_share=obj["raw_share"], tau_rho=obj["tau_rho"], variant=obj.get("variant", DEFAULT_VARIANT),
                   by_category=parts, paired=obj.get("paired"), baseline_experts=tuple(obj.get("baseline_experts", ())),
                   restricted=bool(obj.get("restricted", False)))

    def as_json(self) -> dict:
        """The ``--json`` object of ``qmsr-oracle evaluate`` (contract keys first)."""
        out = {k: dict(self.rows[k]) for k in ("router", "raw", "best_fixed", "uniform")}
        out["oracle_gain_share"] = self.oracle_gain_share
        out["oracle"] = dict(self.rows["oracle"])
        out.update(split=self.split, n_samples=self.n_samples, n_scored=self.n_scored,
                   expert_use=dict(self.expert_use), raw_share=self.raw_share, tau_rho=self.tau_rho,
                   variant=self.variant)
        if self.paired is not None:
            out["paired"] = {k: dict(v) for k, v in self.paired.items()}
        out.update(baseline_experts=list(self.baseline_experts), restricted=self.restricted)
        if self.by_category is not None:
            for part in ("seen", "unseen"):
                out[part] = {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.by_category[part].items()}
            out["best_fixed_chosen_on"] = self.by_category["best_fixed_chosen_on"]
        return out


def category_parts(stats, router, samples, split):
    """(seen, unseen) bool masks over the test ``samples``; ValueError unless the cache is category-disjoint."""
    where = stats.cache_path or "the cache"
    if split != "test":
        raise ValueError(f"`--by-category-split` reports the test split (seen and unseen labels); found `--split {split}`")
    fit = np.concatenate([stats.select("train"), stats.select("val")])
    held = held_out_samples(stats, fit)
    if held.any():
        r = int(np.flatnonzero(held)[0])
        raise ValueError(f"`--by-category-split`: {where} is not category-disjoint: {int(held.sum())} train/val samples "
                         f"carry a held-out label (sample {fit[r]}: `{sample_labels(stats, fit[r:r + 1])[0]}`); "
                         "make it with `synth --split-mode category-disjoint`")
    unseen = held_out_samples(stats, samples)
    if not unseen.any():
        raise ValueError(f"`--by-category-split`: {where} is not category-disjoint: no test sample has a held-out "
                         f"label ({', '.join(HELD_OUT)}); make it with `synth --split-mode category-disjoint`")
    if unseen.all():
        raise ValueError(f"`--by-category-split`: every test sample of {where} has a held-out label; no seen-test part")
    n_leak = int(router.meta.get("targets", {}).get("n_held_out", 0) or 0)
    if n_leak:
        raise ValueError(f"`--router` was trained on {n_leak} samples with a held-out label; its unseen-test "
                         "numbers would not be unseen (train it on a category-disjoint cache)")
    return ~unseen, unseen


def _part_metrics(per_sample: dict, part: np.ndarray) -> tuple[dict, int]:
    """Means over the scored samples of ``part`` of per-sample metrics (NaN = unscored)."""
    keep = part & np.isfinite(per_sample["ndcg@10"])
    n = int(keep.sum())
    return {k: (float(per_sample[k][keep].mean()) if n else math.nan) for k in METRIC_KEYS}, n


def _by_category(stats, router, samples, split, per_sample_rows, experts):
    seen, unseen = category_parts(stats, router, samples, split)
    val = stats.select("val")
    val = val[~held_out_samples(stats, val)]
    if val.size == 0:
        raise ValueError("`--by-category-split`: the cache has no seen val samples to choose the best fixed expert on")
    on_val = {e: solve_space(stats, parse_space(f"fixed:{e}", stats.experts), samples=val).summary.metrics["ndcg@10"]
              for e in experts}
    best = max(on_val, key=lambda e: (on_val[e], e))
    out = {"best_fixed_chosen_on": {"split": "val", "labels": "seen", "n_samples": int(val.size),
                                    "ndcg@10": {e: float(v) for e, v in on_val.items()}}}
    for name, part in (("seen", seen), ("unseen", unseen)):
        rows = {}
        for key in ("router", "raw", "uniform", "oracle"):
            rows[key], n_scored = _part_metrics(per_sample_rows[key], part)
        rows["best_fixed"] = dict(_part_metrics(per_sample_rows[f"fixed:{best}"], part)[0], name=best)
        rows["oracle_gain_share"] = oracle_gain_share(rows["router"]["ndcg@10"], rows["raw"]["ndcg@10"],
                                                      rows["oracle"]["ndcg@10"])
        rows.update(n_samples=int(part.sum()), n_scored=n_scored)
        out[name] = rows
    return out



def router_split(router, cache, split, *, cache_path=None, progress=False):
    """The statistics, ``split``'s sample rows, the router's expert columns and its loaded data.

    ``cache`` is a feature cache, a statistics file or a :class:`Stats`; the Raw and text features
    are read from the feature cache (``cache_path``, or ``cache`` itself when it is one). Refuses,
    in one line, a cache lacking the router's experts, an empty split, or another D.
    """
    stats = cache if isinstance(cache, Stats) else load_stats(cache, progress=progress)
    if cache_path is None and not isinstance(cache, Stats) and file_format(cache) != STATS_FORMAT:
        cache_path = pathlib.Path(cache)
    experts = tuple(router.meta["experts"])
    missing = [e for e in experts if e not in stats.experts]
    if missing:
        raise ValueError(f"`--router` routes experts the cache lacks: {', '.join(missing)} "
                         f"(cache experts: {', '.join(stats.experts)})")
    samples = stats.select(split)
    if samples.size == 0:
        raise ValueError(f"`--split` {split}: the cache has no `{split}` samples")
    cols = np.array([0] + [stats.experts.index(e) + 1 for e in experts], dtype=np.int64)
    data = load_split(stats, samples, cols=cols, cache_path=cache_path)
    if data.raw.shape[1] != router.config.dim:
        raise ValueError(f"`--router` expects D = {router.config.dim} features; the cache has D = {data.raw.shape[1]}")
    return stats, samples, cols, data

def evaluate_router(cache, router, *, split="test", progress=False, cache_path=None,
                    by_category=False) -> RouterEvaluation:
    """Score ``router`` on ``split`` of ``cache`` against the fixed baselines and the oracle.

    Parameters
    ----------
    cache : path or Stats
        Any cache with the router's experts (or its statistics file).
    router : Router or path
        A loaded router (with ``meta``) or a router folder.
    split : {"test", "val", "train", "all"}
    by_category : bool
        Also report seen-test and unseen-test (Table 2; ``split`` must be
        ``test`` and the cache category-disjoint, else ``ValueError``).
    """
    if split not in ("test", "val", "train", "all"):
        raise ValueError(f"`--split` must be one of test, train, val, all; found `{split}`")
    if not hasattr(router, "meta"):
        router = load_router(router)
    stats, samples, cols, data = router_split(router, cache, split, cache_path=cache_path, progress=progress)
    experts = tuple(router.meta["experts"])
    if by_category:
        category_parts(stats, router, samples, split)          # refuse early, before any solve
    tau = float(router.meta["tau_rho"])
    with one_thread():                                           # the same numbers whatever the cores
        scores, iou, q, rho = routed_scores(router, data, tau)
    expert = q.argmax(axis=1) if q.size else np.zeros(0, dtype=np.int64)
    summary = metrics.evaluate(scores, iou, data.pair_offsets)
    rows = {"router": dict(summary.metrics)}
    # every row of the same samples, and the baselines and the oracle over the router's experts only
    restricted = set(experts) != set(stats.experts)
    sub = experts if restricted else None
    runs = {name: solve_space(stats, parse_space(name, stats.experts, experts=sub), samples=samples).summary
            for name in ["raw", "uniform"] + [f"fixed:{e}" for e in stats.experts if e in experts]}
    rows["raw"] = dict(runs["raw"].metrics)
    rows["uniform"] = dict(runs["uniform"].metrics)
    best = max((n for n in runs if n.startswith("fixed:")), key=lambda n: (runs[n].metrics["ndcg@10"], n))
    rows["best_fixed"] = dict(runs[best].metrics, name=best.removeprefix("fixed:"))
    oracle = solve_space(stats, parse_space("unrestricted", stats.experts, experts=sub), solver="exact",
                         samples=samples, progress=progress)
    rows["oracle"] = dict(oracle.summary.metrics)
    kept = rho >= tau if tau > 0 else rho > 0
    use = np.bincount(expert[kept], minlength=len(experts))
    share = oracle_gain_share(rows["router"]["ndcg@10"], rows["raw"]["ndcg@10"], rows["oracle"]["ndcg@10"])
    parts = None
    if by_category:
        per_sample = {"router": summary.per_sample, "oracle": oracle.summary.per_sample,
                      **{n: r.per_sample for n, r in runs.items()}}
        parts = _by_category(stats, router, samples, split, per_sample, experts)
    mine = summary.per_sample["ndcg@10"]
    paired = {"router-raw": paired_difference(mine, runs["raw"].per_sample["ndcg@10"]),
              "router-uniform": paired_difference(mine, runs["uniform"].per_sample["ndcg@10"]),
              "router-best_fixed": paired_difference(mine, runs[best].per_sample["ndcg@10"])}
    return RouterEvaluation(split=split, n_samples=summary.n_samples, n_scored=summary.n_scored, rows=rows,
                            oracle_gain_share=share, expert_use={e: int(c) for e, c in zip(experts, use)},
                            raw_share=float(1.0 - kept.mean()) if kept.size else math.nan, tau_rho=tau,
                            variant=router.config.variant, by_category=parts, paired=paired,
                            baseline_experts=tuple(e for e in stats.experts if e in experts), restricted=restricted)


def _variant_note(name: str) -> str:
    """After the expert use: which variant, unless the default, and what its "use" means for a soft one."""
    if name == DEFAULT_VARIANT:
        return ""
    soft = name in VARIANTS and VARIANTS[name].soft
    return f" (variant {name}" + (": argmax of its soft preference)" if soft else ")")


def restriction_line(ev: RouterEvaluation) -> str:
    """The one line saying the baselines and the oracle use the router's experts only."""
    return (f"Uniform, best fixed and the oracle use the router's {len(ev.baseline_experts)} experts only "
            f"({', '.join(ev.baseline_experts)}), not every expert of the cache")


def format_table(ev: RouterEvaluation) -> str:
    """Table 1 as text (N@5, N@10, Top1, R@1, R@3), the gain share and the expert use."""
    head = f"{'Method':<28}" + "".join(f"{h:>8}" for h in ("N@5", "N@10", "Top1", "R@1", "R@3"))
    lines = [f"split {ev.split}: {ev.n_samples} samples ({ev.n_scored} scored)"]
    if ev.restricted:
        lines.append(restriction_line(ev))
    lines.append(head)
    labels = [("raw", "Raw"), ("best_fixed", f"{ev.rows['best_fixed']['name']} (best fixed)"),
              ("uniform", "Uniform"), ("router", "Router (ours)"), ("oracle", "Oracle (exact unrestricted)")]
    for key, label in labels:
        m = ev.rows[key]
        lines.append(f"{label:<28}" + "".join(f"{m[k]:>8.4f}" for k in METRIC_KEYS))
    lines.append(f"oracle gain share (router - Raw) / (oracle - Raw): {ev.oracle_gain_share:.1%}")
    if ev.paired:
        names = {"router-raw": "Raw", "router-uniform": "Uniform",
                 "router-best_fixed": f"{ev.rows['best_fixed']['name']} (best fixed)"}
        lines.append("router - baseline, NDCG@10 (mean +- paired SE over the scored samples): " + "; ".join(
            f"{names[k]} {ev.paired[k]['mean']:+.4f} +- {ev.paired[k]['se']:.4f}" for k in PAIRED_KEYS if k in ev.paired))
    total = sum(ev.expert_use.values())
    use = ", ".join(f"{e} {c} ({c / total:.1%})" if total else f"{e} 0" for e, c in ev.expert_use.items())
    if ev.tau_rho > 1.0:
        lines.append(f"kept at Raw: {ev.raw_share:.1%} (tau_rho = {ev.tau_rho:g}: Raw everywhere won on validation)"
                     + _variant_note(ev.variant))
    else:
        lines.append(f"kept at Raw (rho < tau_rho = {ev.tau_rho:g}): {ev.raw_share:.1%}; expert use of the others: "
                     f"{use}" + _variant_note(ev.variant))
    if ev.by_category is not None:
        lines.append("")
        lines.append(f"Table 2, unseen categories (best fixed chosen on the seen val split: "
                     f"{ev.by_category['seen']['best_fixed']['name']})")
        for part in ("seen", "unseen"):
            p = ev.by_category[part]
            lines.append(f"{part}-test: {p['n_samples']} samples ({p['n_scored']} scored)")
            lines.append(head)
            for key, label in labels:
                if key == "best_fixed":
                    label = f"{p['best_fixed']['name']} (best fixed)"
                lines.append(f"{label:<28}" + "".join(f"{p[key][k]:>8.4f}" for k in METRIC_KEYS))
            lines.append(f"oracle gain share: {p['oracle_gain_share']:.1%}")
    return "\n".join(lines)
