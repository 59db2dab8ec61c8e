"""Ranking metrics over ragged candidate lists: NDCG@k, Top-1 IoU, Recall@k.

Sample ``s`` owns rows ``offsets[s]:offsets[s+1]`` of the pair arrays
``scores`` and ``iou`` (``offsets`` is int64, starts at 0, non-decreasing).
Candidates are ranked by score, descending; the IoU of a candidate with the
query's ground-truth object is its graded relevance (paper, Sec. 4.1, and the
``|Delta NDCG_ij|`` weights of the LambdaNDCG@10 loss, Eq. (15)).

Every function works on all samples at once: one ``np.lexsort`` by
(sample, -score, candidate index) and ``np.bincount`` reductions, no Python
loop over samples.

Conventions (``docs/design.md``):

* discount of 0-based rank ``r``: ``1 / log2(r + 2)``;
* ties (equal scores): ``ties="stable"`` puts the earlier candidate first
  (the LightGBM/XGBoost convention); ``ties="average"`` returns the
  expectation over all orderings of each tied group, which for DCG is
  scikit-learn's ``ndcg_score(..., ignore_ties=False)`` [1]_;
* IDCG@k is the DCG@k of the whole list sorted by IoU;
* a sample whose IDCG@k is 0 (no candidate with positive IoU, including a
  sample with no candidates) is *unscored*: NaN for every metric, left out
  of every mean, counted in ``n_samples`` but not in ``n_scored``.

References
----------
.. [1] F. McSherry and M. Najork, "Computing information retrieval
   performance measures efficiently in the presence of tied scores",
   ECIR 2008; scikit-learn ``sklearn.metrics._ranking._tie_averaged_dcg``.

Examples
--------
>>> import numpy as np
>>> from qmsr_oracle.metrics import evaluate, ndcg_at_k, ranking
>>> scores = np.array([0.9, 0.2, 0.5, 0.1, 0.3])
>>> iou = np.array([0.0, 0.8, 0.6, 0.0, 0.0])
>>> offsets = np.array([0, 3, 5])
>>> ranking(scores, offsets)
array([0, 2, 1, 1, 0])
>>> ndcg_at_k(scores, iou, offsets, k=10).round(4)
array([0.6606,    nan])
>>> summary = evaluate(scores, iou, offsets)
>>> summary.n_samples, summary.n_scored, summary.metrics["top1_iou"]
(2, 1, 0.0)
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from solvers.dcg import discounts as _position_discounts
from solvers.ranking import descending_order

__all__ = [
    "GAINS",
    "METRIC_KEYS",
    "TIES",
    "MetricSummary",
    "dcg_at_k",
    "discounts",
    "evaluate",
    "evaluate_samples",
    "idcg_at_k",
    "ndcg_at_k",
    "ranking",
    "recall_at_k",
    "summarise",
    "top1_iou",
]


def _linear_gain(iou: np.ndarray) -> np.ndarray:
    return iou


def _exp2_gain(iou: np.ndarray) -> np.ndarray:
    # 2**iou - 1 without the cancellation for small iou.
    return np.expm1(np.log(2.0) * iou)


#: Gain functions of the IoU: ``"linear"`` (gain = IoU) and ``"exp2"``
#: (gain = 2**IoU - 1).
GAINS = {"linear": _linear_gain, "exp2": _exp2_gain}


def _singleton_groups(sorted_scores: np.ndarray, sorted_seg: np.ndarray) -> np.ndarray:
    return np.ones(sorted_scores.size, dtype=bool)


def _equal_score_groups(sorted_scores: np.ndarray, sorted_seg: np.ndarray) -> np.ndarray:
    start = np.ones(sorted_scores.size, dtype=bool)
    start[1:] = (sorted_seg[1:] != sorted_seg[:-1]) | (sorted_scores[1:] != sorted_scores[:-1])
    return start


#: Tie handling: each maps the rows sorted by (sample, -score, index) to the
#: mask of rows that open a tie group. ``"stable"``: every row is its own
#: group (earlier candidate first); ``"average"``: a group is a run of equal
#: scores, and metrics are averaged over all orderings of the group.
TIES = {"stable": _singleton_groups, "average": _equal_score_groups}

#: Keys of :attr:`MetricSummary.metrics`, in report order (paper, Sec. 4.1).
METRIC_KEYS = ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")


def discounts(k: int) -> np.ndarray:
    r"""Position discounts of the first ``k`` ranks.

    .. math:: d_r = \frac{1}{\log_2(r + 2)}, \qquad r = 0, \dots, k - 1.

    Parameters
    ----------
    k : int
        Number of ranks, ``k >= 1``.

    Returns
    -------
    ndarray of float64, shape [k]
        ``d_0, ..., d_{k-1}``.

    Examples
    --------
    >>> discounts(3).round(4)
    array([1.    , 0.6309, 0.5   ])
    """
    k = _discounts_iv(k)
    return _position_discounts(k)


class _Ranked(NamedTuple):
    """Rows sorted by (sample, -score, index) and their tie groups."""

    n_samples: int
    offsets: np.ndarray  # [S + 1]
    seg: np.ndarray  # [n] sample of sorted row i (non-decreasing)
    order: np.ndarray  # [n] row index of sorted row i
    pos: np.ndarray  # [n] 0-based position of sorted row i in its sample
    gid: np.ndarray  # [n] tie group of sorted row i
    g_seg: np.ndarray  # [G] sample of each group
    g_pos: np.ndarray  # [G] position of the group's first row
    g_count: np.ndarray  # [G] rows in the group


def _rank(scores: np.ndarray, offsets: np.ndarray, ties: str) -> _Ranked:
    n_samples = offsets.size - 1
    n = scores.size
    seg = np.repeat(np.arange(n_samples), np.diff(offsets))
    index = np.arange(n)
    order = descending_order(scores, offsets, seg)
    pos = index - offsets[seg]
    start = TIES[ties](scores[order], seg)
    gid = np.cumsum(start) - 1
    g_first = np.flatnonzero(start)
    g_count = np.diff(np.append(g_first, n))
    return _Ranked(n_samples, offsets, seg, order, pos, gid, seg[g_first], pos[g_first], g_count)


def _group_means(rk: _Ranked, values: np.ndarray) -> np.ndarray:
    """Mean of ``values`` (given per original row) over each tie group."""
    return np.bincount(rk.gid, weights=values[rk.order], minlength=rk.g_count.size) / rk.g_count


def _dcg(rk: _Ranked, gains: np.ndarray, k: int, ties: str) -> np.ndarray:
    disc = discounts(k)
    if ties == "stable":
        top = rk.pos < k
        contrib = gains[rk.order[top]] * disc[rk.pos[top]]
        return np.bincount(rk.seg[top], weights=contrib, minlength=rk.n_samples)
    # Tie-averaged: a group occupying positions [p, p + c) contributes its
    # mean gain times the sum of the discounts of those positions below k.
    disc_cumsum = np.concatenate(([0.0], np.cumsum(disc)))
    lo = np.minimum(rk.g_pos, k)
    hi = np.minimum(rk.g_pos + rk.g_count, k)
    contrib = _group_means(rk, gains) * (disc_cumsum[hi] - disc_cumsum[lo])
    return np.bincount(rk.g_seg, weights=contrib, minlength=rk.n_samples)


def _idcg(iou: np.ndarray, offsets: np.ndarray, k: int, gain: str) -> np.ndarray:
    # Gains are increasing in IoU, so sorting by IoU sorts by gain.
    return _dcg(_rank(iou, offsets, "stable"), GAINS[gain](iou), k, "stable")


def _ndcg(rk: _Ranked, iou: np.ndarray, k: int, gain: str, ties: str, ideal: _Ranked | None = None) -> np.ndarray:
    """NDCG@k of the ranking ``rk``; ``ideal``: ``_rank(iou, offsets, "stable")`` if already computed."""
    dcg = _dcg(rk, GAINS[gain](iou), k, ties)
    if ideal is None:
        idcg = _idcg(iou, rk.offsets, k, gain)
    else:
        idcg = _dcg(ideal, GAINS[gain](iou), k, "stable")
    scored = idcg > 0
    out = np.full(rk.n_samples, np.nan)
    out[scored] = dcg[scored] / idcg[scored]
    return out


def _scored(iou: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Samples with at least one candidate of positive IoU (IDCG@k > 0)."""
    seg = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))
    return np.bincount(seg, weights=iou > 0, minlength=offsets.size - 1) > 0


