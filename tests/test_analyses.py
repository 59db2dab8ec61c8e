"""Analyses of the action space: removal curves, Shapley values, complementary rescue.

References are independent: removal values against the oracle run with
``--experts`` (``solve_space`` on each subset), Shapley values against
closed forms and against the average over all K! orders, complementarity
against a direct loop over the definition with its own DCG.
"""

from __future__ import annotations

import itertools
import json
import math
import re

import numpy as np
import pytest

from qmsr_oracle import load_stats, parse_space, solve_space
from qmsr_oracle.analyses import (SubsetGame, complementarity, expert_removal, expert_shapley, rescue_events,
                                  shapley_exact, shapley_permutation, summarise_events)
from qmsr_oracle.cli import main
from qmsr_oracle.targets import targets_of_run, write_targets
from tests.cachegen import build_arrays, write_h5_cache


@pytest.fixture(scope="module")
def game_cache(tmp_path_factory):
    """(path, stats) of a random cache with K = 4 experts, 16 samples, all in `all`."""
    rng = np.random.default_rng(909)
    arrays = build_arrays(rng, n_images=8, K=4, dim=12, n_queries=4, samples_per_image=2, counts=rng.integers(4, 12, 8), split=False)
    path = write_h5_cache(tmp_path_factory.mktemp("analyses") / "cache.h5", arrays)
    return path, load_stats(path)


def _oracle(stats, space, names, split="all"):
    """Mean NDCG@10 of the oracle run with `--experts names` (Raw for no expert)."""
    if not names:
        return solve_space(stats, parse_space("raw", stats.experts), split=split).summary.metrics["ndcg@10"]
    sp = parse_space(space, stats.experts, experts=list(names))
    return solve_space(stats, sp, split=split).summary.metrics["ndcg@10"]


def _run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


# ----------------------------------------------------------------------------
# removal


@pytest.mark.parametrize("space", ["unrestricted", "single"])
def test_removal_values_equal_the_oracle_run_with_experts(game_cache, space):
    _, stats = game_cache
    curves = expert_removal(stats, split="all", spaces=(space,))[space]
    E = stats.experts
    assert curves.full == _oracle(stats, space, E)
    assert curves.raw == _oracle(stats, space, ())
    for e in E:
        assert curves.leave_one_out[e] == _oracle(stats, space, [x for x in E if x != e])
    # backward elimination, re-derived greedily from independent oracle runs
    left = list(E)
    for removed, value in curves.backward:
        options = {e: _oracle(stats, space, [x for x in left if x != e]) for e in left}
        best = max(options.values())
        assert removed == next(e for e in left if options[e] == best)  # least costly, earliest on ties
        assert value == best
        left.remove(removed)
    assert left == [] and curves.backward[-1][1] == curves.raw
    have = []
    for added, value in curves.forward:
        options = {e: _oracle(stats, space, have + [e]) for e in E if e not in have}
        best = max(options.values())
        assert added == next(e for e in E if e in options and options[e] == best)
        assert value == best
        have.append(added)
    assert sorted(have) == sorted(E) and curves.forward[-1][1] == curves.full


@pytest.mark.parametrize("space", ["unrestricted", "single"])
def test_reuse_gives_the_numbers_of_fresh_runs_on_every_subset(game_cache, space):
    _, stats = game_cache
    reuse = SubsetGame(stats, space=space, split="all")
    fresh = SubsetGame(stats, space=space, split="all", reuse=False)
    K = reuse.K
    for mask in sorted(range(1 << K), key=lambda m: -bin(m).count("1")):
        assert reuse.value(mask) == fresh.value(mask), mask
    assert reuse.subsets_solved == fresh.subsets_solved == 1 << K
    # the reuse must actually save searches (and their intervals) on this cache
    assert reuse.search_solves < fresh.search_solves
    assert reuse.interval_solves < fresh.interval_solves
    assert fresh.search_solves == (1 << K) * stats.n_samples - stats.n_samples  # Raw needs no search


