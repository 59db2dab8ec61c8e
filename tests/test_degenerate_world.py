"""Issue 20 §4: degenerate samples get the best weights known (never Raw when better is known), and the
analyses' game is monotone by construction, with each subset's count of bounded samples."""

from __future__ import annotations

import numpy as np
import pytest

import qmsr_oracle.oracle._exact as exact_mod
from qmsr_oracle import metrics
from qmsr_oracle.analyses._game import SubsetGame
from qmsr_oracle.analyses.removal import removal_curves
from qmsr_oracle.oracle import CERTIFY_TOL, solve_space
from qmsr_oracle.reports.analyses import removal_markdown
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.targets import targets_of_run, write_targets
from qmsr_oracle.verify import verify_targets
from tests._degenerate_world import write_degenerate_cache

SPACES = ("single", "unrestricted")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    path = write_degenerate_cache(tmp_path_factory.mktemp("degworld") / "c.h5", seed=20, n_images=14, K=3)
    return path, reduce_cache(path)


@pytest.mark.parametrize("space", SPACES)
def test_degenerate_samples_get_at_least_the_surrogates_mean(world, tmp_path, space):
    """An expert equal to -Raw on one candidate per image (with duplicates, zero-width candidates and signed
    zeros): the exact run's realised mean is at least the surrogate's, no bounded sample is below Raw, the
    degenerate ones are bounded with a gap, and the targets verify from the features."""
    path, stats = world
    sp = parse_space(space, stats.experts)
    ex = solve_space(stats, sp, split="all")
    su = solve_space(stats, sp, split="all", solver="surrogate")
    raw = solve_space(stats, parse_space("raw", stats.experts), split="all")
    scored = np.isfinite(ex.ndcg)
    bounded = scored & ~ex.certified
    assert ex.status == "degenerate" and ex.n_degenerate >= 5 and ex.n_bounded >= ex.n_degenerate
    assert ex.summary.metrics["ndcg@10"] >= su.summary.metrics["ndcg@10"]
    assert np.all(ex.ndcg[bounded] >= raw.ndcg[bounded])
    assert np.sum(ex.ndcg[bounded] > raw.ndcg[bounded]) >= ex.n_degenerate // 2  # not parked at Raw
    assert np.all(ex.bound[bounded] >= ex.ndcg[bounded] + CERTIFY_TOL) and ex.mean_gap > 0
    assert np.all(ex.ndcg[ex.certified] >= ex.bound[ex.certified] - CERTIFY_TOL)
    report = verify_targets(path, write_targets(targets_of_run(ex, cache_path=path), tmp_path / "t.h5"))
    assert report.ok, report.verdict


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = write_degenerate_cache(tmp_path_factory.mktemp("degsmall") / "c.h5", seed=21, n_images=6, K=3)
    return path, reduce_cache(path)


def _subsets(K):
    return range(1 << K)


@pytest.mark.parametrize("space", SPACES)
def test_the_game_is_monotone_and_says_which_values_are_bounds(small, space):
    """Per subset, v(S | {e}) >= v(S); backward and forward curves are monotone; values do not depend on the
    order subsets are asked in (nor on reuse); each subset says how many of its samples are bounded, the same
    with reuse (a bounded sample's value is never reused as its optimum).

    Two orders on two games: the reused game is asked in the removal curves' order (the full set, the
    leave-one-out pairs, then the greedy walks: with K = 3 they ask every subset), the fresh one
    (``reuse=False``) from the smallest subset up. (The largest-first order of exact Shapley is checked
    against fresh runs on the hostile caches of ``tests/test_analyses_reuse.py``.)"""
    _, stats = small
    game = SubsetGame(stats, space=space, split="all")
    K = game.K
    curves = removal_curves(game)
    assert sorted(game.known_masks()) == list(_subsets(K))  # the curves asked every subset
    values = {m: game.value(m) for m in _subsets(K)}  # memoised: the values the curves were built from
    up = SubsetGame(stats, space=space, split="all", reuse=False)
    assert {m: up.value(m) for m in _subsets(K)} == values
    assert {m: up.n_bounded(m) for m in _subsets(K)} == {m: game.n_bounded(m) for m in _subsets(K)}
    for m in _subsets(K):
        for e in range(K):
            assert values[m | 1 << e] >= values[m] - CERTIFY_TOL, (m, e)
    assert game.n_bounded(0) == 0 and game.n_bounded((1 << K) - 1) > 0
    assert game.closure_solves > 0
    seq = [curves.full] + [v for _, v in curves.backward]
    assert all(b <= a + CERTIFY_TOL for a, b in zip(seq, seq[1:]))
    seq = [curves.raw] + [v for _, v in curves.forward]
    assert all(b >= a - CERTIFY_TOL for a, b in zip(seq, seq[1:]))
    assert all(v <= curves.full + CERTIFY_TOL for v in curves.leave_one_out.values())
    d = curves.as_dict()
    assert d["n_bounded"] == game.n_bounded((1 << K) - 1) > 0
    assert [b["n_bounded"] for b in d["backward"]][-1] == 0  # Raw alone
    assert set(d["leave_one_out_n_bounded"]) == set(game.players)
    md = removal_markdown({**d, "experts": list(game.players)}, command="test")
    assert "†" in md and "a lower bound" in md