def _top1(rk: _Ranked, iou: np.ndarray) -> np.ndarray:
    out = np.full(rk.n_samples, np.nan)
    scored = _scored(iou, rk.offsets)
    # The first group of a scored (hence non-empty) sample holds position 0.
    first_group = rk.gid[rk.offsets[:-1][scored]]
    out[scored] = _group_means(rk, iou)[first_group]
    return out


def _recall(rk: _Ranked, iou: np.ndarray, k: int, threshold: float) -> np.ndarray:
    hits = np.bincount(rk.gid, weights=iou[rk.order] >= threshold, minlength=rk.g_count.size)
    c, p = rk.g_count, rk.g_pos
    inside = p + c <= k
    hit_inside = np.bincount(rk.g_seg, weights=inside & (hits > 0), minlength=rk.n_samples) > 0
    # A group straddling the cutoff has j = k - p of its c slots in the top
    # k; with m hits among c, P(no hit in j slots) = C(c - m, j) / C(c, j).
    straddle = (p < k) & ~inside
    c_s, m_s, j_s = c[straddle], hits[straddle], k - p[straddle]
    possible = c_s - m_s >= j_s
    miss = np.zeros(c_s.size)
    if possible.any():
        # a tie group straddling the cut-off (rare with real scores): scipy only then, off the start-up path
        from scipy.special import gammaln

        a, m, j = c_s[possible], m_s[possible], j_s[possible]
        miss[possible] = np.exp((gammaln(a - m + 1) - gammaln(a + 1)) + (gammaln(a - j + 1) - gammaln(a - m - j + 1)))
    miss_straddle = np.ones(rk.n_samples)
    miss_straddle[rk.g_seg[straddle]] = miss
    out = np.where(hit_inside, 1.0, 1.0 - miss_straddle)
    out[~_scored(iou, rk.offsets)] = np.nan
    return out