def test_removal_json_keys_are_the_contract(capsys, game_cache):
    path, stats = game_cache
    code, out, err = _run(capsys, "analyze", "removal", "--cache", str(path), "--split", "all", "--json", "--quiet")
    assert code == 0, err
    obj = json.loads(out)
    lib = expert_removal(stats, split="all")
    for data, curves in ((obj, lib["unrestricted"]), (obj["single"], lib["single"])):
        assert set(data) >= {"full", "leave_one_out", "backward", "forward"}
        assert data["full"] == curves.full
        assert data["leave_one_out"] == curves.leave_one_out
        assert [{k: b[k] for k in ("removed", "ndcg@10")} for b in data["backward"]] == [
            {"removed": e, "ndcg@10": v} for e, v in curves.backward]
        assert [{k: f[k] for k in ("added", "ndcg@10")} for f in data["forward"]] == [
            {"added": e, "ndcg@10": v} for e, v in curves.forward]
        # each subset says how many of its samples are lower bounds (issue 20 §4)
        assert all(isinstance(b["n_bounded"], int) for b in data["backward"] + data["forward"])
        assert data["n_bounded"] == curves.n_bounded["full"] and data["backward"][-1]["n_bounded"] == 0
        assert set(data["leave_one_out_n_bounded"]) == set(data["leave_one_out"])
        assert data["interval_solves"] > 0 and data["search_solves"] > 0


def test_removal_experts_restricts_the_game(game_cache):
    _, stats = game_cache
    two = [stats.experts[3], stats.experts[1]]
    curves = expert_removal(stats, split="all", experts=two, spaces=("unrestricted",))["unrestricted"]
    assert curves.players == (stats.experts[1], stats.experts[3])
    assert curves.full == _oracle(stats, "unrestricted", two)
    assert [e for e, _ in curves.backward] + [e for e, _ in curves.forward] != []
    assert {e for e, _ in curves.backward} == set(two)


# ----------------------------------------------------------------------------
# shapley on games with known values


def _brute_force_shapley(n, v):
    """The average marginal contribution over all n! orders (the definition)."""
    phi = np.zeros(n)
    orders = list(itertools.permutations(range(n)))
    for order in orders:
        mask = 0
        for i in order:
            phi[i] += v(mask | 1 << i) - v(mask)
            mask |= 1 << i
    return phi / len(orders)


def test_shapley_exact_on_closed_form_games():
    w = np.array([0.3, -0.1, 0.25, 0.05])
    additive = lambda m: float(sum(w[i] for i in range(4) if m >> i & 1))  # noqa: E731
    np.testing.assert_allclose(shapley_exact(4, additive), w, rtol=0, atol=1e-15)
    unanimity = lambda m: float(m & 0b1011 == 0b1011)  # noqa: E731  T = {0, 1, 3}: 1/|T| each
    np.testing.assert_allclose(shapley_exact(4, unanimity), [1 / 3, 1 / 3, 0, 1 / 3], rtol=0, atol=1e-15)
    rng = np.random.default_rng(5)
    table = rng.random(1 << 5)
    np.testing.assert_allclose(shapley_exact(5, table.__getitem__), _brute_force_shapley(5, table.__getitem__),
                               rtol=0, atol=1e-14)


def test_shapley_permutation_is_efficient_and_covers_the_exact_values():
    rng = np.random.default_rng(6)
    table = rng.random(1 << 4)
    exact = shapley_exact(4, table.__getitem__)
    est = shapley_permutation(4, table.__getitem__, n_permutations=3000, rng=1)
    # every order's contributions telescope to v(N) - v(0): the mean does too
    assert est.values.sum() == pytest.approx(table[15] - table[0], abs=1e-12)
    assert np.all((est.ci[:, 0] <= exact) & (exact <= est.ci[:, 1]))
    assert np.all(est.ci[:, 1] - est.ci[:, 0] < 0.05)
    again = shapley_permutation(4, table.__getitem__, n_permutations=3000, rng=1)
    assert np.array_equal(est.values, again.values)


def test_shapley_input_errors():
    with pytest.raises(ValueError, match=re.escape("`--permutations` must be an integer >= 2; found 1")):
        shapley_permutation(3, lambda m: 0.0, n_permutations=1)
    with pytest.raises(ValueError, match=re.escape("`n_permutations` or `time_budget` is required")):
        shapley_permutation(3, lambda m: 0.0)
    with pytest.raises(ValueError, match=re.escape("`n_players` must be a positive integer; found 0")):
        shapley_exact(0, lambda m: 0.0)