def _park_at_raw(space, G, a, iou, gain, offsets, idcg, samples, weights, scores, realised, k):
    """The former treatment of an unproven degenerate sample (kept at Raw): a solver whose bounded values fall
    below those of smaller subsets, which the game must still close (issue 20 §4's world)."""
    from solvers.intervals import score_rows

    for s in samples:
        r0, r1 = int(offsets[s]), int(offsets[s + 1])
        lam = np.zeros((r1 - r0, a.shape[1]))
        lam[:, 0] = 1.0
        weights[r0:r1] = 0.0
        scores[r0:r1] = score_rows(G[r0:r1], a[r0:r1], lam)
        realised[s] = metrics.dcg_at_k(scores[r0:r1], gain[r0:r1], np.array([0, r1 - r0]), k=k)[0] / idcg[s]


@pytest.mark.parametrize("space", SPACES)
def test_bounded_samples_take_the_best_value_over_subsets(small, monkeypatch, space):
    """The closure itself, on a solver that parks bounded samples at Raw: a bounded sample's value over S is
    the largest realised over the subsets of S, which raises v(all) here, and the game stays monotone (without
    the closure v(all) < v(all but one) here)."""
    _, stats = small
    monkeypatch.setattr(exact_mod, "_best_known", _park_at_raw)
    game = SubsetGame(stats, space=space, split="all", reuse=False)
    K = game.K
    full = (1 << K) - 1
    own = {m: solve_space(stats, game._space(m), split="all").ndcg if m else
           solve_space(stats, parse_space("raw", stats.experts), split="all").ndcg for m in _subsets(K)}
    run = solve_space(stats, game._space(full), split="all")
    scored = np.isfinite(run.ndcg)
    per = np.where(run.certified, run.ndcg, np.max(np.stack([own[m] for m in _subsets(K)]), axis=0))
    assert game.value(full) == float(per[scored].mean())
    assert np.sum(per[scored] > run.ndcg[scored]) >= 2  # the closure raised samples here
    assert max(float(own[full & ~(1 << e)][scored].mean()) for e in range(K)) > float(run.ndcg[scored].mean())
    values = {m: game.value(m) for m in _subsets(K)}
    for m in _subsets(K):
        for e in range(K):
            assert values[m | 1 << e] >= values[m] - CERTIFY_TOL, (m, e)


def test_the_fallback_gives_the_same_bits_whatever_the_torch_threads(small):
    """The degenerate fallback's surrogate runs on one torch thread, as every surrogate solve: the caller's
    thread count (the machine's default) changes no bit of the weights."""
    import torch

    _, stats = small
    sp = parse_space("unrestricted", stats.experts)
    before = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            runs.append(solve_space(stats, sp, split="all"))
            assert torch.get_num_threads() == threads          # restored after the solve
    finally:
        torch.set_num_threads(before)
    assert runs[0].n_degenerate > 0
    assert np.array_equal(runs[0].weights, runs[1].weights) and np.array_equal(runs[0].ndcg, runs[1].ndcg,
                                                                               equal_nan=True)