def ranking(scores, offsets, *, ties="stable") -> np.ndarray:
    r"""0-based rank of every candidate within its sample.

    Candidates are ordered by score, descending.

    Parameters
    ----------
    scores : array_like of float, shape [n_pairs]
        Finite scores (paper, Eq. (10)).
    offsets : array_like of int, shape [n_samples + 1]
        Sample ``s`` owns rows ``offsets[s]:offsets[s+1]``.
    ties : {"stable", "average"}
        ``"stable"``: equal scores are ranked in candidate order (earlier
        first), ranks are a permutation of ``0..n_s-1``. ``"average"``: each
        tied candidate gets the mean of the positions its group occupies,
        i.e. ``scipy.stats.rankdata(-scores, method="average") - 1``.

    Returns
    -------
    ndarray, shape [n_pairs]
        int64 ranks for ``"stable"``, float64 ranks for ``"average"``.
    """
    scores, offsets, ties = _ranking_iv(scores, offsets, ties)
    rk = _rank(scores, offsets, ties)
    if ties == "stable":
        out = np.empty(scores.size, dtype=np.int64)
        out[rk.order] = rk.pos
    else:
        out = np.empty(scores.size, dtype=np.float64)
        out[rk.order] = (rk.g_pos + (rk.g_count - 1) / 2.0)[rk.gid]
    return out