# ----------------------------------------------------------------------------
# shapley of the experts


def test_expert_shapley_exact_is_efficient_and_matches_sampling(game_cache):
    _, stats = game_cache
    exact = expert_shapley(stats, split="all", method="exact")
    assert exact.method == "exact" and exact.ci is None and exact.subsets_solved == 1 << stats.K
    assert exact.v_all == _oracle(stats, "unrestricted", stats.experts)
    assert exact.v_raw == _oracle(stats, "unrestricted", ())
    assert sum(exact.values.values()) == pytest.approx(exact.v_all - exact.v_raw, abs=1e-12)
    # independent: the definition over all K! orders, with v from oracle runs with --experts
    memo = {}

    def v(mask):
        if mask not in memo:
            memo[mask] = _oracle(stats, "unrestricted", [e for i, e in enumerate(stats.experts) if mask >> i & 1])
        return memo[mask]

    ref = _brute_force_shapley(stats.K, v)
    np.testing.assert_allclose([exact.values[e] for e in stats.experts], ref, rtol=0, atol=1e-12)
    sampled = expert_shapley(stats, split="all", method="permutation", n_permutations=2000, seed=3)
    assert sampled.method == "permutation" and sampled.n_permutations == 2000
    assert sum(sampled.values.values()) == pytest.approx(exact.v_all - exact.v_raw, abs=1e-12)
    for e in stats.experts:
        lo, hi = sampled.ci[e]
        assert lo <= exact.values[e] <= hi, e
        assert hi - lo < 0.25 * abs(exact.v_all - exact.v_raw)


def test_auto_falls_back_to_sampling_within_a_small_budget(game_cache):
    _, stats = game_cache
    lines = []
    res = expert_shapley(stats, split="all", method="auto", budget=1e-6, log=lines.append)
    assert res.method == "permutation" and res.n_permutations >= 2
    assert lines and "permutation" in lines[0] and "budget" in lines[0]
    big = expert_shapley(stats, split="all", method="auto", budget=1e6)
    assert big.method == "exact" and big.subsets_solved == 1 << stats.K


def test_shapley_json_and_experts_flag(capsys, game_cache):
    path, stats = game_cache
    names = ",".join(stats.experts[:2])
    code, out, err = _run(capsys, "analyze", "shapley", "--cache", str(path), "--split", "all", "--experts", names,
                          "--json", "--quiet")
    assert code == 0, err
    obj = json.loads(out)
    assert obj["method"] == "exact" and "method exact" in err
    assert set(obj["values"]) == set(stats.experts[:2]) and "ci" not in obj
    assert obj["v_all"] == _oracle(stats, "unrestricted", stats.experts[:2])
    for key in ("v_raw", "subsets_solved", "seconds"):
        assert key in obj
    assert obj["subsets_solved"] == 4
    code, out, _ = _run(capsys, "analyze", "shapley", "--cache", str(path), "--split", "all", "--experts", names,
                        "--method", "permutation", "--permutations", "5", "--json", "--quiet")
    assert code == 0 and set(json.loads(out)["ci"]) == set(stats.experts[:2])


# ----------------------------------------------------------------------------
# complementarity


def _dcg10(scores, gains):
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))  # stable ties: earlier first
    return sum(gains[j] / math.log2(r + 2) for r, j in enumerate(order[:10]))


def _cos(G, a, lam):
    return float(a @ lam / math.sqrt(lam @ G @ lam))


