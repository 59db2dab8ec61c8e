"""Tests of :mod:`solvers.topk`: the exact top-k search and its references.

Independent checks, by layer:

* the reachability theorem itself, against a direct enumeration of score
  vectors on a grid fine enough to realise every ranking (integer interval
  ends, step ``1/n``): the set of full rankings and the best DCG@k;
* ``solve_top_k`` against ``brute_force_top_k`` (all permutations) and
  ``milp_top_k`` (HiGHS), on hundreds of seeded instances: ties, zero-width,
  wide, identical intervals, zero gains, ``n < k``, realistic sizes;
* every returned list is checked reachable by realising it: target scores
  from ``separation_targets``, in their intervals, whose ranking (descending,
  ties by index) starts with the list;
* the common margin against an LP (``scipy.optimize.linprog``).

Tolerances: DCG values are sums of at most 10 products of numbers <= 1, so
two summation orders differ by a few 1e-16; ``1e-12`` leaves a wide margin.
"""

from __future__ import annotations

import itertools
import re
import time

import numpy as np
import pytest
from scipy.optimize import linprog

from solvers.topk import (
    SeparationResult,
    TopKBatchResult,
    TopKResult,
    separation_targets,
    solve_top_k,
    solve_top_k_batch,
)
from solvers.topk.references import (
    BRUTE_FORCE_MAX_N,
    _permutations,
    _reachable_permutations,
    brute_force_top_k,
    milp_top_k,
)

#: DCG values: a few rounding errors of sums of <= 10 terms <= 1 (see module notes).
VALUE_TOL = 1e-12
#: HiGHS stops at its default absolute MIP gap (``mip_abs_gap`` = 1e-6),
#: which scipy's ``milp`` does not expose; the reference can be that far below.
MILP_GAP = 1e-6


# --------------------------------------------------------------------------
# independent helpers
# --------------------------------------------------------------------------


def dcg(gain, order):
    order = np.asarray(order, dtype=np.int64)
    return float(np.sum(np.asarray(gain)[order] / np.log2(np.arange(order.size) + 2.0)))


def ranking(t):
    """Candidates by score descending, ties by index (the metric's rule)."""
    return np.lexsort((np.arange(t.size), -t))


def assert_realised(lo, hi, order, k):
    """``order`` is reachable: targets in the box whose ranking starts with it."""
    m = min(k, lo.size)
    assert order.dtype == np.int64 and order.shape == (m,)
    assert np.unique(order).size == m
    sep = separation_targets(lo, hi, order, k=k)
    t = sep.solution
    assert sep.status in ("separated", "tied")
    assert np.all(t >= lo) and np.all(t <= hi)
    np.testing.assert_array_equal(ranking(t)[:m], order)
    return sep


def dominates(lo, hi, y, x):
    return lo[y] > hi[x] or (lo[y] == hi[x] and y < x)


def greedy_by_gain(lo, hi, gain, k):
    """The available item (every dominator listed) of largest gain, each step."""
    n = lo.size
    listed: list[int] = []
    for _ in range(min(k, n)):
        avail = [i for i in range(n) if i not in listed
                 and all(y in listed for y in range(n) if dominates(lo, hi, y, i))]
        listed.append(max(avail, key=lambda i: (gain[i], -i)))
    return np.array(listed, dtype=np.int64)


def enumerate_scores(lo_int, hi_int):
    """Every full ranking some score vector realises, by enumerating a grid.

    With integer ends, each reachable ranking is realised by scores on the
    grid of step ``1/n`` (the margin of the module's construction is at
    least ``1/(n-1)`` there). Scores are kept as integers ``n * t`` so ties
    are exact.
    """
    n = lo_int.size
    grids = [np.arange(lo_int[i] * n, hi_int[i] * n + 1) for i in range(n)]
    t = np.stack(np.meshgrid(*grids, indexing="ij"), axis=-1).reshape(-1, n)
    key = -t * n + np.arange(n)  # ascending key = descending score, then index
    return np.unique(np.argsort(key, axis=1), axis=0)