def dcg_at_k(scores, iou, offsets, *, k=10, gain="linear", ties="stable") -> np.ndarray:
    r"""Discounted cumulative gain of the top ``k`` of each sample.

    .. math:: \mathrm{DCG@}k = \sum_{r=0}^{\min(k, n_s)-1} g(Y_{\pi(r)})\, d_r,

    where :math:`\pi` orders the sample's candidates by score, descending,
    :math:`d_r = 1/\log_2(r+2)` and :math:`g(Y) = Y` (``"linear"``) or
    :math:`2^Y - 1` (``"exp2"``). With ``ties="average"`` a tied group
    :math:`T` occupying positions :math:`[p, p + |T|)` contributes
    :math:`\bar g_T \sum_{r=p}^{\min(p+|T|, k)-1} d_r`, the mean over all
    orderings of the group [1]_.

    Parameters
    ----------
    scores : array_like of float, shape [n_pairs]
        Finite scores.
    iou : array_like of float, shape [n_pairs]
        Graded relevance, finite and >= 0.
    offsets : array_like of int, shape [n_samples + 1]
        Sample ``s`` owns rows ``offsets[s]:offsets[s+1]``.
    k : int
        Cutoff, ``k >= 1``; a list shorter than ``k`` uses all its ranks.
    gain : {"linear", "exp2"}
        Gain function of the IoU.
    ties : {"stable", "average"}
        Tie handling, see the module docstring.

    Returns
    -------
    ndarray of float64, shape [n_samples]
        DCG@k of every sample (0 for an empty sample).
    """
    scores, iou, offsets, k, gain, ties = _dcg_at_k_iv(scores, iou, offsets, k, gain, ties)
    return _dcg(_rank(scores, offsets, ties), GAINS[gain](iou), k, ties)


def idcg_at_k(iou, offsets, *, k=10, gain="linear") -> np.ndarray:
    r"""Ideal DCG@k: the DCG@k of the whole list sorted by IoU, descending.

    .. math:: \mathrm{IDCG@}k = \sum_{r=0}^{\min(k, n_s)-1} g(Y_{(r)})\, d_r,
       \qquad Y_{(0)} \ge Y_{(1)} \ge \dots

    Parameters
    ----------
    iou : array_like of float, shape [n_pairs]
        Graded relevance, finite and >= 0.
    offsets : array_like of int, shape [n_samples + 1]
        Sample ``s`` owns rows ``offsets[s]:offsets[s+1]``.
    k : int
        Cutoff, ``k >= 1``.
    gain : {"linear", "exp2"}
        Gain function of the IoU.

    Returns
    -------
    ndarray of float64, shape [n_samples]
        IDCG@k of every sample; 0 exactly where no candidate has positive IoU.
    """
    iou, offsets, k, gain = _idcg_at_k_iv(iou, offsets, k, gain)
    return _idcg(iou, offsets, k, gain)


def ndcg_at_k(scores, iou, offsets, *, k=10, gain="linear", ties="stable") -> np.ndarray:
    r"""Normalised DCG@k of each sample, the paper's primary metric (Sec. 4.1).

    .. math:: \mathrm{NDCG@}k = \frac{\mathrm{DCG@}k}{\mathrm{IDCG@}k}
       \in [0, 1].

    Parameters
    ----------
    scores, iou, offsets, k, gain, ties
        As in :func:`dcg_at_k`.

    Returns
    -------
    ndarray of float64, shape [n_samples]
        NDCG@k; NaN where IDCG@k = 0 (unscored samples).
    """
    scores, iou, offsets, k, gain, ties = _ndcg_at_k_iv(scores, iou, offsets, k, gain, ties)
    return _ndcg(_rank(scores, offsets, ties), iou, k, gain, ties)


def top1_iou(scores, iou, offsets, *, ties="stable") -> np.ndarray:
    r"""IoU of the top-ranked candidate of each sample.

    .. math:: \mathrm{Top1} = Y_{\pi(0)}.

    With ``ties="average"`` it is the mean IoU of the candidates tied for the
    top score (the expectation over orderings of that group).

    Parameters
    ----------
    scores, iou, offsets, ties
        As in :func:`dcg_at_k`.

    Returns
    -------
    ndarray of float64, shape [n_samples]
        Top-1 IoU; NaN for unscored samples.
    """
    scores, iou, offsets, ties = _top1_iou_iv(scores, iou, offsets, ties)
    return _top1(_rank(scores, offsets, ties), iou)


