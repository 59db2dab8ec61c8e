"""Reuse across expert subsets (issue 9 §1): intervals and values equal fresh runs, bit for bit.

For every subset, in two orders (largest first, as removal and exact
Shapley go, and permutation prefixes from small to large, as sampled
Shapley goes), the reused game's per-sample NDCG@10 must equal a fresh
``solve_space --experts S`` run's, and every interval the game holds as
reusable over ``S`` must equal ``space_intervals`` computed from scratch
over ``S`` (lo, hi and both attaining points). The caches are hostile: a
duplicated expert (a singular Gram: the NNLS optimum is not unique), an
expert equal to Raw, an expert equal to -Raw (degenerate rows), duplicated
candidates with equal IoUs (exact ties), and all-zero samples.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from qmsr_oracle import load_stats, parse_space, solve_space
from qmsr_oracle.analyses import SubsetGame
from qmsr_oracle.oracle._exact import space_intervals
from tests.cachegen import build_arrays, write_h5_cache


def _hostile(rng, K=4):
    arrays = build_arrays(rng, n_images=8, K=K, dim=10, n_queries=4, samples_per_image=2,
                          counts=rng.integers(3, 12, 8), split=False, spread=0.5)
    raw, ex = arrays["raw"], arrays["expert_features"]
    ex[:, 1] = ex[:, 0]  # expert 1 duplicates expert 0 everywhere
    n = raw.shape[0]
    ex[: n // 3, 2] = raw[: n // 3]  # expert 2 equals Raw on a third of the candidates
    ex[n // 2: n // 2 + 4, 3] = -raw[n // 2: n // 2 + 4]  # expert 3 = -Raw on four: degenerate rows
    off = arrays["candidate_offsets"]
    raw[off[0] + 1], ex[off[0] + 1] = raw[off[0]], ex[off[0]]  # two identical candidates on image 0
    iou, io = arrays["iou"], arrays["iou_offsets"]
    for s, img in enumerate(arrays["sample_image"]):
        if img == 0:
            iou[io[s]:io[s] + 2] = 0.5  # ... with equal IoUs: an exact tie
    iou[io[3]:io[4]] = 0.0  # one sample scores nothing
    return arrays


@pytest.fixture(scope="module", params=[3, 17])
def hostile(request, tmp_path_factory):
    arrays = _hostile(np.random.default_rng(request.param))
    path = write_h5_cache(tmp_path_factory.mktemp("reuse") / "hostile.h5", arrays)
    return load_stats(path)


def _orders(K, rng):
    """Subsets largest first, then permutation prefixes (small to large) of three random orders."""
    down = sorted(range(1 << K), key=lambda m: (-bin(m).count("1"), m))
    ups = []
    for _ in range(3):
        order, m = rng.permutation(K), 0
        for i in order:
            m |= 1 << int(i)
            ups.append(m)
    return down, ups


def _check_game(stats, space, masks, fresh_runs):
    """``fresh_runs``: ``{mask: solve_space run over mask}``, filled here, shared by the orders of one test (the
    reference run of a subset is the same whichever order asks for it: it is computed once)."""
    game = SubsetGame(stats, space=space, split="all")
    seen = {0}
    for mask in masks:
        names = list(game.names_of(mask))
        v = game.value(mask)
        if mask in seen:  # memoised (the source may be gone)
            continue
        seen.add(mask)
        sp = parse_space(space, stats.experts, experts=names)
        if mask not in fresh_runs:
            fresh_runs[mask] = solve_space(stats, sp, split="all")
        run = fresh_runs[mask]
        assert v == run.summary.metrics["ndcg@10"], (space, names)
        src = next(s for s in game._sources + [game._full_source] if s.mask == mask)
        assert np.array_equal(src.ndcg, run.ndcg, equal_nan=True), (space, names)
        # every row held as reusable is the fresh interval over S, bit for bit
        pairs, _ = stats.pairs_of(game.rows)
        iv = space_intervals(sp, stats.gram[stats.pair_candidate[pairs]], stats.a[pairs])
        ok = src.ok
        for name in ("lo", "hi", "lam_lo", "lam_hi"):
            assert np.array_equal(getattr(src, name)[ok], getattr(iv, name)[ok]), (space, names, name)
        assert not iv.degenerate[ok].any()
    return game


@pytest.mark.parametrize("space", ["unrestricted", "single"])
def test_reused_intervals_and_values_equal_fresh_runs_on_hostile_caches(hostile, space):
    stats = hostile
    pairs, _ = stats.pairs_of(stats.select("all"))
    full = parse_space(space, stats.experts)
    assert space_intervals(full, stats.gram[stats.pair_candidate[pairs]], stats.a[pairs]).degenerate.any()
    down, ups = _orders(len(stats.experts), np.random.default_rng(5))
    fresh_runs = {}
    for masks in (down, ups):
        game = _check_game(stats, space, masks, fresh_runs)
        fresh = SubsetGame(stats, space=space, split="all", reuse=False)
        for m in masks:
            assert fresh.value(m) == game.value(m)
        # the candidate rule saves interval computations on top of the sample rule
        assert game.interval_solves < fresh.interval_solves
        assert game.search_solves <= fresh.search_solves


@pytest.mark.parametrize("space", ["unrestricted", "single"])
def test_counts_are_the_rows_and_samples_solved_again(hostile, space):
    """After the full set, a leave-one-out subset searches exactly the samples both rules miss, and
    computes exactly those samples' rows whose full-set interval does not hold."""
    stats = hostile
    game = SubsetGame(stats, space=space, split="all")
    pairs, offsets = stats.pairs_of(game.rows)
    assert game.interval_solves == pairs.size and game.search_solves == game.rows.size
    src = game._full_source
    # each leave-one-out subset is asked of a game that has solved only the full set: a copy of ``game`` as
    # constructed (the same state as a new SubsetGame of the same arguments, without solving the full set again)
    for i in range(game.K):
        mask = game._full & ~(1 << i)
        g = copy.deepcopy(game, {id(stats): stats})  # ``game`` itself is asked nothing more
        assert g._full_source is not src and np.array_equal(g._full_source.need, src.need)
        assert (g.search_solves, g.interval_solves, g.known_masks()) == (game.search_solves, game.interval_solves,
                                                                        game.known_masks())
        lost = ~g._full_source.reusable(mask)
        sample_of = np.repeat(np.arange(game.rows.size), np.diff(offsets))
        changed = np.bincount(sample_of, weights=lost, minlength=game.rows.size) > 0
        by_value = (src.need >= 0) & (src.need & ~mask == 0)
        again = changed & ~by_value
        g.value(mask)
        assert g.search_solves - game.rows.size == again.sum()
        assert g.interval_solves - pairs.size == (lost & again[sample_of]).sum()