def integer_instance(rng, n, *, span=3, width=3):
    lo = rng.integers(0, span + 1, n)
    hi = lo + rng.integers(0, width + 1, n)
    return lo, hi


def gains_for(rng, n, style):
    if style == "graded":
        return rng.random(n)
    if style == "sparse":
        return np.where(rng.random(n) < 0.6, 0.0, rng.random(n))
    if style == "few_levels":  # equal gains, so ties between lists happen
        return rng.choice([0.0, 0.0, 0.3, 0.7, 1.0], n)
    raise AssertionError(style)


def realistic_instance(rng, *, wide=False):
    """A sample like the oracle's: ~84 candidates (heavy tail to 200), scores
    0.15-0.40, interval widths 0.005-0.05 (or 0.05-0.3 in the wide regime),
    1-2 relevant candidates with IoU ~0.8, a few partial and tiny overlaps."""
    n = int(np.clip(rng.lognormal(np.log(75), 0.45), 5, 200))
    centre = rng.normal(0.27, 0.045, n).clip(0.12, 0.45)
    lw, hw = (0.05, 0.3) if wide else (0.005, 0.05)
    width = np.exp(rng.uniform(np.log(lw), np.log(hw), n))
    lo = centre - rng.uniform(0.2, 0.8, n) * width
    hi = lo + width
    g = np.zeros(n)
    tiny = rng.random(n) < 0.12
    g[tiny] = rng.uniform(0.001, 0.05, tiny.sum())
    n_part = int(rng.integers(1, 6))
    g[rng.choice(n, n_part, replace=False)] = rng.uniform(0.1, 0.6, n_part)
    n_high = int(rng.integers(1, 3))
    g[rng.choice(n, n_high, replace=False)] = rng.uniform(0.7, 0.95, n_high)
    return lo, hi, g


# --------------------------------------------------------------------------
# the reachability theorem
# --------------------------------------------------------------------------


def test_reachable_permutations_equal_enumerated_score_rankings():
    """The theorem's condition keeps exactly the rankings some scores realise."""
    rng = np.random.default_rng(20261213)
    for trial in range(120):
        n = int(rng.integers(1, 5)) if trial % 4 else 5
        lo, hi = integer_instance(rng, n, span=3 if n < 5 else 2, width=3 if n < 5 else 2)
        perms = _permutations(n)
        ok = _reachable_permutations(lo.astype(float), hi.astype(float), perms)
        theorem = {tuple(p) for p in perms[ok]}
        seen = {tuple(r) for r in enumerate_scores(lo, hi)}
        assert theorem == seen, (lo, hi)


def test_brute_force_matches_score_enumeration():
    rng = np.random.default_rng(7)
    for _ in range(80):
        n = int(rng.integers(1, 5))
        k = int(rng.integers(1, 5))
        lo, hi = integer_instance(rng, n)
        gain = gains_for(rng, n, "few_levels")
        best = max(dcg(gain, r[:min(k, n)]) for r in enumerate_scores(lo, hi))
        res = brute_force_top_k(lo, hi, gain, k=k)
        assert abs(res.value - best) <= VALUE_TOL


def test_tight_pair_breaks_pairwise_condition():
    """``[0,1], [1,2], [0.5,1.5]``: list (0, 2) passes every pairwise test but
    ``t_0 <= 1 <= t_1`` pins item 2 at 1, where the tie-break puts item 1 first."""
    lo, hi, gain = np.array([0.0, 1.0, 0.5]), np.array([1.0, 2.0, 1.5]), np.array([1.0, 0.0, 0.9])
    pairwise = 1.0 + 0.9 / np.log2(3)  # (0, 2): what the pairwise condition would allow
    exact = 0.9 + 1.0 / np.log2(3)  # (2, 0)
    for solver in (solve_top_k, brute_force_top_k, milp_top_k):
        res = solver(lo, hi, gain, k=2)
        assert abs(res.value - exact) <= VALUE_TOL, solver.__name__
        assert res.value < pairwise - 0.01
        np.testing.assert_array_equal(res.order, [2, 0])
    with pytest.raises(ValueError, match=re.escape("`order` is not reachable: unlisted item 1 is forced to tie")):
        separation_targets(lo, hi, [0, 2], k=2)