def _direct_counts(G, a, iou, offsets, W, experts, min_weight):
    """The definition, one event at a time."""
    K = W.shape[1]
    counts = {"events": 0, "harmful_alone": 0, "rescued": 0,
              "per_expert": {e: {"events": 0, "harmful_alone": 0, "rescued": 0} for e in experts}}
    for s in range(offsets.size - 1):
        r0, r1 = offsets[s], offsets[s + 1]
        gains = [float(g) for g in iou[r0:r1]]
        ideal = _dcg10(gains, gains)
        if ideal <= 0:
            continue
        lams = [np.concatenate([[1 - W[r].sum()], W[r]]) for r in range(r0, r1)]
        S = [_cos(G[r], a[r], lams[r - r0]) for r in range(r0, r1)]
        nd = lambda c, x: _dcg10(S[:c] + [x] + S[c + 1:], gains) / ideal  # noqa: E731
        for c in range(r1 - r0):
            r = r0 + c
            for e in range(K):
                w = W[r, e]
                if w < min_weight:
                    continue
                alone = np.zeros(K + 1)
                alone[0], alone[e + 1] = 1 - w, w
                without = lams[c].copy()
                without[0] += w
                without[e + 1] = 0
                full, base = nd(c, S[c]), nd(c, _cos(G[r], a[r], np.eye(K + 1)[0]))
                harm = nd(c, _cos(G[r], a[r], alone)) < base - 1e-9
                resc = harm and nd(c, _cos(G[r], a[r], without)) < full - 1e-9
                for d in (counts, counts["per_expert"][experts[e]]):
                    d["events"] += 1
                    d["harmful_alone"] += int(harm)
                    d["rescued"] += int(resc)
    return counts


