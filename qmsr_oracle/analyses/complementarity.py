"""Complementary rescue: experts harmful alone that help in combination.

The paper (Sec. IV-E) counts, under a strict criterion, 589 of 6,141
harmful-alone expert events (9.59%) that become beneficial in combination.
The definition implemented here, exactly:

* For a scored sample (IDCG@10 > 0), let :math:`S` be the scores of all its
  candidates under the targets :math:`W` (paper Eq. 10 at
  :math:`\\lambda_c = (1 - \\sum_e W_{c,e}, W_c)`). An *event* is a pair
  (candidate :math:`c`, expert :math:`e`) with :math:`W_{c,e} \\ge`
  ``min_weight``.
* With every other candidate kept at its score in :math:`S`, the sample's
  NDCG@10 is computed four ways, changing only :math:`c`'s score:
  *full* (:math:`S` as is); *base* (:math:`c` at its Raw score); *alone*
  (:math:`c` fused as :math:`(1 - W_{c,e}) R + W_{c,e} E_e`, every other
  expert dropped); *without* (:math:`c`'s weights with :math:`W_{c,e}`
  moved to Raw, the rest unchanged).
* *Harmful alone*: alone < base - 1e-9. *Rescued*: harmful alone and
  without < full - 1e-9 (the expert is needed by the combination).

``rate`` = rescued / harmful alone (the paper's 589 / 6,141). Ties in the
rankings follow :mod:`qmsr_oracle.metrics` (``ties="stable"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qmsr_oracle import metrics
from solvers.intervals import score_of

__all__ = ["RESCUE_TOL", "RescueEvents", "complementarity", "rescue_events", "summarise_events"]

#: NDCG@10 differences at or below this count as no change (the definition's 1e-9).
RESCUE_TOL = 1e-9

#: Most (pair row) entries scored in one batch of :func:`metrics.ndcg_at_k`.
_CHUNK = 1 << 21


@dataclass(frozen=True)
class RescueEvents:
    """Every event of :func:`rescue_events` (arrays over events).

    Attributes
    ----------
    pair : ndarray int64
        Pair row of the candidate.
    expert : ndarray int64
        Expert column (0..K-1) of ``weights``.
    sample : ndarray int64
        Sample (0..n-1) of the candidate.
    full, base, alone, without : ndarray float64
        The sample's NDCG@10 four ways (see the module docstring).
    harmful_alone, rescued : ndarray bool
    """

    pair: np.ndarray
    expert: np.ndarray
    sample: np.ndarray
    full: np.ndarray
    base: np.ndarray
    alone: np.ndarray
    without: np.ndarray
    harmful_alone: np.ndarray
    rescued: np.ndarray


def _rescue_events_iv(G, a, iou, offsets, weights, min_weight):
    offsets = np.asarray(offsets, dtype=np.int64)
    if offsets.ndim != 1 or offsets.size < 1 or offsets[0] != 0 or np.any(np.diff(offsets) < 0):
        raise ValueError("`offsets` must be a non-decreasing int array starting at 0")
    n_pairs = int(offsets[-1])
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[0] != n_pairs:
        raise ValueError(f"`weights` must have shape ({n_pairs}, K); found {weights.shape}")
    K = weights.shape[1]
    G = np.asarray(G, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    if G.shape != (n_pairs, K + 1, K + 1) or a.shape != (n_pairs, K + 1):
        raise ValueError(f"`G` and `a` must have shapes ({n_pairs}, {K + 1}, {K + 1}) and ({n_pairs}, {K + 1}); "
                         f"found {G.shape} and {a.shape}")
    iou = np.asarray(iou, dtype=np.float64)
    if iou.shape != (n_pairs,):
        raise ValueError(f"`iou` must have shape ({n_pairs},); found {iou.shape}")
    bad = ~np.isfinite(weights).all(axis=1) | (weights < 0).any(axis=1) | (weights.sum(axis=1) > 1 + 1e-9)
    if bad.any():
        r = int(np.argmax(bad))
        raise ValueError(f"`weights` must be finite, non-negative and sum to at most 1 per row; row {r} is {weights[r].tolist()}")
    if isinstance(min_weight, bool) or not isinstance(min_weight, (int, float, np.floating)) or not 0 < min_weight <= 1:
        raise ValueError(f"`--min-weight` must be in (0, 1]; found {min_weight!r}")
    return G, a, iou, offsets, weights, float(min_weight)


def _ndcg_one_changed(scores, iou, offsets, sample, pair, new_scores):
    """NDCG@10 of ``sample[j]`` with pair ``pair[j]``'s score replaced by ``new_scores[j]`` (each j alone)."""
    out = np.empty(sample.size)
    counts = offsets[sample + 1] - offsets[sample]
    start = 0
    while start < sample.size:
        stop = start + max(1, int(np.searchsorted(np.cumsum(counts[start:]), _CHUNK, side="right")))
        s, c = sample[start:stop], counts[start:stop]
        sub = np.zeros(s.size + 1, dtype=np.int64)
        np.cumsum(c, out=sub[1:])
        rows = np.arange(sub[-1], dtype=np.int64) + np.repeat(offsets[s] - sub[:-1], c)
        sc = scores[rows].copy()
        sc[sub[:-1] + (pair[start:stop] - offsets[s])] = new_scores[start:stop]
        out[start:stop] = metrics.ndcg_at_k(sc, iou[rows], sub, k=10)
        start = stop
    return out