# --------------------------------------------------------------------------
# the search against the references
# --------------------------------------------------------------------------


def _instance(rng, regime, n):
    if regime == "integer_ties":
        lo, hi = integer_instance(rng, n)
        return lo.astype(float), hi.astype(float)
    if regime == "half_grid":
        lo, hi = integer_instance(rng, n, span=6, width=4)
        return lo / 2.0, hi / 2.0
    if regime == "continuous":
        lo = rng.random(n)
        return lo, lo + rng.random(n) * rng.choice([0.05, 0.3])
    if regime == "wide":
        lo = rng.random(n)
        return lo, lo + rng.random(n) * 2.0
    if regime == "zero_width":
        lo = rng.integers(0, 4, n).astype(float)
        return lo, lo.copy()
    if regime == "mixed_zero_width":
        lo = rng.random(n)
        hi = lo + rng.random(n) * 0.5
        fixed = rng.random(n) < 0.4
        hi[fixed] = lo[fixed]
        return lo, hi
    if regime == "identical":
        a, b = sorted(rng.random(2))
        return np.full(n, a), np.full(n, b)
    raise AssertionError(regime)


BRUTE_REGIMES = ["integer_ties", "half_grid", "continuous", "wide", "zero_width", "mixed_zero_width", "identical"]


@pytest.mark.parametrize("regime", BRUTE_REGIMES)
def test_solve_top_k_matches_brute_force(regime):
    rng = np.random.default_rng(BRUTE_REGIMES.index(regime) + 100)
    below = 0
    for trial in range(70):
        n = int(rng.integers(1, BRUTE_FORCE_MAX_N + 1))
        k = int(rng.integers(3, 11))
        lo, hi = _instance(rng, regime, n)
        gain = gains_for(rng, n, ("graded", "sparse", "few_levels")[trial % 3])
        res = solve_top_k(lo, hi, gain, k=k)
        ref = brute_force_top_k(lo, hi, gain, k=k)
        assert res.status == "optimal"
        assert abs(res.value - ref.value) <= VALUE_TOL, (lo, hi, gain, k)
        assert abs(res.value - dcg(gain, res.order)) <= VALUE_TOL
        assert_realised(lo, hi, res.order, k)
        below += k < n
    assert below >= 5  # top lists that leave items out are covered


def test_solve_top_k_matches_milp_continuous():
    rng = np.random.default_rng(31)
    for trial in range(16):
        n = int(rng.integers(9, 41))
        k = int(rng.integers(3, 11))
        lo = rng.random(n)
        hi = lo + rng.random(n) * rng.choice([0.05, 0.3, 1.0])
        gain = gains_for(rng, n, ("sparse", "graded")[trial % 2])
        res, ref = solve_top_k(lo, hi, gain, k=k), milp_top_k(lo, hi, gain, k=k)
        assert ref.status == "optimal"
        assert res.value >= ref.value - VALUE_TOL  # no list HiGHS finds beats the search
        assert res.value <= ref.value + MILP_GAP
        assert_realised(lo, hi, res.order, k)
        assert_realised(lo, hi, ref.order, k)


def test_solve_top_k_matches_milp_with_ties():
    rng = np.random.default_rng(32)
    for trial in range(8):
        n = int(rng.integers(9, 15))
        k = int(rng.integers(3, 9))
        lo, hi = integer_instance(rng, n, span=5, width=3)
        lo, hi = lo.astype(float), hi.astype(float)
        gain = gains_for(rng, n, ("sparse", "few_levels")[trial % 2])
        res, ref = solve_top_k(lo, hi, gain, k=k), milp_top_k(lo, hi, gain, k=k)
        assert ref.status == "optimal"
        assert res.value >= ref.value - VALUE_TOL
        assert res.value <= ref.value + MILP_GAP
        assert_realised(lo, hi, res.order, k)
        assert_realised(lo, hi, ref.order, k)