def recall_at_k(scores, iou, offsets, *, k=1, threshold=0.5, ties="stable") -> np.ndarray:
    r"""Whether any of the top ``k`` candidates reaches the IoU threshold.

    .. math:: \mathrm{R@}k = \mathbb 1\left[\max_{r < k} Y_{\pi(r)} \ge \tau\right].

    With ``ties="average"`` it is the probability of a hit over all
    orderings of tied groups: for the group straddling the cutoff, with
    ``c`` members, ``m`` of them hits and ``j`` of its slots within the top
    ``k``, the miss probability is :math:`\binom{c-m}{j} / \binom{c}{j}`.

    Parameters
    ----------
    scores, iou, offsets, ties
        As in :func:`dcg_at_k`.
    k : int
        Cutoff, ``k >= 1``.
    threshold : float
        IoU threshold :math:`\tau` (the paper uses 0.5).

    Returns
    -------
    ndarray of float64, shape [n_samples]
        1.0 or 0.0 for ``"stable"`` (in [0, 1] for ``"average"``); NaN for
        unscored samples.
    """
    scores, iou, offsets, k, threshold, ties = _recall_at_k_iv(scores, iou, offsets, k, threshold, ties)
    return _recall(_rank(scores, offsets, ties), iou, k, threshold)


@dataclass(frozen=True)
class MetricSummary:
    """The paper's metric table for one set of scores (Sec. 4.1, Table 1).

    Attributes
    ----------
    n_samples : int
        Number of samples, scored or not.
    n_scored : int
        Samples with IDCG > 0; the means run over these.
    metrics : dict of str to float
        Means over scored samples of ``"ndcg@5"``, ``"ndcg@10"``,
        ``"top1_iou"``, ``"recall@1"``, ``"recall@3"`` (IoU threshold 0.5,
        linear gain); NaN if no sample is scored.
    per_sample : dict of str to ndarray
        The same keys, one read-only float64 array of shape [n_samples]
        each, NaN for unscored samples.
    """

    n_samples: int
    n_scored: int
    metrics: dict[str, float]
    per_sample: dict[str, np.ndarray] = field(repr=False)


def evaluate(scores, iou, offsets, *, ties="stable") -> MetricSummary:
    """NDCG@5, NDCG@10, Top-1 IoU, Recall@1 and Recall@3 (IoU >= 0.5).

    Parameters
    ----------
    scores, iou, offsets, ties
        As in :func:`dcg_at_k`.

    Returns
    -------
    MetricSummary
        Counts, means over scored samples and per-sample values.
    """
    return summarise(*evaluate_samples(scores, iou, offsets, ties=ties))


def evaluate_samples(scores, iou, offsets, *, ties="stable") -> tuple[dict, np.ndarray]:
    """The per-sample values of :func:`evaluate` and the scored mask: ``(per_sample, scored)``.

    Each sample's values depend on its own pairs only, so the samples may be
    evaluated in any chunks and the values joined (a streamed solve,
    :mod:`qmsr_oracle.oracle._chunked`): :func:`summarise` of the joined
    arrays is :func:`evaluate` of the whole, bit for bit.
    """
    scores, iou, offsets, ties = _evaluate_iv(scores, iou, offsets, ties)
    rk = _rank(scores, offsets, ties)
    ideal = _rank(iou, offsets, "stable")
    per_sample = {
        "ndcg@5": _ndcg(rk, iou, 5, "linear", ties, ideal),
        "ndcg@10": _ndcg(rk, iou, 10, "linear", ties, ideal),
        "top1_iou": _top1(rk, iou),
        "recall@1": _recall(rk, iou, 1, 0.5),
        "recall@3": _recall(rk, iou, 3, 0.5),
    }
    return per_sample, _scored(iou, offsets)


def summarise(per_sample: dict, scored: np.ndarray) -> MetricSummary:
    """The :class:`MetricSummary` of per-sample values (:func:`evaluate_samples`): means over ``scored``."""
    scored = np.asarray(scored, dtype=bool)
    n_scored = int(scored.sum())
    metrics = {}
    for key in METRIC_KEYS:
        values = per_sample[key]
        values.flags.writeable = False
        metrics[key] = float(values[scored].mean()) if n_scored else float("nan")
    return MetricSummary(int(scored.shape[0]), n_scored, metrics, per_sample)


# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------


def _check_int(value, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"`{name}` must be an integer; found {type(value).__name__}")
    if value < 1:
        raise ValueError(f"`{name}` must be >= 1; found {value}")
    return int(value)


def _check_choice(value, name: str, choices: dict) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"`{name}` must be one of {sorted(choices)}; found {value!r}")
    return value


