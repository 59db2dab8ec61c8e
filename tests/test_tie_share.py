"""Issue 20 §3: more tie samples certified, by realising another order of equal gains when the search's order
needs a forced tie the realisation misses; every certified sample re-scored here from the features."""

from __future__ import annotations

import math

import numpy as np
import pytest

import qmsr_oracle.oracle._exact as exact_mod
from qmsr_oracle.oracle import CERTIFY_TOL, solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.targets import targets_of_run, write_targets
from qmsr_oracle.verify import verify_targets
from tests._tie_world import dense_tie_arrays
from tests.cachegen import write_h5_cache
from tests.test_ties import tie_world

WORLDS = [("dense", 0, 16, "float32"), ("dense", 1, 64, "float16"), ("dense", 2, 16, "float32"),
          ("ties", 0, 16, "float32"), ("ties", 1, 16, "float32"), ("ties", 2, 64, "float16")]


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    root = tmp_path_factory.mktemp("tieshare")
    out = []
    for kind, seed, D, dtype in WORLDS:
        arrays = dense_tie_arrays(seed, D=D, dtype=dtype) if kind == "dense" else \
            tie_world(seed, D=D, dtype=dtype, n_images=40)[0]
        path = write_h5_cache(root / f"{kind}{seed}.h5", arrays, dtype=dtype)
        out.append((path, arrays, reduce_cache(path)))
    return out


def _fdot(x, y):
    return math.fsum(float(p) for p in np.asarray(x, np.float64) * np.asarray(y, np.float64))


def _rescored_ndcg(arrays, run, s, k=10):
    """NDCG@k of sample ``s``'s realised weights, re-scored here from the stored features (fsum dots; equal
    fused vectors give equal scores, ranked by candidate index)."""
    img = int(arrays["sample_image"][s])
    c0, c1 = int(arrays["candidate_offsets"][img]), int(arrays["candidate_offsets"][img + 1])
    t = np.asarray(arrays["text"][arrays["sample_query"][s]], np.float64)
    t = t / math.sqrt(_fdot(t, t))
    r0, r1 = run.pair_offsets[s], run.pair_offsets[s + 1]
    scores = []
    for j, c in enumerate(range(c0, c1)):
        V = np.concatenate([np.asarray(arrays["raw"][c], np.float64)[None],
                            np.asarray(arrays["expert_features"][c], np.float64)])
        V = V / np.sqrt(np.array([_fdot(v, v) for v in V]))[:, None]
        w = run.weights[r0 + j]
        lam = np.concatenate([[1.0 - w.sum()], w])
        F = lam[0] * V[0]
        for e in range(1, V.shape[0]):
            F = F + lam[e] * V[e]
        scores.append(_fdot(F, t) / math.sqrt(_fdot(F, F)))
    y = np.asarray(arrays["iou"][arrays["iou_offsets"][s]:arrays["iou_offsets"][s + 1]], np.float64)
    order = np.lexsort((np.arange(len(scores)), -np.array(scores)))[:k]
    disc = 1.0 / np.log2(np.arange(2, order.size + 2))
    ideal = np.sort(y)[::-1][:k]
    return float(np.sum(y[order] * disc) / np.sum(ideal * disc[:ideal.size]))


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_tie_worlds_certify_more_and_every_certificate_rescores(worlds, tmp_path, monkeypatch, space):
    """Over worlds of bitwise-shared Raw rows and zero-width candidates: at least 95% of the scored samples
    certified, more than without the retry over equal-gain orders, each certified sample's realised weights
    re-scored here from the features reaching its bound, and `verify` OK."""
    n_cert = n_scored = 0
    runs = []
    for path, arrays, stats in worlds:
        run = solve_space(stats, parse_space(space, stats.experts), split="all")
        runs.append(run)
        scored = np.isfinite(run.ndcg)
        n_cert += int(run.certified.sum())
        n_scored += int(scored.sum())
        for s in np.flatnonzero(run.certified):
            assert _rescored_ndcg(arrays, run, s) >= run.bound[s] - 1e-12, s
        report = verify_targets(path, write_targets(targets_of_run(run, cache_path=path), tmp_path / "t.h5"))
        assert report.ok, report.verdict
    assert n_cert >= 0.95 * n_scored, (n_cert, n_scored)
    monkeypatch.setattr(exact_mod, "_retry_ties", lambda *args, **kw: None)
    before = sum(int(solve_space(st, parse_space(space, st.experts), split="all").certified.sum())
                 for _, _, st in worlds)
    assert n_cert > before
    # the retry only ever replaces a short realisation by one that reaches the bound
    for (path, arrays, stats), run in zip(worlds, runs):
        old = solve_space(stats, parse_space(space, stats.experts), split="all")
        changed = np.flatnonzero(~np.isclose(old.ndcg, run.ndcg, rtol=0, atol=0, equal_nan=True))
        assert np.all(run.certified[changed] & ~old.certified[changed])
        assert np.all(run.ndcg[changed] >= run.bound[changed] - CERTIFY_TOL)