@pytest.mark.parametrize("wide", [False, True])
def test_solve_top_k_matches_milp_realistic(wide):
    rng = np.random.default_rng(41 + wide)
    for _ in range(2 if not wide else 1):
        lo, hi, gain = realistic_instance(rng, wide=wide)
        if wide:  # keep HiGHS's share of the run short
            lo, hi, gain = lo[:60], hi[:60], gain[:60]
        res, ref = solve_top_k(lo, hi, gain), milp_top_k(lo, hi, gain)
        assert ref.status == "optimal"
        assert res.value >= ref.value - VALUE_TOL
        assert res.value <= ref.value + MILP_GAP
        assert_realised(lo, hi, res.order, 10)


@pytest.mark.slow
def test_solve_top_k_matches_milp_realistic_many():
    rng = np.random.default_rng(43)
    for trial in range(12):
        lo, hi, gain = realistic_instance(rng, wide=bool(trial % 2))
        res, ref = solve_top_k(lo, hi, gain), milp_top_k(lo, hi, gain)
        assert ref.status == "optimal"
        assert ref.value - VALUE_TOL <= res.value <= ref.value + MILP_GAP


# --------------------------------------------------------------------------
# special cases with closed forms
# --------------------------------------------------------------------------


def test_zero_width_reproduces_plain_ranking():
    rng = np.random.default_rng(5)
    for _ in range(40):
        n = int(rng.integers(1, 60))
        k = int(rng.integers(1, 12))
        s = rng.integers(0, 8, n) / 8.0  # a coarse grid: equal scores happen
        gain = gains_for(rng, n, "sparse")
        res = solve_top_k(s, s, gain, k=k)
        np.testing.assert_array_equal(res.order, ranking(s)[:min(k, n)])
        assert abs(res.value - dcg(gain, ranking(s)[:min(k, n)])) <= VALUE_TOL


def test_identical_intervals_reach_the_ideal_dcg():
    rng = np.random.default_rng(6)
    for _ in range(20):
        n = int(rng.integers(1, 40))
        gain = gains_for(rng, n, "few_levels")
        res = solve_top_k(np.full(n, 0.2), np.full(n, 0.3), gain, k=10)
        ideal = np.sort(gain)[::-1][:min(10, n)]
        assert abs(res.value - dcg(ideal, np.arange(ideal.size))) <= VALUE_TOL
    # identical zero-width intervals: a single ranking, by index
    res = solve_top_k(np.full(12, 0.5), np.full(12, 0.5), np.linspace(0, 1, 12), k=10)
    np.testing.assert_array_equal(res.order, np.arange(10))


def test_all_gains_zero_and_n_below_k():
    rng = np.random.default_rng(8)
    lo = rng.random(30)
    hi = lo + 0.1
    res = solve_top_k(lo, hi, np.zeros(30), k=10)
    assert res.value == 0.0 and res.status == "optimal"
    assert_realised(lo, hi, res.order, 10)
    res = solve_top_k(lo[:4], hi[:4], np.array([0.1, 0.9, 0.0, 0.5]), k=10)
    assert res.order.shape == (4,)
    assert_realised(lo[:4], hi[:4], res.order, 10)
    empty = solve_top_k(np.zeros(0), np.zeros(0), np.zeros(0))
    assert empty.order.shape == (0,) and empty.value == 0.0


