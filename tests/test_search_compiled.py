"""The compiled top-k search (:mod:`solvers.topk._compiled`) against the Python reference, bit for bit.

Issue 12 §2: the numba kernels must give every sample the same ``order``,
the same ``value`` bits, the same ``status`` and the same ``n_nodes`` as
:class:`solvers.topk.search._Search` and :func:`solvers.topk.search._solve_one`
(the reference, ``compiled=False``), so that targets files and
certificates do not change. Compared on thousands of seeded boxes: generic,
exact ties of interval ends (handed back to Python by the chunk kernel, and
through the compiled pairwise search of ``_solve_one``), duplicate rows,
zero, all-zero and equal gains, signed zeros, ``n < k``, more than 64 and
more than 128 candidates after the dominance filter (several bitset words),
``k > 64`` (several slot words), tiny and huge scales, and tiny ``max_nodes``
(both stop at the same node with the same list, the greedy list when
stopped before the first leaf); plus a paper-test-like batch through
:func:`solve_top_k_batch` in this process and through a ``map_chunks`` of two
joblib workers.

No tolerance anywhere: equality of bytes.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from solvers import _jit
from solvers.topk import _compiled, search
from solvers.topk.search import _masks_from_bool, _solve_one, solve_top_k, solve_top_k_batch
from tests.test_exact_ranking import gains_for, integer_instance, loky_map, realistic_instance

FIELDS = ("status", "order_offsets", "order", "n_nodes")


def assert_same_batch(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.value.dtype == b.value.dtype == np.float64
    assert a.value.tobytes() == b.value.tobytes()


def both(lo, hi, gain, offsets, **kw):
    """(compiled, reference) of one batch, checked identical."""
    fast = solve_top_k_batch(lo, hi, gain, offsets, compiled=True, **kw)
    ref = solve_top_k_batch(lo, hi, gain, offsets, compiled=False, **kw)
    assert_same_batch(fast, ref)
    return fast, ref


def batch_of(parts):
    offsets = np.r_[0, np.cumsum([p[0].size for p in parts])].astype(np.int64)
    lo, hi, gain = (np.concatenate([np.asarray(p[i], dtype=np.float64) for p in parts]) for i in range(3))
    return lo, hi, gain, offsets


def handed_back(lo, hi, gain, offsets, k=10):
    """Samples the chunk kernel hands back to Python (ties of interval ends)."""
    room = np.minimum(np.diff(offsets), k)
    order_at = np.r_[0, np.cumsum(room)].astype(np.int64)
    ms = np.unique(room[room > 0])
    disc_at = np.zeros(int(ms.max(initial=0)) + 1, dtype=np.int64)
    disc_at[ms] = np.r_[0, np.cumsum(ms)[:-1]]
    disc_flat = np.concatenate([search._discount_array(int(m)) for m in ms] or [np.zeros(0)])
    status = _compiled.solve_chunk(lo, hi, gain, offsets, k, 10_000_000, disc_flat, disc_at, order_at,
                                   search._STRICT, search._SAME)[0]
    return status == _compiled.NEEDS_PYTHON


# --------------------------------------------------------------------------
# box generators (each returns lo, hi, gain of one sample)
# --------------------------------------------------------------------------


def generic(rng):
    n = int(rng.integers(1, 40))
    lo = rng.random(n)
    return lo, lo + rng.random(n) * rng.choice([0.05, 0.3, 1.0]), gains_for(rng, n, "graded")


def integer_ties(rng):
    n = int(rng.integers(1, 14))
    lo, hi = integer_instance(rng, n, span=4, width=3)
    return lo.astype(float), hi.astype(float), gains_for(rng, n, str(rng.choice(["graded", "few_levels"])))


def duplicate_rows(rng):
    lo, hi, g = generic(rng)
    rep = rng.integers(1, 4, lo.size)
    return np.repeat(lo, rep), np.repeat(hi, rep), np.repeat(g, rep)


def zero_gains(rng):
    lo, hi, _ = generic(rng)
    return lo, hi, gains_for(rng, lo.size, "sparse")


def all_zero_gains(rng):
    lo, hi, g = generic(rng)
    return lo, hi, np.zeros_like(g) * (-1.0 if rng.random() < 0.5 else 1.0)  # -0.0 too


def equal_gains(rng):
    lo, hi, _ = generic(rng)
    return lo, hi, gains_for(rng, lo.size, "few_levels")


def signed_zeros(rng):
    """-0.0 and 0.0 in gains and interval ends (equal numbers, different bits)."""
    n = int(rng.integers(2, 20))
    lo = rng.choice([-0.0, 0.0, 0.25, 0.5], n) + 0.0 * rng.random(n)
    lo = np.where(rng.random(n) < 0.5, -0.0, lo)
    hi = lo + rng.choice([0.1, 0.3], n)
    g = np.where(rng.random(n) < 0.4, -0.0, rng.choice([0.0, 0.5, 1.0], n))
    return lo, hi, g


def small_n(rng):
    n = int(rng.integers(1, 10))
    lo = rng.random(n)
    return lo, lo + rng.random(n) * 0.4, gains_for(rng, n, str(rng.choice(["graded", "sparse", "few_levels"])))


def realistic(rng):
    return realistic_instance(rng, wide=bool(rng.random() < 0.4))


def scaled(rng):
    """Intervals at scales 1e-300 .. 1e300 (comparisons only) and gains at 1e-150 .. 1 (the values)."""
    lo, hi, g = realistic_instance(rng, wide=True)
    s = 10.0 ** rng.choice([-300, -5, 5, 300])
    return lo * s, hi * s, g * 10.0 ** rng.choice([-150, -3, 0])


GENERATORS = {f.__name__: f for f in (generic, integer_ties, duplicate_rows, zero_gains, all_zero_gains,
                                       equal_gains, signed_zeros, small_n, realistic, scaled)}


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_compiled_batch_equals_the_python_search(name):
    rng = np.random.default_rng(sorted(GENERATORS).index(name) + 2026)
    parts = [GENERATORS[name](rng) for _ in range(300)]
    lo, hi, gain, offsets = batch_of(parts)
    fast, _ = both(lo, hi, gain, offsets, k=int(rng.integers(1, 12)) if name == "small_n" else 10)
    back = handed_back(lo, hi, gain, offsets)
    if name == "integer_ties":
        # ties go back to Python, and both kinds of sample are present
        assert 0 < back.sum() < back.size
    elif name != "signed_zeros":
        assert not back.any()  # continuous ends: every sample is solved by the compiled kernel


@pytest.mark.parametrize("name", ["generic", "integer_ties", "duplicate_rows", "equal_gains", "signed_zeros"])
def test_compiled_pairwise_search_in_solve_one_equals_python(name):
    """``_solve_one`` with the compiled search (also the relaxation of the tie path) against the reference."""
    rng = np.random.default_rng(len(name))
    for _ in range(300):
        lo, hi, g = GENERATORS[name](rng)
        k = int(rng.integers(1, 8))
        st_a, o_a, n_a = _solve_one(lo, hi, g, k, 10_000_000, compiled=True)
        st_b, o_b, n_b = _solve_one(lo, hi, g, k, 10_000_000, compiled=False)
        assert (st_a, n_a) == (st_b, n_b)
        np.testing.assert_array_equal(o_a, o_b)
        assert o_a.dtype == o_b.dtype == np.int64


def wide_many(rng, n, width):
    """Many overlapping candidates (widths ``width`` .. ``2 width``), so that many survive the dominance filter."""
    lo = rng.random(n)
    hi = lo + rng.uniform(width, 2 * width, n)
    g = np.where(rng.random(n) < 0.7, 0.0, rng.random(n))
    return lo, hi, g


def kept_candidates(lo, hi, k):
    """nc after the dominance filter (the bitset width), recomputed directly (O(n^2))."""
    m = min(k, lo.size)
    dom = (lo[:, None] > hi[None, :]) | ((lo[:, None] == hi[None, :]) & np.triu(np.ones((lo.size,) * 2, bool), 1))
    return int(np.sum(dom.sum(axis=0) < m))


@pytest.mark.parametrize("n, k, width, max_nodes", [(90, 10, 0.5, 10_000_000), (150, 10, 0.6, 10_000_000),
                                                    (200, 12, 0.5, 10_000_000), (140, 70, 0.3, 1500)])
def test_several_bitset_words(n, k, width, max_nodes):
    """nc > 64 and > 128 (two and three words), and k = 70 > 64 (two slot words; that search
    explodes, so both stop at the node limit, at the same node with the same list)."""
    rng = np.random.default_rng(n + k)
    parts = [wide_many(rng, n, width) for _ in range(12 if k < 64 else 4)]
    nc = [kept_candidates(lo, hi, k) for lo, hi, _ in parts]
    assert max(nc) > 64 and (n < 150 or min(nc) > 128)
    lo, hi, gain, offsets = batch_of(parts)
    fast, _ = both(lo, hi, gain, offsets, k=k, max_nodes=max_nodes)
    assert fast.n_nodes.max() > 150  # real searches, beyond the exchange rule's single branch


def test_many_nodes_grow_the_memo_table():
    """Searches of thousands of nodes (the table starts at 256 slots and doubles)."""
    rng = np.random.default_rng(3)
    parts = [realistic_instance(rng, wide=True) for _ in range(60)]
    lo, hi, gain, offsets = batch_of(parts)
    fast, _ = both(lo, hi, gain, offsets)
    assert fast.n_nodes.max() > 1000


@pytest.mark.parametrize("max_nodes", [1, 2, 3, 5, 17, 100])
def test_node_limit_stops_both_at_the_same_node(max_nodes):
    """The same node count, status and list when the limit cuts the search (greedy before the first leaf)."""
    rng = np.random.default_rng(max_nodes)
    parts = [realistic_instance(rng, wide=True) for _ in range(80)] + [generic(rng) for _ in range(80)]
    lo, hi, gain, offsets = batch_of(parts)
    fast, _ = both(lo, hi, gain, offsets, max_nodes=max_nodes)
    cut = fast.status == "node_limit"
    assert cut.any()
    assert np.all(fast.n_nodes[cut] == max_nodes + 1)


def test_empty_samples_and_empty_batch():
    rng = np.random.default_rng(0)
    parts = [(np.zeros(0), np.zeros(0), np.zeros(0))] + [generic(rng) for _ in range(5)] + \
            [(np.zeros(0), np.zeros(0), np.zeros(0))]
    fast, _ = both(*batch_of(parts))
    assert fast.n_nodes[0] == 0 and fast.value[0] == 0.0 and fast.status[0] == "optimal"
    fast, _ = both(np.zeros(0), np.zeros(0), np.zeros(0), np.array([0]))
    assert fast.value.shape == (0,) and fast.order_offsets.tolist() == [0]


def test_paper_test_like_batch_and_two_workers():
    """A batch like the oracle's (realistic samples, some empty or tiny), in this process and on 2 joblib workers."""
    rng = np.random.default_rng(20261217)
    parts = []
    for s in range(400):
        if s % 37 == 5:
            parts.append((np.zeros(0), np.zeros(0), np.zeros(0)))
        elif s % 11 == 3:
            parts.append(small_n(rng))
        else:
            parts.append(realistic_instance(rng, wide=bool(s % 9 == 0)))
    lo, hi, gain, offsets = batch_of(parts)
    fast, ref = both(lo, hi, gain, offsets)
    par = solve_top_k_batch(lo, hi, gain, offsets, map_chunks=loky_map(2), compiled=True)
    assert_same_batch(par, ref)
    auto = solve_top_k_batch(lo, hi, gain, offsets)  # 400 samples: the compiled search, automatically
    assert_same_batch(auto, ref)
    for s in (0, 5, 14, 399):
        one = solve_top_k(*parts[s])
        np.testing.assert_array_equal(one.order, ref.order[ref.order_offsets[s]:ref.order_offsets[s + 1]])
        assert one.value == ref.value[s] and one.n_nodes == ref.n_nodes[s]


