"""Issue 20 §3: more tie samples certified, by realising another list of equal gains when the search's list
needs a forced tie the realisation misses; every certified sample re-scored here from the features.

The ceiling: a sample whose every optimal list needs a candidate *moved* onto another candidate's score exactly
(a tie between two different stored features) has no floating-point realisation that survives re-scoring from the
features, so it stays bounded. ``tests._tie_reference`` computes, from the features, both the exact optimum (ties
anywhere) and the robust one (ties only at one shared stored feature): the tool certifies exactly the samples
whose robust optimum reaches the bound, on every world.
"""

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
from tests._tie_reference import best_ndcg
from tests._tie_world import dense_tie_arrays
from tests.cachegen import write_h5_cache
from tests.test_ties import NDCG_TOL, _cos, _interval, stored_samples, tie_world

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


def _pieces(path, space):
    """Per sample, from the stored features: ``(pieces, iou)`` for :func:`tests._tie_reference.best_ndcg` (each
    candidate's interval from ``tests.test_ties._interval`` and its robust points: Raw and every expert alone)."""
    out = []
    for t, Vs, y in stored_samples(path):
        pieces = []
        for V in Vs:
            lo, hi = _interval(V, t, space)
            pieces.append((lo, hi, [(_cos(v, t), v.tobytes()) for v in V]))
        out.append((pieces, y))
    return out


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_each_tie_world_certifies_every_sample_a_robust_list_reaches(worlds, space):
    """Per world: every bound is the exact optimum (brute force from the features), every certified sample's
    realised weights re-score to it, and the uncertified ones are exactly those whose every optimal list needs a
    fragile tie (robust optimum below the bound). At least 95% certified on each world whose robust ceiling allows
    it (the `ties` worlds), and pooled; the dense worlds sit at their ceiling (3 fragile samples in 59-60)."""
    n_cert = n_scored = 0
    for (path, arrays, stats), (kind, seed, _, _) in zip(worlds, WORLDS):
        run = solve_space(stats, parse_space(space, stats.experts), split="all")
        ref = _pieces(path, space)
        exact = np.array([best_ndcg(p, y) for p, y in ref])
        scored = np.isfinite(exact)
        np.testing.assert_array_equal(scored, np.isfinite(run.ndcg))
        np.testing.assert_allclose(run.bound[scored], exact[scored], rtol=0, atol=NDCG_TOL)
        for s in np.flatnonzero(run.certified):
            assert abs(_rescored_ndcg(arrays, run, s) - exact[s]) <= NDCG_TOL, (kind, seed, s)
        for s in np.flatnonzero(scored & ~run.certified):
            # no robust ranking beats bound - 1e-9: the best realisable list is strictly below the optimum
            assert best_ndcg(*ref[s], robust=True, floor=run.bound[s] - 1e-9) == -math.inf, (kind, seed, s)
            assert run.ndcg[s] < run.bound[s] - CERTIFY_TOL
        share = run.certified.sum() / scored.sum()
        if kind == "ties":
            assert share >= 0.95, (kind, seed, share)
        else:
            assert scored.sum() - run.certified.sum() <= 3, (kind, seed, share)
        n_cert += int(run.certified.sum())
        n_scored += int(scored.sum())
    assert n_cert >= 0.96 * n_scored, (n_cert, n_scored)


def test_the_robust_reference_sees_a_fragile_tie():
    """The reference itself: a candidate must move onto two fixed candidates' shared score (ties by index) to sit
    between them; the exact optimum has it, the robust one cannot. With the mover's Raw at that score (the same
    stored feature) the tie is robust."""
    fixed = (0.5, 0.5, [(0.5, b"A")])
    mover = (-0.9, 0.8, [(0.8, b"B"), (-0.9, b"C")])
    gain = np.array([1.0, 0.5, 0.0])
    disc = 1 / np.log2(np.arange(3) + 2)
    idcg = 1.0 + 0.5 * disc[1]
    assert best_ndcg([fixed, mover, fixed], gain) == pytest.approx(1.0)  # 0, 1, 2 with 1 exactly at 0.5
    # robust: the mover first (0.8: 1, 0, 2) or last (0, 2, 1)
    assert best_ndcg([fixed, mover, fixed], gain, robust=True) == pytest.approx(max(0.5 + disc[1], 1.0 + 0.5 * disc[2]) / idcg)
    assert best_ndcg([fixed, mover, fixed], gain, robust=True, floor=0.99) == -math.inf
    at_raw = (-0.9, 0.5, [(0.5, b"A"), (-0.9, b"C")])
    assert best_ndcg([fixed, at_raw, fixed], gain, robust=True) == pytest.approx(1.0)
    other = (-0.9, 0.5, [(0.5, b"D"), (-0.9, b"C")])  # the same score from another stored feature: fragile
    assert best_ndcg([fixed, other, fixed], gain, robust=True) < 0.99
    # the index order: a mover of lower index cannot tie in after the first fixed one, even exactly: 1, 2, 0
    assert best_ndcg([mover, fixed, fixed], np.array([0.5, 1.0, 0.0])) == pytest.approx((1.0 + 0.5 * disc[2]) / idcg)