def test_greedy_by_gain_is_not_exact():
    """Item 0 (IoU 1) needs item 1 (IoU 0) above it; nine items of IoU 0.05
    are free. Greedy fills the list with them and never reaches item 0."""
    lo = np.r_[0.20, 0.40, np.full(9, 0.0)]
    hi = np.r_[0.30, 0.50, np.full(9, 0.60)]
    gain = np.r_[1.0, 0.0, np.full(9, 0.05)]
    idcg = dcg(np.sort(gain)[::-1], np.arange(10))
    greedy = greedy_by_gain(lo, hi, gain, 10)
    res = solve_top_k(lo, hi, gain, k=10)
    ref = milp_top_k(lo, hi, gain, k=10)
    assert abs(res.value - ref.value) <= MILP_GAP and res.value >= ref.value - VALUE_TOL
    d = 1.0 / np.log2(np.arange(10) + 2.0)
    # the optimum lists 1, 0, then eight of the 0.05s; greedy nine 0.05s, then 1
    assert abs(res.value - (d[1] + 0.05 * d[2:].sum())) <= VALUE_TOL
    assert 0 not in greedy and abs(dcg(gain, greedy) - 0.05 * d[:9].sum()) <= VALUE_TOL
    assert (res.value - dcg(gain, greedy)) / idcg > 0.4  # NDCG lost by greedy: 0.48


def test_node_limit_returns_a_reachable_list():
    rng = np.random.default_rng(9)
    lo, hi, gain = realistic_instance(rng, wide=True)
    full = solve_top_k(lo, hi, gain)
    assert full.n_nodes > 3  # the instance needs a search
    cut = solve_top_k(lo, hi, gain, max_nodes=3)
    assert cut.status == "node_limit" and cut.n_nodes <= 4
    assert cut.value <= full.value + VALUE_TOL
    assert_realised(lo, hi, cut.order, 10)


def test_search_stays_small_on_realistic_instances():
    """Regression guard on the (deterministic) node counts: the means were
    16 (narrow) and 313 (wide) when written; the limits are about 3x."""
    rng = np.random.default_rng(7)
    nodes = [solve_top_k(*realistic_instance(rng)).n_nodes for _ in range(200)]
    assert np.mean(nodes) < 50
    rng = np.random.default_rng(11)
    results = [solve_top_k(*realistic_instance(rng, wide=True)) for _ in range(40)]
    assert all(r.status == "optimal" for r in results)
    assert np.mean([r.n_nodes for r in results]) < 900


@pytest.mark.slow
def test_speed_realistic():
    """CPU time per sample (process time, so a loaded machine counts less)."""
    rng = np.random.default_rng(7)
    inst = [realistic_instance(rng) for _ in range(500)]
    t0 = time.process_time()
    for lo, hi, gain in inst:
        assert solve_top_k(lo, hi, gain).status == "optimal"
    per_sample = (time.process_time() - t0) / len(inst)
    assert per_sample < 3e-3  # measured 0.2-0.4 ms (CPU) when written


# --------------------------------------------------------------------------
# batch
# --------------------------------------------------------------------------


def _batch(rng, n_samples):
    parts = []
    for s in range(n_samples):
        if s % 7 == 3:
            parts.append((np.zeros(0), np.zeros(0), np.zeros(0)))
        elif s % 5 == 1:
            n = int(rng.integers(1, 6))
            lo = rng.integers(0, 3, n).astype(float)
            parts.append((lo, lo + rng.integers(0, 2, n), gains_for(rng, n, "few_levels")))
        else:
            parts.append(realistic_instance(rng, wide=bool(s % 3 == 0)))
    offsets = np.r_[0, np.cumsum([p[0].size for p in parts])]
    lo, hi, gain = (np.concatenate([p[i] for p in parts]) for i in range(3))
    return parts, lo, hi, gain, offsets


def loky_map(n_jobs: int):
    """A ``map_chunks`` running the tasks on ``n_jobs`` joblib (loky) workers, results in task order."""
    from joblib import Parallel, delayed

    def map_chunks(fn, tasks):
        return Parallel(n_jobs=n_jobs, backend="loky")(delayed(fn)(t) for t in tasks)

    return map_chunks


