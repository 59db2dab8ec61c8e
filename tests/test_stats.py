"""Sufficient statistics reproduce scores computed from the full features."""

from __future__ import annotations

import numpy as np
import pytest

from qmsr_oracle.stats import load_stats, read_stats, reduce_cache, write_stats
from solvers.projections import project_capped_simplex
from tests.cachegen import build_arrays, write_h5_cache


def _unit(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _full_scores(arrays, dtype, W):
    """cos(F, T) per pair straight from the stored D-dimensional features."""
    raw = _unit(np.asarray(arrays["raw"], dtype=dtype))
    ex = _unit(np.asarray(arrays["expert_features"], dtype=dtype))
    text = _unit(np.asarray(arrays["text"], dtype=dtype))
    off, ioff = arrays["candidate_offsets"], arrays["iou_offsets"]
    out = np.empty(ioff[-1])
    for s, (img, q) in enumerate(zip(arrays["sample_image"], arrays["sample_query"])):
        rows = slice(off[img], off[img + 1])
        w = W[ioff[s]:ioff[s + 1]]
        fused = (1 - w.sum(1))[:, None] * raw[rows] + np.einsum("ck,ckd->cd", w, ex[rows])
        out[ioff[s]:ioff[s + 1]] = fused @ text[q] / np.linalg.norm(fused, axis=1)
    return out


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_stats_scores_equal_full_feature_scores(tmp_path, dtype):
    rng = np.random.default_rng(7)
    arrays = build_arrays(rng, n_images=6, K=4, dim=24)
    path = write_h5_cache(tmp_path / f"c-{dtype}.h5", arrays, dtype=dtype)
    stats = reduce_cache(path, max_candidates=7)  # several chunks, some images alone
    n_pairs = arrays["iou_offsets"][-1]
    # random W in the capped simplex, with some rows on faces and at vertices
    W = project_capped_simplex(rng.normal(0.2, 0.6, size=(n_pairs, 4)))
    W[::5] = 0.0
    W[1::7] = np.eye(4)[rng.integers(0, 4, size=W[1::7].shape[0])]
    lam = np.concatenate([(1 - W.sum(1))[:, None], W], axis=1)
    G = stats.gram[stats.pair_candidate]
    from_stats = np.einsum("pk,pk->p", stats.a, lam) / np.sqrt(np.einsum("pk,pkl,pl->p", lam, G, lam))
    ref = _full_scores(arrays, dtype, W)
    # both are float64 evaluations of the same exact float16/float32 inputs: rounding ~1e-15
    np.testing.assert_allclose(from_stats, ref, rtol=0, atol=1e-9)
    assert np.max(np.abs(from_stats - ref)) < 1e-12


def test_gram_is_shared_by_the_queries_of_an_image(small_cache):
    path, arrays = small_cache
    stats = reduce_cache(path)
    assert stats.gram.shape == (arrays["candidate_offsets"][-1], 4, 4)
    np.testing.assert_allclose(np.diagonal(stats.gram, axis1=1, axis2=2), 1.0, atol=1e-14)
    # pair_candidate maps every pair to its image's candidate rows, in order
    for s, img in enumerate(arrays["sample_image"]):
        rows = stats.pair_candidate[arrays["iou_offsets"][s]:arrays["iou_offsets"][s + 1]]
        np.testing.assert_array_equal(rows, np.arange(arrays["candidate_offsets"][img], arrays["candidate_offsets"][img + 1]))


def test_stats_file_round_trip_and_load_stats_accepts_both(tmp_path, small_cache):
    path, _ = small_cache
    stats = reduce_cache(path)
    out = write_stats(stats, tmp_path / "stats.h5")
    back = read_stats(out)
    np.testing.assert_array_equal(back.gram, stats.gram)
    np.testing.assert_array_equal(back.a, stats.a)
    np.testing.assert_array_equal(back.split, stats.split)
    assert back.experts == stats.experts
    assert back.cache_path == path.resolve()
    np.testing.assert_array_equal(load_stats(out).a, load_stats(path).a)


def test_pairs_of_selects_split_rows(small_cache):
    path, arrays = small_cache
    stats = reduce_cache(path)
    test_rows = stats.select("test")
    np.testing.assert_array_equal(test_rows, np.flatnonzero(np.asarray(arrays["split"]) == "test"))
    rows, offsets = stats.pairs_of(test_rows)
    expect = np.concatenate([np.arange(arrays["iou_offsets"][s], arrays["iou_offsets"][s + 1]) for s in test_rows])
    np.testing.assert_array_equal(rows, expect)
    assert offsets[-1] == rows.size
