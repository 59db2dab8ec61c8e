"""End-to-end exact oracle on small caches: certificates, realised weights, nesting."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from qmsr_oracle import metrics
from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.oracle import SEPARATION_TOL, solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.targets import read_targets, targets_of_run, write_targets
from qmsr_oracle.verify import verify_targets
from tests.cachegen import build_arrays, write_h5_cache


@pytest.fixture(scope="module")
def oracle_cache(tmp_path_factory):
    rng = np.random.default_rng(11)
    arrays = build_arrays(rng, n_images=8, K=3, dim=12, spread=0.5, n_queries=4, samples_per_image=3)
    path = write_h5_cache(tmp_path_factory.mktemp("oracle") / "c.h5", arrays)
    return path, arrays, reduce_cache(path)


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_realised_weights_reach_the_certified_optimum(oracle_cache, space):
    path, arrays, stats = oracle_cache
    run = solve_space(stats, parse_space(space, stats.experts), split="all")
    scored = run.certified
    assert scored.sum() > 5
    wide = scored & (run.margin > SEPARATION_TOL)
    assert wide.sum() >= 3  # the comparison below is not vacuous
    np.testing.assert_allclose(run.ndcg[wide], run.bound[wide], rtol=0, atol=1e-12)
    # never above the certificate, and never below Raw
    raw = solve_space(stats, parse_space("raw", stats.experts), split="all")
    assert np.all(run.ndcg[scored] <= run.bound[scored] + 1e-12)
    assert np.all(run.bound[scored] >= raw.ndcg[scored] - 1e-12)
    # feasibility of the weights
    W = run.weights
    assert np.all(W >= 0) and np.all(W.sum(1) <= 1 + 1e-12)
    if space == "single":
        assert np.all((W > 0).sum(1) <= 1)


def test_spaces_nest(oracle_cache):
    _, _, stats = oracle_cache
    b = {s: solve_space(stats, parse_space(s, stats.experts), split="all").bound for s in ("single", "unrestricted")}
    sub = solve_space(stats, parse_space("unrestricted", stats.experts, experts=["E0"]), split="all").bound
    one = solve_space(stats, parse_space("single", stats.experts, experts=["E0"]), split="all").bound
    ok = np.isfinite(b["single"])
    # single ⊂ unrestricted; a subset ⊂ all; with one expert, single == unrestricted (same segment)
    assert np.all(b["single"][ok] <= b["unrestricted"][ok] + 1e-12)
    assert np.all(sub[ok] <= b["unrestricted"][ok] + 1e-12)
    np.testing.assert_allclose(one[ok], sub[ok], atol=1e-12)


def test_bound_is_not_beaten_by_dense_sampling(oracle_cache):
    """Sampled actions (grids of W per candidate) never exceed the certificate."""
    _, _, stats = oracle_cache
    run = solve_space(stats, parse_space("unrestricted", stats.experts), split="all")
    rng = np.random.default_rng(3)
    G = stats.gram[stats.pair_candidate[stats.pairs_of(run.samples)[0]]]
    a = stats.a[stats.pairs_of(run.samples)[0]]
    for _ in range(200):
        lam = rng.dirichlet(np.full(4, 0.3), size=a.shape[0])
        s = np.einsum("pk,pk->p", a, lam) / np.sqrt(np.einsum("pk,pkl,pl->p", lam, G, lam))
        nd = metrics.ndcg_at_k(s, run.iou, run.pair_offsets, k=10)
        ok = np.isfinite(run.bound)
        assert np.all(nd[ok] <= run.bound[ok] + 1e-12)


def test_targets_file_round_trip_and_verify(tmp_path, oracle_cache):
    path, _, stats = oracle_cache
    run = solve_space(stats, parse_space("single", stats.experts), split="all")
    out = write_targets(targets_of_run(run, cache_path=path), tmp_path / "t.h5")
    t = read_targets(out)
    assert t.space == "single" and t.solver == "exact" and t.experts == stats.experts
    np.testing.assert_array_equal(t.weights, run.weights)
    np.testing.assert_allclose(t.rho, run.weights.sum(1))
    on = t.rho > 0
    np.testing.assert_allclose(t.q[on], (t.weights[on] / t.rho[on, None]).astype(np.float32))
    assert np.all(t.q[~on] == 0)
    report = verify_targets(path, out)
    assert report.ok, report.verdict


def test_distillation_targets_library_call(oracle_cache):
    path, arrays, _ = oracle_cache
    t = distillation_targets(path, space="unrestricted", split="train")
    np.testing.assert_array_equal(t.index, np.flatnonzero(np.asarray(arrays["split"]) == "train"))
    assert t.bound is not None and t.offsets[-1] == t.weights.shape[0] == t.q.shape[0]


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_surrogate_run_never_beats_the_certificate_and_writes_targets(tmp_path, oracle_cache, space):
    path, _, stats = oracle_cache
    sp = parse_space(space, stats.experts)
    exact = solve_space(stats, sp, split="all")
    sur = solve_space(stats, sp, solver="surrogate", split="all", max_iter=40)
    ok = np.isfinite(exact.bound)
    assert sur.solver == "surrogate" and sur.bound is None
    assert np.all(sur.ndcg[ok] <= exact.bound[ok] + 1e-12)
    raw = solve_space(stats, parse_space("raw", stats.experts), split="all")
    assert np.all(sur.ndcg[ok] >= raw.ndcg[ok] - 1e-12)  # best iterate kept, never below Raw
    if space == "single":
        assert np.all((sur.weights > 0).sum(1) <= 1)
    out = write_targets(targets_of_run(sur, cache_path=path), tmp_path / "s.h5")
    t = read_targets(out)
    assert t.solver == "surrogate" and t.bound is None
    assert verify_targets(path, out).ok