def _unit(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_complementarity_hand_built_rescue():
    # one sample, three candidates; candidate 0 (the only relevant one) has
    # Raw at cos 0.8 with the text, between candidate 1 (0.88) and 2 (0.76).
    T = np.array([1.0, 0.0, 0.0])
    R0, A, B = _unit([0.8, 0.6, 0.0]), _unit([0.2, 0.0, 0.98]), _unit([0.2, -0.6, -0.77])
    R1, R2 = _unit([0.88, np.sqrt(1 - 0.88**2), 0.0]), _unit([0.76, 0.0, np.sqrt(1 - 0.76**2)])
    feats = [np.stack([R0, A, B]), np.stack([R1, R1, R1]), np.stack([R2, R2, R2])]
    G = np.stack([V @ V.T for V in feats])
    a = np.stack([V @ T for V in feats])
    W = np.array([[0.4, 0.4], [0.0, 0.0], [0.0, 0.0]])
    # the geometry the verdicts rest on: A alone drops c0 below c2; with B it
    # passes c1; without A (its weight back to Raw) it falls below c1 again
    cos = lambda lam: _cos(G[0], a[0], np.asarray(lam))  # noqa: E731
    assert cos([0.6, 0.4, 0]) < 0.76 < 0.8 < 0.88 < cos([0.2, 0.4, 0.4])
    assert 0.76 < cos([0.6, 0, 0.4]) < 0.88
    ev = rescue_events(G, a, np.array([1.0, 0.0, 0.0]), np.array([0, 3]), W, min_weight=0.05)
    out = summarise_events(ev, ("A", "B"))
    assert out["events"] == 2 and out["harmful_alone"] == 1 and out["rescued"] == 1 and out["rate"] == 1.0
    assert out["per_expert"] == {"A": {"events": 1, "harmful_alone": 1, "rescued": 1},
                                 "B": {"events": 1, "harmful_alone": 0, "rescued": 0}}
    d = 1 / np.log2(np.arange(2, 5))
    assert ev.full[0] == 1.0 and ev.base[0] == pytest.approx(d[1]) and ev.alone[0] == pytest.approx(d[2])
    # min-weight above the weights: no event at all
    assert summarise_events(rescue_events(G, a, np.array([1.0, 0, 0]), np.array([0, 3]), W, min_weight=0.5),
                            ("A", "B"))["events"] == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_complementarity_equals_the_direct_definition_on_random_cases(seed):
    rng = np.random.default_rng(seed)
    K, D, counts = 3, 5, rng.integers(1, 14, size=7)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    n = int(offsets[-1])
    raw = rng.standard_normal((n, D))
    feats = _unit(np.concatenate([raw[:, None], raw[:, None] + 0.8 * rng.standard_normal((n, K, D))], axis=1))
    feats[3] = feats[2]  # an exact duplicate candidate: tied scores
    T = _unit(rng.standard_normal(D))
    G, a = np.einsum("nid,njd->nij", feats, feats), feats @ T
    iou = np.where(rng.random(n) < 0.4, np.round(rng.random(n), 1), 0.0)
    iou[offsets[1]:offsets[2]] = 0.0  # an unscored sample
    W = rng.dirichlet(np.ones(K + 1), size=n)[:, 1:] * (rng.random((n, 1)) < 0.8)
    W[W < 0.1] = 0.0
    experts = ("X", "Y", "Z")
    got = summarise_events(rescue_events(G, a, iou, offsets, W, min_weight=0.05), experts)
    ref = _direct_counts(G, a, iou, offsets, W, experts, 0.05)
    assert {k: got[k] for k in ("events", "harmful_alone", "rescued", "per_expert")} == ref
    assert ref["events"] > 0 and ref["harmful_alone"] > 0  # the case exercises the definition


def test_complementarity_of_a_run_equals_the_direct_definition(capsys, tmp_path, game_cache):
    path, stats = game_cache
    run = solve_space(stats, parse_space("unrestricted", stats.experts), split="test")
    rows, offsets = stats.pairs_of(run.samples)
    ref = _direct_counts(stats.gram[stats.pair_candidate[rows]], stats.a[rows], stats.iou[rows], offsets,
                         run.weights, stats.experts, 0.05)
    got = complementarity(stats, targets_of_run(run))
    assert {k: got[k] for k in ref} == ref
    tpath = tmp_path / "t.h5"
    write_targets(targets_of_run(run), tpath)
    code, out, err = _run(capsys, "analyze", "complementarity", "--cache", str(path), "--targets", str(tpath),
                          "--json", "--quiet")
    assert code == 0, err
    from_file = json.loads(out)
    code, out, _ = _run(capsys, "analyze", "complementarity", "--cache", str(path), "--solver", "exact", "--json",
                        "--quiet")
    from_solver = json.loads(out)
    for key in ("events", "harmful_alone", "rescued", "per_expert"):
        assert from_file[key] == from_solver[key] == ref[key]
    assert set(from_file) >= {"events", "harmful_alone", "rescued", "rate", "per_expert"}


# ----------------------------------------------------------------------------
# errors


def test_analyze_errors_are_one_line_exit_2(capsys, tmp_path, game_cache, small_cache):
    path, stats = game_cache
    code, out, err = _run(capsys, "analyze", "removal", "--cache", str(path), "--experts", "nope", "--quiet")
    assert code == 2 and out == "" and err.count("\n") == 1 and "`--experts`: unknown expert `nope`" in err
    code, _, err = _run(capsys, "analyze", "complementarity", "--cache", str(path), "--solver", "exact",
                        "--min-weight", "0", "--quiet")
    assert code == 2 and "`--min-weight` must be in (0, 1]; found 0.0" in err
    code, _, err = _run(capsys, "analyze", "shapley", "--cache", str(path), "--budget", "-1", "--quiet")
    assert code == 2 and "`--budget` must be a positive number of seconds" in err
    code, _, err = _run(capsys, "analyze", "removal", "--cache", str(path), "--split", "val", "--quiet")
    assert code == 2 and f"`--split`: split 'val' has no samples in {path}" in err  # as `solve` says it
    # targets of another cache (other experts): refused, naming --targets
    other, _ = small_cache
    ostats = load_stats(other)
    tpath = tmp_path / "other.h5"
    write_targets(targets_of_run(solve_space(ostats, parse_space("unrestricted", ostats.experts))), tpath)
    code, _, err = _run(capsys, "analyze", "complementarity", "--cache", str(path), "--targets", str(tpath), "--quiet")
    assert code == 2 and "`--targets`" in err and err.count("\n") == 1
    with pytest.raises(SystemExit) as exc:  # both sources: argparse's usage error
        main(["analyze", "complementarity", "--cache", str(path), "--targets", str(tpath), "--solver", "exact"])
    assert exc.value.code == 2


def test_surrogate_game_values_equal_the_surrogate_runs(game_cache):
    _, stats = game_cache
    two = list(stats.experts[:2])
    game = SubsetGame(stats, solver="surrogate", split="all", players=two, rng=4)
    for mask, names in ((0b01, two[:1]), (0b10, two[1:]), (0b11, two)):
        sp = parse_space("unrestricted", stats.experts, experts=names)
        assert game.value(mask) == solve_space(stats, sp, solver="surrogate", split="all", rng=4).summary.metrics["ndcg@10"]
    assert game.interval_solves == 0 and game.search_solves == 3 * stats.n_samples