def test_strided_inputs_are_accepted():
    """Non-contiguous views (a user's column slices) give the same results."""
    rng = np.random.default_rng(8)
    lo, hi, gain, offsets = batch_of([realistic_instance(rng) for _ in range(20)])
    wide = np.stack([lo, hi, gain], axis=1)
    fast = solve_top_k_batch(wide[:, 0], wide[:, 1], wide[:, 2], offsets, compiled=True)
    assert_same_batch(fast, solve_top_k_batch(lo, hi, gain, offsets, compiled=False))


def test_words_from_bool_are_the_python_masks():
    rng = np.random.default_rng(1)
    for c in (0, 1, 7, 63, 64, 65, 130):
        rows = rng.random((5, c)) < 0.4
        words = _compiled.words_from_bool(rows)
        assert words.dtype == np.int64 and words.shape == (5, max((c + 63) // 64, 1))
        ints = [sum(int(w) % (1 << 64) << (64 * i) for i, w in enumerate(row)) for row in words]
        assert ints == _masks_from_bool(rows)


def test_automatic_choice():
    """None picks the compiled search for batches of a chunk or more, or once loaded; True/False force."""
    assert search._use_compiled(_jit.COMPILED_MIN_SIZE["search"].cold, None)
    assert search._use_compiled(1, True) and not search._use_compiled(10_000, False)
    assert search._use_compiled(1, None)  # this module imported _compiled: it is loaded


def test_benchmark_answer_check_catches_one_changed_bit():
    """``benchmarks/search_speed.py``'s check: equal results pass, one ulp or one swapped item fails."""
    from dataclasses import replace

    from benchmarks.search_speed import same

    rng = np.random.default_rng(4)
    res = solve_top_k_batch(*batch_of([realistic_instance(rng) for _ in range(5)]), compiled=True)
    assert same(res, replace(res))
    value = res.value.copy()
    value[2] = np.nextafter(value[2], np.inf)
    assert not same(res, replace(res, value=value))
    order = res.order.copy()
    order[[0, 1]] = order[[1, 0]]
    assert not same(res, replace(res, order=order))
    assert not same(res, replace(res, n_nodes=res.n_nodes + (np.arange(5) == 3)))


@pytest.mark.parametrize("n_samples, loads_numba", [(10, False), (_jit.COMPILED_MIN_SIZE["search"].cold, True)])
def test_small_batches_do_not_load_numba(n_samples, loads_numba):
    """In a fresh process a batch below the ``"search"`` threshold runs the Python search (no numba import)."""
    import subprocess
    import sys

    code = ("import sys, numpy as np\nfrom solvers.topk import solve_top_k_batch\n"
            f"n = {n_samples}\nrng = np.random.default_rng(0)\nlo = rng.random(5 * n)\n"
            "r = solve_top_k_batch(lo, lo + 0.1, rng.random(5 * n), np.arange(0, 5 * n + 1, 5), k=3)\n"
            "assert r.order.size == 3 * n\nprint('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=dict(os.environ, QMSR_ORACLE_ASSUME_COMPILED="1"))  # an install whose kernels are compiled
    assert out.stdout.strip() == str(loads_numba)