def rescue_events(G, a, iou, offsets, weights, *, min_weight=0.05) -> RescueEvents:
    """The events of complementary rescue and their four NDCG@10 values.

    Parameters
    ----------
    G : ndarray float64 [n_pairs, K+1, K+1]
        Gram of each pair's unit features (index 0 = Raw).
    a : ndarray float64 [n_pairs, K+1]
        Dots with the unit text feature.
    iou : ndarray [n_pairs]
    offsets : ndarray int64 [n+1]
        Sample ``i`` owns pair rows ``offsets[i]:offsets[i+1]``.
    weights : ndarray float64 [n_pairs, K]
        The targets W (capped simplex rows).
    min_weight : float
        Smallest weight that makes an event.

    Returns
    -------
    RescueEvents
        In (pair, expert) order.
    """
    G, a, iou, offsets, weights, min_weight = _rescue_events_iv(G, a, iou, offsets, weights, min_weight)
    n_pairs, K = weights.shape
    lam = np.concatenate([1.0 - weights.sum(axis=1, keepdims=True), weights], axis=1)
    lam[:, 0] = np.maximum(lam[:, 0], 0.0)
    scores = score_of(G, a, lam)
    raw = score_of(G, a, np.eye(K + 1)[0])
    n = offsets.size - 1
    sample_of = np.repeat(np.arange(n), np.diff(offsets))
    scored = metrics.idcg_at_k(iou, offsets, k=10) > 0
    pair, expert = np.nonzero((weights >= min_weight) & scored[sample_of][:, None])
    pair, expert = pair.astype(np.int64), expert.astype(np.int64)
    sample = sample_of[pair]
    w = weights[pair, expert]
    alone_lam = np.zeros((pair.size, K + 1))
    alone_lam[:, 0] = 1.0 - w
    alone_lam[np.arange(pair.size), expert + 1] = w
    without_lam = lam[pair].copy()
    without_lam[:, 0] += w
    without_lam[np.arange(pair.size), expert + 1] = 0.0
    full = metrics.ndcg_at_k(scores, iou, offsets, k=10)[sample]
    base = _ndcg_one_changed(scores, iou, offsets, sample, pair, raw[pair])
    alone = _ndcg_one_changed(scores, iou, offsets, sample, pair, score_of(G[pair], a[pair], alone_lam))
    without = _ndcg_one_changed(scores, iou, offsets, sample, pair, score_of(G[pair], a[pair], without_lam))
    harmful = alone < base - RESCUE_TOL
    rescued = harmful & (without < full - RESCUE_TOL)
    return RescueEvents(pair=pair, expert=expert, sample=sample, full=full, base=base, alone=alone,
                        without=without, harmful_alone=harmful, rescued=rescued)


def summarise_events(ev: RescueEvents, experts) -> dict:
    """The ``--json`` object of ``analyze complementarity`` from the events."""
    experts = tuple(experts)
    per = {}
    for e, name in enumerate(experts):
        on = ev.expert == e
        per[name] = {"events": int(on.sum()), "harmful_alone": int(ev.harmful_alone[on].sum()),
                     "rescued": int(ev.rescued[on].sum())}
    n_h, n_r = int(ev.harmful_alone.sum()), int(ev.rescued.sum())
    return {"events": int(ev.pair.size), "harmful_alone": n_h, "rescued": n_r,
            "rate": n_r / n_h if n_h else float("nan"), "per_expert": per}


def complementarity(stats, targets, *, min_weight=0.05) -> dict:
    """Complementary rescue of a targets file's weights over its cache.

    Parameters
    ----------
    stats : Stats
        The statistics of the cache the targets were solved on.
    targets : Targets
        From :func:`qmsr_oracle.read_targets` or
        :func:`qmsr_oracle.targets.targets_of_run`.
    min_weight : float

    Returns
    -------
    dict
        ``events``, ``harmful_alone``, ``rescued``, ``rate``, ``per_expert``
        (see :func:`summarise_events`), then ``space`` and ``solver`` of the targets.
    """
    if tuple(targets.experts) != tuple(stats.experts):
        raise ValueError(f"`--targets`: its experts ({', '.join(targets.experts)}) are not the cache's "
                         f"({', '.join(stats.experts)})")
    # the targets record the cache's sample rows; statistics of one split hold them renumbered
    index = stats.rows_of(targets.index)
    if index.size and index.min() < 0:
        row = int(np.argmax(index < 0))
        if stats.sample_index is None:
            raise ValueError(f"`--targets`: dataset `samples/index` refers to samples outside the cache's {stats.n_samples}")
        raise ValueError(f"`--targets`: dataset `samples/index` row {row}: sample {int(targets.index[row])} is not "
                         f"in the statistics of split '{stats.scope}'")
    rows, offsets = stats.pairs_of(index)
    if not np.array_equal(offsets, targets.offsets):
        bad = int(np.argmax(offsets != np.resize(targets.offsets, offsets.shape))) if offsets.shape == targets.offsets.shape else 0
        raise ValueError(f"`--targets`: dataset `pairs/offsets` does not match the cache's candidate lists (row {bad})")
    G = stats.gram[stats.pair_candidate[rows]]
    ev = rescue_events(G, stats.a[rows], stats.iou[rows], offsets, targets.weights, min_weight=min_weight)
    out = summarise_events(ev, stats.experts)
    out.update(space=targets.space, solver=targets.solver, min_weight=min_weight)
    return out
