"""How much of the oracle's gain is learnable: the visible rule of a synthetic cache's ground truth.

A cache of generator version 2 (``qmsr-oracle synth``) carries, per pair, the expert whose *visible*
effect on the sample's label is the largest (``samples/visible_expert``, ``docs/formats/cache.md``):
a function of what a router sees (the mask's degradation, its image's water type, the query's
category). The **visible rule** fuses every candidate with that expert at one strength rho for all,
rho chosen on the val split from :data:`GRID` (the test split never picks). It stands for the best
routing that is a function of the router's inputs; it is a lower bound of that best (a rule that also
weighed how much each mask shows of the label would do better, but needs the privileged content).

:func:`visible_rule` scores it; :func:`learnable_share` splits the exact unrestricted oracle's gain
over Raw into the visible rule's gain (its *visible part*) and the rest, which only the privileged
oracle can take.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qmsr_oracle import metrics
from qmsr_oracle.cache import open_cache

__all__ = ["GRID", "VisibleRule", "learnable_share", "read_visible_expert", "rule_scores", "visible_rule"]

#: The strengths rho the visible rule is chosen among (on val).
GRID = (0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 1.0)


def read_visible_expert(cache_path) -> np.ndarray:
    """The cache's ``samples/visible_expert`` [n_pairs]; one-line ``ValueError`` when it has none."""
    with open_cache(cache_path) as c:
        truth = c.visible_ground_truth()
    if truth is None:
        raise ValueError(f"`--cache` {cache_path}: no visible ground truth (`samples/visible_expert`); "
                         "`qmsr-oracle synth` writes one (generator version 2)")
    return truth[0]


def rule_scores(stats, rows: np.ndarray, expert: np.ndarray, rho: float) -> np.ndarray:
    """cos(F, T) of the pairs `rows` fused as ``(1 - rho) R + rho E_expert`` (unit features, from the Gram).

    `expert` is indexed by the statistics' pair rows (the cache's, for statistics of every sample).
    """
    G = stats.gram[stats.pair_candidate[rows]]
    a = stats.a[rows]
    col = np.asarray(expert, dtype=np.int64)[rows] + 1
    i = np.arange(rows.size)
    dot = (1.0 - rho) * a[:, 0] + rho * a[i, col]
    norm2 = (1.0 - rho) ** 2 * G[:, 0, 0] + 2.0 * rho * (1.0 - rho) * G[i, 0, col] + rho ** 2 * G[i, col, col]
    return dot / np.sqrt(np.maximum(norm2, np.finfo(np.float64).tiny))


@dataclass(frozen=True)
class VisibleRule:
    """The visible rule on one split: its chosen rho, per-sample NDCG@10 and metrics.

    Attributes
    ----------
    rho : float
        Chosen on ``val`` (the highest mean val NDCG@10 of :data:`GRID`; the smaller rho on a tie).
    val_ndcg : dict of float to float
        Mean val NDCG@10 of every rho of the grid.
    samples : ndarray int64
        The split's sample rows (of the statistics).
    per_sample : dict
        Per-sample metrics of the rule at ``rho`` (NaN where a sample has no relevant candidate).
    metrics : dict
        Their means (``metrics.METRIC_NAMES``' keys).
    """

    rho: float
    val_ndcg: dict
    samples: np.ndarray
    per_sample: dict
    metrics: dict


def _rule_metrics(stats, samples, expert, rho):
    rows, offsets = stats.pairs_of(samples)
    return metrics.evaluate(rule_scores(stats, rows, expert, rho), stats.iou[rows], offsets)


def visible_rule(stats, expert, *, split: str = "test", grid=GRID) -> VisibleRule:
    """Score the visible rule on `split`, its rho chosen on the val split."""
    val = stats.select("val")
    if val.size == 0:
        raise ValueError("the visible rule chooses its rho on the val split; the cache has no val samples")
    val_ndcg = {float(r): float(_rule_metrics(stats, val, expert, r).metrics["ndcg@10"]) for r in grid}
    rho = max(val_ndcg, key=lambda r: (val_ndcg[r], -r))
    samples = stats.select(split)
    summary = _rule_metrics(stats, samples, expert, rho)
    return VisibleRule(rho=rho, val_ndcg=val_ndcg, samples=samples, per_sample=summary.per_sample,
                       metrics=dict(summary.metrics))


def learnable_share(raw: float, rule: float, oracle: float, router: float | None = None) -> dict:
    """The oracle's gain over Raw split into its visible part and the rest, and a router's shares.

    >>> d = learnable_share(0.46, 0.56, 0.86, router=0.51)
    >>> round(d["visible_part"], 3), round(d["rest"], 3), round(d["router_share_of_visible_gain"], 3)
    (0.25, 0.75, 0.5)
    """
    gain = oracle - raw
    out = {"oracle_gain": gain, "visible_gain": rule - raw,
           "visible_part": (rule - raw) / gain if gain > 0 else float("nan")}
    out["rest"] = 1.0 - out["visible_part"]
    if router is not None:
        out["router_share_of_oracle_gain"] = (router - raw) / gain if gain > 0 else float("nan")
        out["router_share_of_visible_gain"] = (router - raw) / (rule - raw) if rule > raw else float("nan")
    return out