def test_gain_assignments_keep_every_gain_in_place():
    """Every list keeps the gain of each position, none repeats or is the search's own; the unlisted same-gain
    candidate may enter; the count is the product of the groups' permutations (less duplicates) and the cap holds."""
    gain = np.array([0.5, 0.0, 0.5, 0.9, 0.5, 0.0])
    listed = np.array([3, 0, 2, 1])  # 4 (gain 0.5) and 5 (gain 0) unlisted, k = 4
    alts = exact_mod._gain_assignments(listed, gain)
    keys = {a.tobytes() for a in alts}
    assert len(keys) == len(alts) and listed.tobytes() not in keys
    assert all(np.array_equal(gain[a], gain[listed]) and np.unique(a).size == a.size for a in alts)
    # 0.5: 3 candidates over 2 listed slots (3 * 2 lists); 0: 2 over 1 listed slot (2 lists); less the original
    assert len(alts) == 3 * 2 * 2 - 1
    assert any(4 in a for a in alts) and any(5 in a for a in alts)
    assert len(exact_mod._gain_assignments(listed, gain, limit=5)) == 5
    assert exact_mod._gain_assignments(np.array([3, 0]), np.array([0.5, 0.0, 0.2, 0.9])) == []
    # many candidates of one gain outside the list: lazily generated, capped, no repeats (was a hang)
    many = np.zeros(400)
    many[:3] = [1.0, 0.9, 0.8]
    alts = exact_mod._gain_assignments(np.arange(10), many)
    assert len(alts) == exact_mod._MAX_ASSIGNMENTS and len({a.tobytes() for a in alts}) == len(alts)
    assert all(np.array_equal(a[:3], [0, 1, 2]) for a in alts)


def test_fragile_tie_is_only_a_tie_off_the_stored_features():
    """Equal scores of different gains in the top k are fragile unless both sit at one stored feature (a unit
    ``lam``) with the same dot and Gram diagonal; equal gains, or a tie below the top k, never matter."""
    G = np.tile(np.eye(3), (3, 1, 1))
    a = np.array([[0.5, 0.1, 0.2], [0.5, 0.1, 0.2], [0.3, 0.5, 0.4]])
    raw = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    sc = np.array([0.5, 0.5, 0.1])
    gain = np.array([0.2, 0.9, 0.0])
    assert not exact_mod._fragile_tie(G, a, raw, sc, gain, 10)  # both at Raw, one stored row
    mixed = raw.copy()
    mixed[1] = [0.3, 0.7, 0.0]
    assert exact_mod._fragile_tie(G, a, mixed, sc, gain, 10)  # the second moved onto the first's score
    assert not exact_mod._fragile_tie(G, a, mixed, sc, np.array([0.9, 0.9, 0.0]), 10)  # equal gains
    low = np.array([0.5, 0.5, 0.9])
    assert exact_mod._fragile_tie(G, a, mixed, low, gain, 2) and not exact_mod._fragile_tie(G, a, mixed, low, gain, 1)
    other = a.copy()
    other[1, 0] = np.nextafter(0.5, 1.0)  # another stored feature that happens to score the same
    assert exact_mod._fragile_tie(G, other, raw, sc, gain, 10)
    vertex = raw.copy()
    vertex[1] = [0.0, 0.0, 1.0]
    assert exact_mod._fragile_tie(G, a, vertex, sc, gain, 10)  # expert 2 of the second: its dot 0.2, not 0.5
    a2 = a.copy()
    a2[1, 2] = 0.5
    assert not exact_mod._fragile_tie(G, a2, vertex, sc, gain, 10)


def test_assignment_search_certifies_a_sample_the_reorderings_miss(worlds, monkeypatch):
    """On the `ties` world of seed 1 one sample's optimal list is realisable only by swapping two equal-gain
    candidates that are not next to each other: without the assignment search it stays bounded."""
    path, arrays, stats = worlds[4]
    assert WORLDS[4][:2] == ("ties", 1)
    for space in ("single", "unrestricted"):
        sp = parse_space(space, stats.experts)
        run = solve_space(stats, sp, split="all")
        with monkeypatch.context() as m:
            m.setattr(exact_mod, "_gain_assignments", lambda *args, **kw: [])
            old = solve_space(stats, sp, split="all")
        gained = np.flatnonzero(run.certified & ~old.certified)
        assert gained.size >= 1 and not np.any(old.certified & ~run.certified)
        for s in gained:
            assert _rescored_ndcg(arrays, run, s) >= run.bound[s] - 1e-12