def test_batch_matches_single_and_is_independent_of_how_chunks_run():
    rng = np.random.default_rng(12)
    parts, lo, hi, gain, offsets = _batch(rng, 24)
    res = solve_top_k_batch(lo, hi, gain, offsets, k=10)
    assert isinstance(res, TopKBatchResult)
    assert res.order_offsets.shape == (25,) and res.order.dtype == np.int64
    for s, (l, h, g) in enumerate(parts):
        one = solve_top_k(l, h, g, k=10)
        np.testing.assert_array_equal(res.order[res.order_offsets[s]:res.order_offsets[s + 1]], one.order)
        assert res.value[s] == one.value and res.status[s] == one.status and res.n_nodes[s] == one.n_nodes
    seen = []
    par = solve_top_k_batch(lo, hi, gain, offsets, k=10, map_chunks=loky_map(2))
    mapped = solve_top_k_batch(lo, hi, gain, offsets, k=10, compiled=False,
                               map_chunks=lambda fn, tasks: seen.append(len(tasks)) or [fn(t) for t in tasks])
    assert seen == [24]  # the batch went through the mapper, one chunk per sample (the Python search's rule)
    for other in (par, mapped):
        for name in ("status", "value", "order_offsets", "order", "n_nodes"):
            np.testing.assert_array_equal(getattr(other, name), getattr(res, name))


def test_batch_of_no_samples():
    res = solve_top_k_batch(np.zeros(0), np.zeros(0), np.zeros(0), np.array([0]))
    assert res.value.shape == (0,) and res.order_offsets.tolist() == [0]


# --------------------------------------------------------------------------
# target scores
# --------------------------------------------------------------------------


def closed_form_margin(lo, hi, order):
    """min over listed p < q of (hi_p - lo_q) / (q - p), unlisted at position m."""
    m = order.size
    unlisted = np.setdiff1d(np.arange(lo.size), order)
    best = np.inf
    for p, q in itertools.combinations(range(m), 2):
        best = min(best, (hi[order[p]] - lo[order[q]]) / (q - p))
    if unlisted.size:
        for p in range(m):
            best = min(best, (hi[order[p]] - lo[unlisted].max()) / (m - p))
    return best


def lp_margin(lo, hi, order):
    """The widest common margin by LP: max delta s.t. consecutive listed
    scores and every unlisted one drop by delta, scores in their intervals."""
    n, m = lo.size, order.size
    unlisted = np.setdiff1d(np.arange(n), order)
    rows = []
    for p in range(m - 1):
        r = np.zeros(n + 1)
        r[order[p + 1]], r[order[p]], r[n] = 1.0, -1.0, 1.0  # t_next - t_p + delta <= 0
        rows.append(r)
    for j in unlisted:
        r = np.zeros(n + 1)
        r[j], r[order[-1]], r[n] = 1.0, -1.0, 1.0
        rows.append(r)
    c = np.zeros(n + 1)
    c[n] = -1.0
    bounds = list(zip(lo, hi)) + [(None, None)]
    res = linprog(c, A_ub=np.array(rows), b_ub=np.zeros(len(rows)), bounds=bounds, method="highs")
    assert res.status == 0
    return -res.fun


def test_separation_targets_realise_the_order_with_the_margin():
    rng = np.random.default_rng(13)
    for trial in range(60):
        if trial % 3 == 2:
            n = int(rng.integers(2, 12))
            lo, hi = (a.astype(float) for a in integer_instance(rng, n))
        else:
            lo, hi, _ = realistic_instance(rng, wide=bool(trial % 2))
            n = lo.size
        gain = gains_for(rng, n, "sparse")
        k = int(rng.integers(1, 11))
        order = solve_top_k(lo, hi, gain, k=k).order
        for fraction in (0.5, 1.0):
            sep = separation_targets(lo, hi, order, k=k, fraction=fraction)
            t = sep.solution
            assert isinstance(sep, SeparationResult)
            assert np.all(t >= lo) and np.all(t <= hi)
            np.testing.assert_array_equal(ranking(t)[:order.size], order)
            assert (sep.max_margin == 0.0) == (sep.n_forced > 0)
            assert sep.status == ("tied" if sep.n_forced else "separated")
            # every step drops by delta up to rounding of t - delta (a few ulp of t)
            slack = 8 * np.spacing(np.abs(t).max())
            steps = t[order[:-1]] - t[order[1:]]
            unlisted = np.setdiff1d(np.arange(n), order)
            if sep.n_forced == 0:
                assert np.all(steps >= sep.value - slack)
                if unlisted.size:
                    assert np.all(t[order[-1]] - t[unlisted] >= sep.value - slack)
                expect = closed_form_margin(lo, hi, order)
                if np.isfinite(expect):
                    assert abs(sep.max_margin - expect) <= 1e-15 + 1e-12 * abs(expect)  # a few divisions
                    # the LP's tolerances are HiGHS's (1e-7 primal/dual)
                    assert abs(sep.max_margin - lp_margin(lo, hi, order)) <= 1e-6
                    assert sep.value == fraction * sep.max_margin
            else:
                assert sep.free_margin > 0 and np.all(steps >= -slack)