def _check_offsets(offsets) -> np.ndarray:
    offsets = np.asarray(offsets)
    if offsets.ndim != 1 or offsets.size == 0:
        raise ValueError(f"`offsets` must be a non-empty 1-D array; found shape {offsets.shape}")
    if offsets.dtype == bool or not np.issubdtype(offsets.dtype, np.integer):
        raise TypeError(f"`offsets` must be an integer array; found dtype {offsets.dtype}")
    offsets = offsets.astype(np.int64)
    if offsets[0] != 0:
        raise ValueError(f"`offsets` must start at 0; found offsets[0] = {offsets[0]}")
    bad = np.flatnonzero(np.diff(offsets) < 0)
    if bad.size:
        s = int(bad[0])
        raise ValueError(
            f"`offsets` must be non-decreasing; found offsets[{s}] = {offsets[s]} > offsets[{s + 1}] = {offsets[s + 1]}"
        )
    return offsets


def _check_pairs(values, name: str, offsets: np.ndarray, *, nonnegative: bool) -> np.ndarray:
    values = np.asarray(values)
    if values.ndim != 1:
        raise ValueError(f"`{name}` must be a 1-D array; found shape {values.shape}")
    real = np.issubdtype(values.dtype, np.integer) or np.issubdtype(values.dtype, np.floating)
    if values.dtype == bool or not real:
        raise TypeError(f"`{name}` must be a real numeric array; found dtype {values.dtype}")
    values = values.astype(np.float64)
    if values.size != offsets[-1]:
        raise ValueError(f"`{name}` must have offsets[-1] = {offsets[-1]} entries; found {values.size}")
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise ValueError(f"`{name}` must be finite; found {values[bad[0]]} at row {bad[0]}")
    if nonnegative:
        bad = np.flatnonzero(values < 0)
        if bad.size:
            raise ValueError(f"`{name}` must be >= 0; found {values[bad[0]]} at row {bad[0]}")
    return values


def _check_threshold(threshold) -> float:
    if isinstance(threshold, (bool, np.bool_)) or not isinstance(threshold, numbers.Real):
        raise TypeError(f"`threshold` must be a real number; found {type(threshold).__name__}")
    if not np.isfinite(threshold):
        raise ValueError(f"`threshold` must be finite; found {threshold}")
    return float(threshold)


def _discounts_iv(k):
    return _check_int(k, "k")


def _ranking_iv(scores, offsets, ties):
    offsets = _check_offsets(offsets)
    scores = _check_pairs(scores, "scores", offsets, nonnegative=False)
    return scores, offsets, _check_choice(ties, "ties", TIES)


def _scored_pairs_iv(scores, iou, offsets, ties):
    offsets = _check_offsets(offsets)
    scores = _check_pairs(scores, "scores", offsets, nonnegative=False)
    iou = _check_pairs(iou, "iou", offsets, nonnegative=True)
    return scores, iou, offsets, _check_choice(ties, "ties", TIES)


def _dcg_at_k_iv(scores, iou, offsets, k, gain, ties):
    scores, iou, offsets, ties = _scored_pairs_iv(scores, iou, offsets, ties)
    return scores, iou, offsets, _check_int(k, "k"), _check_choice(gain, "gain", GAINS), ties


def _ndcg_at_k_iv(scores, iou, offsets, k, gain, ties):
    return _dcg_at_k_iv(scores, iou, offsets, k, gain, ties)


def _idcg_at_k_iv(iou, offsets, k, gain):
    offsets = _check_offsets(offsets)
    iou = _check_pairs(iou, "iou", offsets, nonnegative=True)
    return iou, offsets, _check_int(k, "k"), _check_choice(gain, "gain", GAINS)


def _top1_iou_iv(scores, iou, offsets, ties):
    return _scored_pairs_iv(scores, iou, offsets, ties)


def _recall_at_k_iv(scores, iou, offsets, k, threshold, ties):
    scores, iou, offsets, ties = _scored_pairs_iv(scores, iou, offsets, ties)
    return scores, iou, offsets, _check_int(k, "k"), _check_threshold(threshold), ties


def _evaluate_iv(scores, iou, offsets, ties):
    return _scored_pairs_iv(scores, iou, offsets, ties)
