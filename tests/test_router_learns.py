"""The default training learns what its inputs show (issue 19 §5).

A tiny planted world built here: every image carries one degradation w of three, a strong direction
u_w added to its Raw features together with heavy semantic noise (Raw ranks the true object first on
about half the samples). Expert w removes it (its features are the clean ones); the other experts keep
the degradation and add noise. The right expert is therefore a function of the Raw feature, and the
exact oracle routes every mask to it. Default training (``TrainConfig()``: its epochs, architecture and
lambdas) must capture most of the oracle's gain on test and route most masks to the right expert; a
router that did not learn (untrained weights) fails both bars, so they are not met by chance.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qmsr_oracle import load_stats
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.router import TrainConfig, evaluate_router, train_router
from qmsr_oracle.router.data import load_split
from qmsr_oracle.router.train import routed_scores
from qmsr_oracle.targets import write_targets
from tests.cachegen import write_h5_cache

torch.set_num_threads(1)

GAIN_BAR = 0.8      # share of the oracle's NDCG@10 gain over Raw (the issue asks >= 40 %)
RIGHT_BAR = 0.8     # share of the test masks fused with the right expert


def planted(rng, *, n_images=150, K=3, D=16, n_queries=12, per_image=2, noise=2.5):
    """Arrays of the planted world and each candidate's degradation."""
    basis = np.linalg.qr(rng.standard_normal((D, D)))[0]
    u, sem = basis[:, :K].T, basis[:, K:]          # degradation directions; the semantic subspace
    text = rng.standard_normal((n_queries, D - K)) @ sem.T
    scale = np.linalg.norm(text, axis=1).mean()
    counts = rng.integers(6, 11, size=n_images)
    off = np.concatenate([[0], np.cumsum(counts)])
    n = int(off[-1])
    raw, exp, w_of = np.zeros((n, D)), np.zeros((n, K, D)), np.zeros(n, dtype=np.int64)
    s_img, s_q, ious = [], [], []
    for i in range(n_images):
        w, c = int(rng.integers(K)), int(counts[i])
        clean = rng.standard_normal((c, D - K)) @ sem.T
        qs = rng.choice(n_queries, size=per_image, replace=False)
        for j, q in enumerate(qs):                  # candidate j is query q's object
            clean[j] = text[q] + 0.3 * rng.standard_normal(D - K) @ sem.T
        deg = (clean + 8.0 / np.sqrt(D) * np.linalg.norm(clean, axis=1, keepdims=True) * u[w]
               + noise * scale / np.sqrt(D - K) * rng.standard_normal((c, D - K)) @ sem.T)
        r = slice(off[i], off[i + 1])
        raw[r], w_of[r] = deg, w
        for e in range(K):
            exp[r, e] = (clean + 0.05 * rng.standard_normal((c, D)) if e == w
                         else deg + 1.2 * scale / np.sqrt(D) * rng.standard_normal((c, D)))
        for j, q in enumerate(qs):
            iou = np.zeros(c, dtype=np.float32)
            iou[j] = 0.9
            s_img.append(i), s_q.append(q), ious.append(iou)
    arrays = dict(experts=[f"E{e}" for e in range(K)], candidate_offsets=off, raw=raw, expert_features=exp,
                  text=text, labels=[f"label{q}" for q in range(n_queries)], sample_image=np.array(s_img),
                  sample_query=np.array(s_q), iou=np.concatenate(ious),
                  iou_offsets=np.concatenate([[0], np.cumsum([len(v) for v in ious])]),
                  split=np.array(["train", "train", "val", "test"])[np.arange(len(s_img)) % 4])
    return arrays, w_of


@pytest.fixture(scope="module", params=[0, 1])
def world(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"planted{request.param}")
    arrays, w_of = planted(np.random.default_rng(request.param))
    cache = write_h5_cache(d / "c.h5", arrays)
    targets = write_targets(distillation_targets(cache, space="single", split="train"), d / "t.h5")
    return cache, targets, w_of


def _scores(cache, router, w_of):
    ev = evaluate_router(cache, router, split="test")
    st = load_stats(cache)
    samples = st.select("test")
    data = load_split(st, samples, cols=np.arange(st.K + 1), cache_path=cache)
    tau = float(router.meta["tau_rho"])
    _, _, q, rho = routed_scores(router, data, tau)
    rows, _ = st.pairs_of(samples)
    right = (q.argmax(axis=1) == w_of[st.pair_candidate[rows]]) & (rho >= tau) & (rho > 0)
    return ev, float(right.mean())


def test_the_world_is_what_it_claims(world):
    cache, _, _ = world
    st = load_stats(cache)
    from qmsr_oracle import parse_space, solve_space
    raw = solve_space(st, parse_space("raw", st.experts)).summary.metrics["ndcg@10"]
    oracle = solve_space(st, parse_space("single", st.experts)).summary.metrics["ndcg@10"]
    assert raw < 0.85 and oracle > raw + 0.15       # Raw misranks; a single expert per mask repairs it


def test_default_training_captures_the_oracle_gain_and_routes_right(world):
    cache, targets, w_of = world
    res = train_router(cache, targets, config=TrainConfig(), log=None)
    ev, right = _scores(cache, res.router, w_of)
    assert ev.oracle_gain_share >= GAIN_BAR, ev.rows
    assert right >= RIGHT_BAR
    assert ev.paired["router-raw"]["mean"] > 3 * ev.paired["router-raw"]["se"]


def test_an_untrained_router_fails_the_bars(world):
    cache, targets, w_of = world
    res = train_router(cache, targets, config=TrainConfig(epochs=1, lr=1e-9), log=None)
    ev, right = _scores(cache, res.router, w_of)
    assert ev.oracle_gain_share < GAIN_BAR and right < 0.6
