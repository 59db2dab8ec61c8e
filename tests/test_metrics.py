"""Tests of qmsr_oracle.metrics against scikit-learn, torchmetrics and loops."""

import dataclasses
import itertools
import math
import re

import numpy as np
import pytest
import torch
from scipy.stats import rankdata
from sklearn.metrics import dcg_score, ndcg_score
from torchmetrics.functional.retrieval import retrieval_normalized_dcg

from qmsr_oracle.metrics import (
    METRIC_KEYS,
    MetricSummary,
    dcg_at_k,
    discounts,
    evaluate,
    idcg_at_k,
    ndcg_at_k,
    ranking,
    recall_at_k,
    top1_iou,
)

# float64 sums of at most a few hundred terms of size <= 1: rounding error is
# ~1e-14; 1e-12 leaves two orders of margin.
TOL64 = 1e-12


# ----------------------------------------------------------------------------
# data and per-sample references
# ----------------------------------------------------------------------------


def ragged(rng, n_samples, *, max_len=200, tied=False, p_zero=0.6):
    """Random ragged lists; IoU is float32-representable with many zeros."""
    lengths = rng.integers(1, max_len + 1, n_samples)
    lengths[:4] = [1, 2, 3, 4]  # always some lists shorter than k
    offsets = np.concatenate(([0], np.cumsum(lengths))).astype(np.int64)
    n = int(offsets[-1])
    if tied:
        scores = np.round(rng.random(n) * 4) / 4  # 5 values: many ties
    else:
        scores = rng.random(n).astype(np.float32).astype(np.float64)
    iou = np.where(rng.random(n) < p_zero, 0.0, rng.random(n))
    iou = iou.astype(np.float32).astype(np.float64)
    return scores, iou, offsets


def split(values, offsets):
    return [values[offsets[s] : offsets[s + 1]] for s in range(offsets.size - 1)]


def loop_order(s):
    """Candidate indices by score descending, earlier candidate first on ties."""
    return sorted(range(len(s)), key=lambda i: (-s[i], i))


def loop_dcg(s, y, k):
    return sum(y[i] / math.log2(r + 2) for r, i in enumerate(loop_order(s)[:k]))


def loop_top1(s, y):
    return y[loop_order(s)[0]]


def loop_recall(s, y, k, threshold):
    return float(any(y[i] >= threshold for i in loop_order(s)[:k]))


# ----------------------------------------------------------------------------
# discounts and ranking
# ----------------------------------------------------------------------------


def test_discounts_closed_form():
    d = discounts(7)
    assert d.dtype == np.float64 and d.shape == (7,)
    # log2(2) = 1, log2(4) = 2, log2(8) = 3 exactly.
    np.testing.assert_array_equal(d[[0, 2, 6]], [1.0, 0.5, 1.0 / 3.0])
    np.testing.assert_allclose(d[[1, 3]], [1 / math.log2(3), 1 / math.log2(5)], rtol=0, atol=1e-16)


def test_ranking_stable_matches_loop_on_heavy_ties():
    # Lists of up to 200 with 5 distinct scores: an unstable sort (numpy's
    # introsort for n > 16) or a reversed tie-break gives other ranks.
    rng = np.random.default_rng(0)
    scores, _, offsets = ragged(rng, 30, tied=True)
    got = ranking(scores, offsets)
    assert got.dtype == np.int64
    for s, r in zip(split(scores, offsets), split(got, offsets)):
        expected = np.empty(len(s), dtype=np.int64)
        expected[loop_order(s)] = np.arange(len(s))
        np.testing.assert_array_equal(r, expected)


def test_ranking_average_matches_scipy_rankdata():
    rng = np.random.default_rng(1)
    scores, _, offsets = ragged(rng, 20, tied=True)
    got = ranking(scores, offsets, ties="average")
    for s, r in zip(split(scores, offsets), split(got, offsets)):
        # mean of integer positions: exact in float64.
        np.testing.assert_array_equal(r, rankdata(-s, method="average") - 1)