def test_separation_targets_keep_preferred_where_it_fits():
    # preferred already ranks the optimal order with wide gaps: nothing moves
    centres = np.array([0.9, 0.1, 0.5, 0.7, 0.3])
    lo, hi = centres - 0.02, centres + 0.02
    gain = np.array([1.0, 0.0, 0.4, 0.6, 0.2])
    order = solve_top_k(lo, hi, gain, k=3).order
    np.testing.assert_array_equal(order, [0, 3, 2])
    sep = separation_targets(lo, hi, order, preferred=centres, k=3)
    np.testing.assert_array_equal(sep.solution, centres)
    # idempotent: targets fed back as preferred come back unchanged
    rng = np.random.default_rng(14)
    for _ in range(20):
        lo, hi, gain = realistic_instance(rng, wide=True)
        order = solve_top_k(lo, hi, gain).order
        raw = lo + rng.random(lo.size) * (hi - lo)
        first = separation_targets(lo, hi, order, preferred=raw)
        again = separation_targets(lo, hi, order, preferred=first.solution)
        np.testing.assert_array_equal(again.solution, first.solution)
        # unlisted items whose preferred score already sits low enough keep it
        unlisted = np.setdiff1d(np.arange(lo.size), order)
        low = unlisted[raw[unlisted] <= first.solution[order[-1]] - first.value]
        np.testing.assert_array_equal(first.solution[low], raw[low])


def test_separation_targets_forced_ties_use_the_index_order():
    lo = np.array([1.0, 1.0, 0.0, 1.0])
    hi = np.array([1.0, 1.0, 2.0, 1.0])
    sep = separation_targets(lo, hi, np.array([2, 0, 1]), k=3)
    assert sep.status == "tied" and sep.max_margin == 0.0 and sep.n_forced == 2
    assert sep.solution[0] == sep.solution[1] == sep.solution[3] == 1.0 and sep.solution[2] > 1.0
    np.testing.assert_array_equal(ranking(sep.solution)[:3], [2, 0, 1])
    with pytest.raises(ValueError, match=re.escape("`order` is not reachable: items 1 and 0 are forced to tie")):
        separation_targets(lo, hi, np.array([2, 1, 0]), k=3)


def test_separation_targets_report_unrepresentable_margins():
    """Three scores strictly ordered inside an interval one ulp wide: reachable
    in the reals, not in floating point."""
    a = 0.25
    lo, hi = np.full(3, a), np.full(3, np.nextafter(a, 1.0))
    res = solve_top_k(lo, hi, np.array([0.0, 0.5, 1.0]), k=3)
    np.testing.assert_array_equal(res.order, [2, 1, 0])
    sep = separation_targets(lo, hi, res.order, k=3)
    assert sep.status == "not_separated"
    assert np.all(sep.solution >= lo) and np.all(sep.solution <= hi)


# --------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------

LO, HI, G = np.array([0.1, 0.2]), np.array([0.3, 0.4]), np.array([0.5, 0.0])


