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
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass

import numpy as np

__all__ = ["RouterEvaluation", "evaluate_router", "oracle_gain_share"]

METRIC_KEYS = ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")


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
    """

    split: str
    n_samples: int
    n_scored: int
    rows: dict
    oracle_gain_share: float
    expert_use: dict
    raw_share: float
    tau_rho: float

    def as_json(self) -> dict:
        """The ``--json`` object of ``qmsr-oracle evaluate`` (contract keys first)."""
        out = {k: dict(self.rows[k]) for k in ("router", "raw", "best_fixed", "uniform")}
        out["oracle_gain_share"] = self.oracle_gain_share
        out["oracle"] = dict(self.rows["oracle"])
        out.update(split=self.split, n_samples=self.n_samples, n_scored=self.n_scored,
                   expert_use=dict(self.expert_use), raw_share=self.raw_share, tau_rho=self.tau_rho)
        return out


def evaluate_router(cache, router, *, split="test", progress=False, cache_path=None) -> RouterEvaluation:
    """Score ``router`` on ``split`` of ``cache`` against the fixed baselines and the oracle.

    Parameters
    ----------
    cache : path or Stats
        Any cache with the router's experts (or its statistics file).
    router : Router or path
        A loaded router (with ``meta``) or a router folder.
    split : {"test", "val", "train", "all"}
    """
    from qmsr_oracle import load_stats, metrics
    from qmsr_oracle._stats import STATS_FORMAT, Stats, file_format
    from qmsr_oracle.oracle import solve_space
    from qmsr_oracle.router.data import load_split
    from qmsr_oracle.router.io import load_router
    from qmsr_oracle.router.train import hard_scores, route_split
    from qmsr_oracle.spaces import parse_space

    if split not in ("test", "val", "train", "all"):
        raise ValueError(f"`--split` must be one of test, train, val, all; found `{split}`")
    if not hasattr(router, "meta"):
        router = load_router(router)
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
    tau = float(router.meta["tau_rho"])
    expert, rho = route_split(router, data)
    scores, iou = hard_scores(data, expert, rho, tau)
    summary = metrics.evaluate(scores, iou, data.pair_offsets)
    rows = {"router": dict(summary.metrics)}
    runs = {name: solve_space(stats, parse_space(name, stats.experts), split=split).summary
            for name in ["raw", "uniform"] + [f"fixed:{e}" for e in stats.experts]}
    rows["raw"] = dict(runs["raw"].metrics)
    rows["uniform"] = dict(runs["uniform"].metrics)
    best = max((n for n in runs if n.startswith("fixed:")), key=lambda n: (runs[n].metrics["ndcg@10"], n))
    rows["best_fixed"] = dict(runs[best].metrics, name=best.removeprefix("fixed:"))
    oracle = solve_space(stats, parse_space("unrestricted", stats.experts), solver="exact", split=split,
                         progress=progress)
    rows["oracle"] = dict(oracle.summary.metrics)
    kept = rho >= tau if tau > 0 else rho > 0
    use = np.bincount(expert[kept], minlength=len(experts))
    share = oracle_gain_share(rows["router"]["ndcg@10"], rows["raw"]["ndcg@10"], rows["oracle"]["ndcg@10"])
    return RouterEvaluation(split=split, n_samples=summary.n_samples, n_scored=summary.n_scored, rows=rows,
                            oracle_gain_share=share, expert_use={e: int(c) for e, c in zip(experts, use)},
                            raw_share=float(1.0 - kept.mean()) if kept.size else math.nan, tau_rho=tau)


def format_table(ev: RouterEvaluation) -> str:
    """Table 1 as text (N@5, N@10, Top1, R@1, R@3), the gain share and the expert use."""
    head = f"{'Method':<28}" + "".join(f"{h:>8}" for h in ("N@5", "N@10", "Top1", "R@1", "R@3"))
    lines = [f"split {ev.split}: {ev.n_samples} samples ({ev.n_scored} scored)", head]
    labels = [("raw", "Raw"), ("best_fixed", f"{ev.rows['best_fixed']['name']} (best fixed)"),
              ("uniform", "Uniform"), ("router", "Router (ours)"), ("oracle", "Oracle (exact unrestricted)")]
    for key, label in labels:
        m = ev.rows[key]
        lines.append(f"{label:<28}" + "".join(f"{m[k]:>8.4f}" for k in METRIC_KEYS))
    lines.append(f"oracle gain share (router - Raw) / (oracle - Raw): {ev.oracle_gain_share:.1%}")
    total = sum(ev.expert_use.values())
    use = ", ".join(f"{e} {c} ({c / total:.1%})" if total else f"{e} 0" for e, c in ev.expert_use.items())
    lines.append(f"kept at Raw (rho < tau_rho = {ev.tau_rho:g}): {ev.raw_share:.1%}; expert use of the others: {use}")
    return "\n".join(lines)