def test_stable_tie_break_earlier_candidate_first():
    scores = np.array([0.5, 0.5])
    iou = np.array([0.2, 0.9])
    offsets = np.array([0, 2])
    np.testing.assert_array_equal(ranking(scores, offsets), [0, 1])
    # Reversed tie-break (sklearn's argsort[::-1]) would give 0.9 here.
    assert top1_iou(scores, iou, offsets)[0] == 0.2
    assert dcg_at_k(scores, iou, offsets, k=1)[0] == 0.2
    assert ndcg_at_k(scores, iou, offsets, k=1)[0] == 0.2 / 0.9
    assert recall_at_k(scores, iou, offsets, k=1)[0] == 0.0
    assert recall_at_k(scores, iou, offsets, k=2)[0] == 1.0
    # Averaged ties: either order with probability 1/2.
    assert top1_iou(scores, iou, offsets, ties="average")[0] == pytest.approx(0.55, abs=TOL64)
    assert recall_at_k(scores, iou, offsets, k=1, ties="average")[0] == 0.5


# ----------------------------------------------------------------------------
# NDCG against scikit-learn and torchmetrics
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 3, 5, 10, 250])
def test_ndcg_stable_matches_sklearn_continuous(k):
    # Continuous scores: no ties, so sklearn's (reversed) tie-break is moot.
    rng = np.random.default_rng(10 + k)
    scores, iou, offsets = ragged(rng, 40)
    got_ndcg = ndcg_at_k(scores, iou, offsets, k=k)
    got_dcg = dcg_at_k(scores, iou, offsets, k=k)
    got_idcg = idcg_at_k(iou, offsets, k=k)
    n_checked = 0
    for s, y, nd, dc, idc in zip(split(scores, offsets), split(iou, offsets), got_ndcg, got_dcg, got_idcg):
        assert dc == pytest.approx(loop_dcg(s, y, k), abs=TOL64)
        if not (y > 0).any():
            assert np.isnan(nd) and idc == 0.0
            continue
        if len(s) == 1:  # sklearn refuses single-document lists
            assert nd == 1.0
            continue
        assert nd == pytest.approx(ndcg_score(y[None], s[None], k=k, ignore_ties=True), abs=TOL64)
        assert dc == pytest.approx(dcg_score(y[None], s[None], k=k, ignore_ties=True), abs=TOL64)
        assert idc == pytest.approx(dcg_score(y[None], y[None], k=k, ignore_ties=True), abs=TOL64)
        n_checked += 1
    assert n_checked >= 25


@pytest.mark.parametrize("k", [1, 3, 5, 10, 250])
def test_ndcg_average_matches_sklearn_tied(k):
    rng = np.random.default_rng(20 + k)
    scores, iou, offsets = ragged(rng, 40, tied=True)
    got_ndcg = ndcg_at_k(scores, iou, offsets, k=k, ties="average")
    got_dcg = dcg_at_k(scores, iou, offsets, k=k, ties="average")
    stable_ndcg = ndcg_at_k(scores, iou, offsets, k=k)
    n_checked = n_differs = 0
    for s, y, nd, dc, st in zip(split(scores, offsets), split(iou, offsets), got_ndcg, got_dcg, stable_ndcg):
        if len(s) == 1 or not (y > 0).any():
            continue
        assert nd == pytest.approx(ndcg_score(y[None], s[None], k=k, ignore_ties=False), abs=TOL64)
        assert dc == pytest.approx(dcg_score(y[None], s[None], k=k, ignore_ties=False), abs=TOL64)
        n_checked += 1
        n_differs += abs(nd - st) > 1e-9
    assert n_checked >= 25
    if k < 250:  # the data do exercise ties: stable and average disagree
        assert n_differs >= 5


@pytest.mark.parametrize("ties", ["stable", "average"])
def test_ndcg_exp2_gain_matches_sklearn(ties):
    rng = np.random.default_rng(30)
    scores, iou, offsets = ragged(rng, 40, tied=ties == "average")
    got = ndcg_at_k(scores, iou, offsets, k=10, gain="exp2", ties=ties)
    got_idcg = idcg_at_k(iou, offsets, k=10, gain="exp2")
    n_checked = 0
    for s, y, nd, idc in zip(split(scores, offsets), split(iou, offsets), got, got_idcg):
        if len(s) == 1 or not (y > 0).any():
            continue
        rel = 2.0**y - 1.0
        assert nd == pytest.approx(ndcg_score(rel[None], s[None], k=10, ignore_ties=ties == "stable"), abs=TOL64)
        assert idc == pytest.approx(dcg_score(rel[None], rel[None], k=10, ignore_ties=True), abs=TOL64)
        n_checked += 1
    assert n_checked >= 25
    # exp2 and linear gains do rank-weight differently.
    linear = ndcg_at_k(scores, iou, offsets, k=10, ties=ties)
    assert np.nanmax(np.abs(got - linear)) > 1e-3