def test_solve_space_with_given_intervals_is_the_plain_run_and_checks_them(hostile):
    stats = hostile
    rows = stats.select("all")
    pairs, _ = stats.pairs_of(rows)
    G, a = stats.gram[stats.pair_candidate[pairs]], stats.a[pairs]
    for space in ("unrestricted", "single"):
        sp = parse_space(space, stats.experts, experts=list(stats.experts[1:]))
        plain = solve_space(stats, sp, split="all")
        given = solve_space(stats, sp, split="all", intervals=space_intervals(sp, G, a))
        for name in ("ndcg", "bound", "scores", "weights"):
            assert np.array_equal(getattr(plain, name), getattr(given, name), equal_nan=True), name
        # the intervals are trusted: other ones give another answer (here: Raw's zero-width intervals)
        iv = space_intervals(parse_space(space, stats.experts, experts=[]), G, a)
        assert np.array_equal(solve_space(stats, sp, split="all", intervals=iv).ndcg,
                              solve_space(stats, parse_space("raw", stats.experts), split="all").ndcg, equal_nan=True)
    with pytest.raises(ValueError, match="one row per candidate pair"):
        solve_space(stats, sp, samples=rows[:2], intervals=space_intervals(sp, G, a))
    with pytest.raises(ValueError, match="exact solver"):
        solve_space(stats, sp, split="all", solver="surrogate", intervals=space_intervals(sp, G, a))