@pytest.mark.parametrize("call, error, message", [
    (lambda: solve_top_k([0.3, 0.2], [0.2, 0.4], G), ValueError,
     "`lo` must be <= `hi`; found lo=0.3 > hi=0.2 at row 0"),
    (lambda: solve_top_k([0.1, np.nan], HI, G), ValueError, "`lo` must be finite; found nan at row 1"),
    (lambda: solve_top_k(LO, HI, [0.5, -0.1]), ValueError, "`gain` must be >= 0; found -0.1 at row 1"),
    (lambda: solve_top_k(LO, HI[:1], G), ValueError, "`hi` must have the length of `lo` (2); found 1"),
    (lambda: solve_top_k(LO[None], HI, G), ValueError, "`lo` must be 1-D; found shape (1, 2)"),
    (lambda: solve_top_k(LO, HI, G, k=0), ValueError, "`k` must be >= 1; found 0"),
    (lambda: solve_top_k(LO, HI, G, k=True), TypeError, "`k` must be an integer; found bool"),
    (lambda: solve_top_k(LO, HI, G, k=2.0), TypeError, "`k` must be an integer; found float"),
    (lambda: solve_top_k(LO, HI, G, max_nodes=0), ValueError, "`max_nodes` must be >= 1; found 0"),
    (lambda: solve_top_k(["a", "b"], HI, G), TypeError, "`lo` must be a 1-D array of real numbers; found list"),
    (lambda: brute_force_top_k(np.zeros(9), np.ones(9), np.ones(9)), ValueError,
     "`lo` must have at most 8 items for brute force; found 9"),
    (lambda: milp_top_k(LO, HI, [np.inf, 0.0]), ValueError, "`gain` must be finite; found inf at row 0"),
    (lambda: solve_top_k_batch(LO, HI, G, [1, 2]), ValueError,
     "`offsets` must start at 0 and end at len(lo) = 2; found 1 and 2"),
    (lambda: solve_top_k_batch(LO, HI, G, [0, 2, 1, 2]), ValueError,
     "`offsets` must be non-decreasing; found 2 > 1 at row 1"),
    (lambda: solve_top_k_batch(LO, HI, G, [0.0, 2.0]), ValueError,
     "`offsets` must be a non-empty 1-D integer array; found dtype float64, shape (2,)"),
    (lambda: solve_top_k_batch(LO, HI, G, [0, 2], map_chunks=2), TypeError,
     "`map_chunks` must be None or a callable map_chunks(fn, tasks); found 2"),
    (lambda: solve_top_k_batch(LO, HI, G, [0, 2], map_chunks=lambda fn, tasks: []), ValueError,
     "`map_chunks` must return one result per task (1); found 0"),
    (lambda: solve_top_k_batch(LO, HI, G, [0, 2], compiled="yes"), ValueError,
     "`compiled` must be True, False or None; found 'yes'"),
    (lambda: separation_targets(LO, HI, [0], k=10), ValueError, "`order` must have min(k, n) = 2 entries; found 1"),
    (lambda: separation_targets(LO, HI, [0, 0]), ValueError, "`order` must not repeat an index"),
    (lambda: separation_targets(LO, HI, [0, 2]), ValueError, "`order` entries must be in [0, 2); found 2 at row 1"),
    (lambda: separation_targets(LO, HI, [0.0, 1.0]), ValueError,
     "`order` must be a 1-D integer array; found dtype float64, shape (2,)"),
    (lambda: separation_targets(LO, HI, [0, 1], fraction=0.0), ValueError, "`fraction` must be in (0, 1]; found 0.0"),
    (lambda: separation_targets(LO, HI, [0, 1], preferred=[0.2]), ValueError,
     "`preferred` must have the length of `lo` (2); found 1"),
    (lambda: separation_targets([0.5, 0.0], [0.6, 0.4], [1, 0]), ValueError,
     "`order` is not reachable: item 0 (lo=0.5) cannot rank below item 1 (hi=0.4)"),
])
def test_input_validation(call, error, message):
    with pytest.raises(error, match=re.escape(message)):
        call()


def test_results_are_frozen():
    res = solve_top_k(LO, HI, G)
    assert isinstance(res, TopKResult)
    with pytest.raises(AttributeError):
        res.value = 1.0  # type: ignore[misc]
    np.testing.assert_array_equal(res.solution, res.order)