@pytest.mark.parametrize("tied", [False, True])
@pytest.mark.parametrize("k", [1, 5, 10])
def test_ndcg_matches_torchmetrics(k, tied):
    # torchmetrics 1.x: linear gain (target used as is), tie-averaged DCG on
    # preds, IDCG from target sorted; it computes in float32, so inputs are
    # float32-representable (same ties) and the target is the IoU itself.
    rng = np.random.default_rng(40 + k + 100 * tied)
    scores, iou, offsets = ragged(rng, 40, tied=tied)
    ties = "average" if tied else "stable"
    got = ndcg_at_k(scores, iou, offsets, k=k, ties=ties)
    n_checked = 0
    for s, y, nd in zip(split(scores, offsets), split(iou, offsets), got):
        if not (y > 0).any():  # torchmetrics returns 0 where we return NaN
            assert np.isnan(nd)
            continue
        preds, target = torch.tensor(s, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
        ref = retrieval_normalized_dcg(preds, target, top_k=k)
        # float32 (eps 1.2e-7) sums of <= k terms of size <= 1, and a ratio:
        # a few eps; the largest difference measured here is 9.5e-8.
        assert nd == pytest.approx(float(ref), abs=1e-6)
        n_checked += 1
    assert n_checked >= 30


# ----------------------------------------------------------------------------
# tie averaging against brute force over all orderings
# ----------------------------------------------------------------------------


def test_average_ties_equal_mean_over_all_orderings():
    # Averaging the stable metrics over every permutation of candidate order
    # averages uniformly over the orderings of each tied group.
    rng = np.random.default_rng(50)
    lengths = np.array([1, 2, 3, 4, 5, 6, 6, 6, 5, 4])
    offsets = np.concatenate(([0], np.cumsum(lengths)))
    n = int(offsets[-1])
    scores = rng.integers(0, 3, n) / 2.0
    iou = rng.choice([0.0, 0.3, 0.5, 0.8], n)
    iou[offsets[:-1]] = 0.6  # every sample scored
    # Two more samples whose tied group straddles the cutoff with several
    # slots inside it (j >= 2) and few hits, where P(miss) = C(c-m, j)/C(c, j).
    scores = np.concatenate((scores, np.full(6, 0.5), [1.0, 0.5, 0.5, 0.5, 0.5, 0.5]))
    iou = np.concatenate((iou, [0.0, 0.0, 0.7, 0.0, 0.1, 0.0], [0.2, 0.0, 0.9, 0.0, 0.6, 0.0]))
    offsets = np.concatenate((offsets, offsets[-1] + np.array([6, 12])))
    for k in [1, 2, 3, 10]:
        dcg = dcg_at_k(scores, iou, offsets, k=k, ties="average")
        rec = recall_at_k(scores, iou, offsets, k=k, ties="average")
        for s, y, d, r in zip(split(scores, offsets), split(iou, offsets), dcg, rec):
            perms = [list(p) for p in itertools.permutations(range(len(s)))]
            assert d == pytest.approx(np.mean([loop_dcg(s[p], y[p], k) for p in perms]), abs=TOL64)
            assert r == pytest.approx(np.mean([loop_recall(s[p], y[p], k, 0.5) for p in perms]), abs=TOL64)
    # closed form for the first added sample: c = 6, m = 1, j = 3.
    assert recall_at_k(scores, iou, offsets, k=3, ties="average")[-2] == pytest.approx(1 - 10 / 20, abs=TOL64)
    top1 = top1_iou(scores, iou, offsets, ties="average")
    for s, y, t in zip(split(scores, offsets), split(iou, offsets), top1):
        perms = [list(p) for p in itertools.permutations(range(len(s)))]
        assert t == pytest.approx(np.mean([loop_top1(s[p], y[p]) for p in perms]), abs=TOL64)


# ----------------------------------------------------------------------------
# invariants
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("ties", ["stable", "average"])
def test_ndcg_of_iou_ranking_is_one(ties):
    rng = np.random.default_rng(60)
    _, iou, offsets = ragged(rng, 60)
    for k in [1, 5, 10]:
        got = ndcg_at_k(iou, iou, offsets, k=k, ties=ties)
        scored = ~np.isnan(got)
        assert scored.sum() >= 40
        # stable: same order as the IDCG sort, bit-identical sums. average:
        # tied groups have equal IoU, their mean is off by rounding only.
        np.testing.assert_allclose(got[scored], 1.0, rtol=0, atol=0 if ties == "stable" else TOL64)


@pytest.mark.parametrize("ties", ["stable", "average"])
def test_invariance_to_affine_map_of_scores(ties):
    # Integer scores with ties; 2.5 s - 7 is exact, so ties are kept.
    rng = np.random.default_rng(61)
    _, iou, offsets = ragged(rng, 40)
    scores = rng.integers(0, 30, iou.size).astype(np.float64)
    for k in [1, 3, 10]:
        base = ndcg_at_k(scores, iou, offsets, k=k, ties=ties)
        np.testing.assert_array_equal(ndcg_at_k(2.5 * scores - 7.0, iou, offsets, k=k, ties=ties), base)
        np.testing.assert_array_equal(recall_at_k(0.25 * scores + 3.0, iou, offsets, k=k, ties=ties),
                                      recall_at_k(scores, iou, offsets, k=k, ties=ties))
    np.testing.assert_array_equal(top1_iou(1e3 * scores + 1.0, iou, offsets, ties=ties),
                                  top1_iou(scores, iou, offsets, ties=ties))


@pytest.mark.parametrize("ties", ["stable", "average"])
def test_invariance_to_scaling_iou(ties):
    rng = np.random.default_rng(62)
    scores, iou, offsets = ragged(rng, 40, tied=ties == "average")
    for k in [1, 5, 10]:
        base = ndcg_at_k(scores, iou, offsets, k=k, ties=ties)
        for c in [0.37, 3.0, 1e4]:
            # NDCG is a ratio: c cancels up to rounding of c * iou and sums.
            np.testing.assert_allclose(ndcg_at_k(scores, c * iou, offsets, k=k, ties=ties), base, rtol=TOL64, atol=0)
            np.testing.assert_allclose(dcg_at_k(scores, c * iou, offsets, k=k, ties=ties),
                                       c * dcg_at_k(scores, iou, offsets, k=k, ties=ties), rtol=TOL64, atol=0)


def test_k_larger_than_list_uses_all_ranks():
    rng = np.random.default_rng(63)
    scores, iou, offsets = ragged(rng, 30, max_len=8)
    for ties in ["stable", "average"]:
        # every list has <= 8 candidates: DCG@8 = DCG@9 = DCG@1000.
        base = dcg_at_k(scores, iou, offsets, k=8, ties=ties)
        np.testing.assert_array_equal(dcg_at_k(scores, iou, offsets, k=9, ties=ties), base)
        np.testing.assert_array_equal(dcg_at_k(scores, iou, offsets, k=1000, ties=ties), base)
        np.testing.assert_array_equal(recall_at_k(scores, iou, offsets, k=1000, ties=ties),
                                      np.where(idcg_at_k(iou, offsets, k=8) == 0, np.nan,
                                               [float((y >= 0.5).any()) for y in split(iou, offsets)]))
    # Full-list DCG equals the sum of all gains times their discounts.
    for s, y, d in zip(split(scores, offsets), split(iou, offsets), base):
        full = sum(y[i] / math.log2(r + 2) for r, i in enumerate(loop_order(s)))
        assert d == pytest.approx(full, abs=TOL64)


# ----------------------------------------------------------------------------
# Top-1 IoU and Recall@k against loops; unscored samples
# ----------------------------------------------------------------------------


def test_top1_and_recall_match_loops():
    rng = np.random.default_rng(70)
    scores, iou, offsets = ragged(rng, 60, tied=True)  # ties: stable order matters
    top1 = top1_iou(scores, iou, offsets)
    for s, y, t in zip(split(scores, offsets), split(iou, offsets), top1):
        if (y > 0).any():
            assert t == loop_top1(s, y)
        else:
            assert np.isnan(t)
    for k, threshold in [(1, 0.5), (3, 0.5), (5, 0.3), (300, 0.9)]:
        rec = recall_at_k(scores, iou, offsets, k=k, threshold=threshold)
        expected = [loop_recall(s, y, k, threshold) if (y > 0).any() else np.nan
                    for s, y in zip(split(scores, offsets), split(iou, offsets))]
        np.testing.assert_array_equal(rec, expected)


def test_unscored_samples_are_nan_excluded_and_counted():
    # samples: scored, empty, all-zero IoU, scored, empty, all-zero IoU
    scores = np.array([0.1, 0.9, 0.4, 0.3, 0.2, 0.5, 0.6, 0.7, 0.8])
    iou = np.array([0.7, 0.2, 0.0, 0.0, 0.1, 0.0, 0.9, 0.0, 0.0])
    offsets = np.array([0, 2, 2, 4, 7, 7, 9])
    unscored = np.array([False, True, True, False, True, True])
    for ties in ["stable", "average"]:
        for values in [ndcg_at_k(scores, iou, offsets, k=3, ties=ties), top1_iou(scores, iou, offsets, ties=ties),
                       recall_at_k(scores, iou, offsets, k=2, ties=ties)]:
            np.testing.assert_array_equal(np.isnan(values), unscored)
        np.testing.assert_array_equal(idcg_at_k(iou, offsets, k=3)[unscored], 0.0)
        summary = evaluate(scores, iou, offsets, ties=ties)
        assert (summary.n_samples, summary.n_scored) == (6, 2)
        for key in METRIC_KEYS:
            np.testing.assert_array_equal(np.isnan(summary.per_sample[key]), unscored)
    summary = evaluate(scores, iou, offsets)
    # sample 0: order (0.9 -> 0.2, 0.1 -> 0.7); sample 3: (0.6 -> 0.9, 0.5, 0.2 -> 0.1)
    assert summary.metrics["top1_iou"] == pytest.approx((0.2 + 0.9) / 2, abs=TOL64)
    assert summary.metrics["recall@1"] == 0.5
    assert summary.metrics["recall@3"] == 1.0
    n0 = (0.2 + 0.7 / math.log2(3)) / (0.7 + 0.2 / math.log2(3))
    n3 = (0.9 + 0.1 / 2) / (0.9 + 0.1 / math.log2(3))
    assert summary.metrics["ndcg@10"] == pytest.approx((n0 + n3) / 2, abs=TOL64)
    assert summary.metrics["ndcg@5"] == pytest.approx((n0 + n3) / 2, abs=TOL64)


def test_no_scored_sample_gives_nan_means():
    summary = evaluate(np.array([0.3, 0.1]), np.array([0.0, 0.0]), np.array([0, 0, 2, 2]))
    assert (summary.n_samples, summary.n_scored) == (3, 0)
    assert all(np.isnan(summary.metrics[key]) for key in METRIC_KEYS)
    empty = evaluate(np.array([]), np.array([]), np.array([0]))
    assert (empty.n_samples, empty.n_scored) == (0, 0)
    assert all(np.isnan(empty.metrics[key]) and empty.per_sample[key].shape == (0,) for key in METRIC_KEYS)


@pytest.mark.parametrize("ties", ["stable", "average"])
def test_evaluate_agrees_with_the_functions(ties):
    rng = np.random.default_rng(80)
    scores, iou, offsets = ragged(rng, 50, tied=ties == "average", p_zero=0.9)
    summary = evaluate(scores, iou, offsets, ties=ties)
    assert isinstance(summary, MetricSummary)
    assert tuple(summary.metrics) == METRIC_KEYS == ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")
    expected = {
        "ndcg@5": ndcg_at_k(scores, iou, offsets, k=5, ties=ties),
        "ndcg@10": ndcg_at_k(scores, iou, offsets, k=10, ties=ties),
        "top1_iou": top1_iou(scores, iou, offsets, ties=ties),
        "recall@1": recall_at_k(scores, iou, offsets, k=1, threshold=0.5, ties=ties),
        "recall@3": recall_at_k(scores, iou, offsets, k=3, threshold=0.5, ties=ties),
    }
    scored = ~np.isnan(expected["ndcg@10"])
    assert summary.n_samples == 50 and summary.n_scored == scored.sum() and 0 < scored.sum() < 50
    for key, values in expected.items():
        np.testing.assert_array_equal(summary.per_sample[key], values)
        assert summary.metrics[key] == values[scored].mean()
    # counting unscored samples as 0 would give a smaller mean
    assert summary.metrics["ndcg@10"] > np.nan_to_num(expected["ndcg@10"]).mean()
    with pytest.raises(dataclasses.FrozenInstanceError):
        summary.n_scored = 0
    with pytest.raises(ValueError, match="read-only"):
        summary.per_sample["ndcg@10"][0] = 0.0


def test_ndcg_on_500k_pairs_is_vectorised():
    # One batched call over ~500k pairs (no per-sample Python loop in the
    # module); spot-check samples against sklearn.
    rng = np.random.default_rng(90)
    scores, iou, offsets = ragged(rng, 5000)
    assert offsets[-1] > 400_000
    got = ndcg_at_k(scores, iou, offsets, k=10)
    ideal = ndcg_at_k(iou, iou, offsets, k=10)
    scored = ~np.isnan(got)
    assert np.all((got[scored] >= 0) & (got[scored] <= 1 + TOL64))
    np.testing.assert_array_equal(ideal[scored], 1.0)
    for s in rng.choice(np.flatnonzero(scored & (np.diff(offsets) > 1)), 10, replace=False):
        sl = slice(offsets[s], offsets[s + 1])
        assert got[s] == pytest.approx(ndcg_score(iou[sl][None], scores[sl][None], k=10), abs=TOL64)


# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------

S2, Y2, O2 = np.array([0.3, 0.1]), np.array([0.5, 0.0]), np.array([0, 2])

ERRORS = [
    (lambda: discounts(0), ValueError, "`k` must be >= 1; found 0"),
    (lambda: ndcg_at_k(S2, Y2, O2, k=0), ValueError, "`k` must be >= 1; found 0"),
    (lambda: recall_at_k(S2, Y2, O2, k=-2), ValueError, "`k` must be >= 1; found -2"),
    (lambda: idcg_at_k(Y2, O2, k=2.0), TypeError, "`k` must be an integer; found float"),
    (lambda: dcg_at_k(S2, Y2, O2, k=True), TypeError, "`k` must be an integer; found bool"),
    (lambda: ndcg_at_k(S2, Y2, O2, gain="log"), ValueError, "`gain` must be one of ['exp2', 'linear']; found 'log'"),
    (lambda: idcg_at_k(Y2, O2, gain="exp"), ValueError, "`gain` must be one of ['exp2', 'linear']; found 'exp'"),
    (lambda: ranking(S2, O2, ties="random"), ValueError, "`ties` must be one of ['average', 'stable']; found 'random'"),
    (lambda: evaluate(S2, Y2, O2, ties=None), ValueError, "`ties` must be one of ['average', 'stable']; found None"),
    (lambda: ndcg_at_k(S2[:1], Y2, O2), ValueError, "`scores` must have offsets[-1] = 2 entries; found 1"),
    (lambda: top1_iou(S2, np.zeros(3), O2), ValueError, "`iou` must have offsets[-1] = 2 entries; found 3"),
    (lambda: ndcg_at_k(np.array([0.3, np.nan]), Y2, O2), ValueError, "`scores` must be finite; found nan at row 1"),
    (lambda: ranking(np.array([np.inf, 0.0]), O2), ValueError, "`scores` must be finite; found inf at row 0"),
    (lambda: dcg_at_k(S2, np.array([0.5, -0.1]), O2), ValueError, "`iou` must be >= 0; found -0.1 at row 1"),
    (lambda: dcg_at_k(S2, np.array([np.nan, 0.1]), O2), ValueError, "`iou` must be finite; found nan at row 0"),
    (lambda: ndcg_at_k(S2.reshape(2, 1), Y2, O2), ValueError, "`scores` must be a 1-D array; found shape (2, 1)"),
    (lambda: ndcg_at_k(np.array(["a", "b"]), Y2, O2), TypeError, "`scores` must be a real numeric array; found dtype <U1"),
    (lambda: ndcg_at_k(S2, Y2, np.array([1, 2])), ValueError, "`offsets` must start at 0; found offsets[0] = 1"),
    (lambda: ndcg_at_k(S2, Y2, np.array([0, 3, 2])), ValueError,
     "`offsets` must be non-decreasing; found offsets[1] = 3 > offsets[2] = 2"),
    (lambda: ndcg_at_k(S2, Y2, np.array([0.0, 2.0])), TypeError, "`offsets` must be an integer array; found dtype float64"),
    (lambda: ndcg_at_k(S2, Y2, np.array([], dtype=np.int64)), ValueError,
     "`offsets` must be a non-empty 1-D array; found shape (0,)"),
    (lambda: recall_at_k(S2, Y2, O2, threshold=np.nan), ValueError, "`threshold` must be finite; found nan"),
    (lambda: recall_at_k(S2, Y2, O2, threshold="0.5"), TypeError, "`threshold` must be a real number; found str"),
]


@pytest.mark.parametrize("call, exc, message", ERRORS, ids=[m for _, _, m in ERRORS])
def test_input_errors(call, exc, message):
    with pytest.raises(exc, match=re.escape(message)):
        call()
