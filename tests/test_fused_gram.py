"""The compiled one-pass reduction (``solvers.fused_gram``) gives the BLAS path's numbers bit for bit (issue 12, section 2).

The kernel sums in a re-associated (vectorised) order; it is exact only
where :mod:`solvers.exact_dots` certifies a row, and ``reduce_slab`` must
recompute every other entry in the fixed order. A kernel or a caller that
skipped a fallback (an exact zero's sign, an uncertified float32 row) or
mixed up a candidate, a query or a pair row would differ in some bit here.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from solvers._jit import COMPILED_MIN_SIZE, MinSize
from qmsr_oracle.execution import Execution

from qmsr_oracle.stats import read_slab, reduce_cache, reduce_slab
from qmsr_oracle.cache import open_cache
from solvers import fused_gram
from solvers.fused_gram import fused_gram_dots, pair_rows
from solvers.rowsum import row_dots
from tests.cachegen import build_arrays, write_h5_cache
from tests.test_exact_dots import _hostile_cache, _reference_stats


def _bits(x) -> bytes:
    return np.ascontiguousarray(x).tobytes()


@pytest.fixture(autouse=True)
def _compiled_always(monkeypatch):
    """Small caches take the compiled pass too (``reduce_cache`` uses it from the table's "reduce" size on)."""

    monkeypatch.setitem(COMPILED_MIN_SIZE, "reduce", MinSize(0, 0, "candidates"))
    # the kernel loaded first: a reduction that starts while it loads takes the BLAS path for its first slabs
    # (test_slabs_take_the_blas_path_while_the_kernel_loads), and these tests are about the compiled one
    assert fused_gram.load_kernel().wait(600)


def test_kernel_equals_exact_products_where_the_rows_are_certified():
    rng = np.random.default_rng(3)
    n, K, D = 23, 4, 96
    for dtype in (np.float16, np.float32):
        raw = (rng.standard_normal((n, D)) / 10).astype(np.float16).astype(dtype)  # float16 values: certified
        ex = (rng.standard_normal((n, K, D)) / 10).astype(np.float16).astype(dtype)
        text = (rng.standard_normal((6, D)) / 10).astype(np.float16).astype(np.float64)
        image_start = np.array([0, 5, 5, 12, 23])  # image 1 has no candidates
        pair_image = np.array([0, 0, 1, 3, 3, 3])
        pair_query = np.array([4, 1, 2, 0, 5, 0])  # a query twice for one image: two pairs, same rows
        g, e = fused_gram_dots(raw, ex, image_start, pair_image, pair_query, text)
        v = np.concatenate([raw[:, None], ex], axis=1).astype(np.float64)
        assert _bits(g) == _bits(row_dots(v[:, :, None], v[:, None]))  # exact: the fixed order's bits
        rows = pair_rows(image_start, pair_image)
        assert rows.tolist() == [0, 5, 10, 10, 21, 32, 43]
        for p in range(pair_image.size):
            c0, c1 = image_start[pair_image[p]], image_start[pair_image[p] + 1]
            want = row_dots(v[c0:c1], text[pair_query[p]][None, None])
            assert _bits(e[rows[p]:rows[p + 1]]) == _bits(want), p


def test_kernel_input_errors_are_one_line():
    raw = np.zeros((3, 8), np.float16)
    ex = np.zeros((3, 2, 8), np.float16)
    text = np.zeros((1, 8))
    with pytest.raises(TypeError, match=re.escape("`raw` and `experts` must both be float16 or float32")):
        fused_gram_dots(raw, ex.astype(np.float32), [0, 3], [0], [0], text)
    with pytest.raises(ValueError, match=re.escape("`image_start` must rise from 0 to n = 3")):
        fused_gram_dots(raw, ex, [0, 2], [0], [0], text)
    with pytest.raises(ValueError, match=re.escape("`pair_query` must index the 1 rows of `text`")):
        fused_gram_dots(raw, ex, [0, 3], [0], [1], text)
    with pytest.raises(ValueError, match=re.escape("`pair_image` must be sorted image indices below 1")):
        fused_gram_dots(raw, ex, [0, 3], [1], [0], text)


@pytest.mark.parametrize("dtype,scale,zeros", [("float16", 1.0, False), ("float16", 1.0, True),
                                               ("float16", 2.0 ** -12, False), ("float16", 2.0 ** 9, False),
                                               ("float32", 1.0, False), ("float32", 1.0, True),
                                               ("float32", 1e-30, False), ("float32", 1e30, False)])
def test_compiled_slab_equals_the_blas_slab_and_the_fixed_order(tmp_path, dtype, scale, zeros):
    """Hostile caches: sparse rows (exact zeros, -0.0 products), subnormal float16, uncertified float32
    (full precision, huge and tiny scales), duplicate candidates; slabs of image subsets with their
    samples in a shuffled order."""
    path = _hostile_cache(tmp_path, dtype, scale, zeros=zeros, name="fused")
    g_ref, a_ref, _ = _reference_stats(path)
    rng = np.random.default_rng(5)
    with open_cache(path) as c:
        for images in (np.arange(c.n_images), np.array([1, 2, 5]), np.array([6])):
            samples = rng.permutation(np.flatnonzero(np.isin(c.sample_image, images)))
            slab = read_slab(c, images, samples)
            g1, a1 = reduce_slab(c, slab)
            g0, a0 = reduce_slab(c, slab, compiled=False)
            assert _bits(g1) == _bits(g0) and _bits(a1) == _bits(a0)
            cand = np.concatenate([np.arange(c.candidate_offsets[i], c.candidate_offsets[i + 1]) for i in images])
            pairs = np.concatenate([np.arange(c.iou_offsets[s], c.iou_offsets[s + 1]) for s in samples])
            assert _bits(g1) == _bits(g_ref[cand]) and _bits(a1) == _bits(a_ref[pairs])


def test_shared_queries_and_images_without_samples(tmp_path):
    """Two samples of one image with the same query share one pair of dots; an image no sample uses gets
    its Gram only."""
    rng = np.random.default_rng(8)
    arrays = build_arrays(rng, n_images=5, K=2, dim=24, n_queries=4, samples_per_image=2)
    img, q = arrays["sample_image"], arrays["sample_query"]
    first = np.flatnonzero(img == 2)
    q[first] = q[first[0]]  # image 2's samples ask the same query
    keep = img != 3  # image 3: no sample
    off = arrays["iou_offsets"]
    arrays["iou"] = np.concatenate([arrays["iou"][off[s]:off[s + 1]] for s in np.flatnonzero(keep)])
    arrays["iou_offsets"] = np.concatenate([[0], np.cumsum(np.diff(off)[keep])])
    arrays["sample_image"], arrays["sample_query"] = img[keep], q[keep]
    arrays["split"] = arrays["split"][keep]
    path = write_h5_cache(tmp_path / "shared.h5", arrays, dtype="float16")
    g_ref, a_ref, _ = _reference_stats(path)
    for max_candidates, n_jobs in ((4096, 1), (7, 2)):  # the workers get the choice with their task
        st = reduce_cache(path, max_candidates=max_candidates, execution=Execution(jobs=n_jobs))
        assert _bits(st.gram) == _bits(g_ref) and _bits(st.a) == _bits(a_ref)
    with open_cache(path) as c:
        slab = read_slab(c, np.arange(c.n_images), np.arange(c.n_samples)[::-1])
        g1, a1 = reduce_slab(c, slab)
        g0, a0 = reduce_slab(c, slab, compiled=False)
        assert _bits(g1) == _bits(g0) and _bits(a1) == _bits(a0)


def test_negative_zero_dots_keep_their_sign(tmp_path):
    """Rows with disjoint supports and negative entries: every product is -0.0, so the fixed-order sum is
    -0.0 where an accumulator starting at +0.0 would give +0.0 (the kernel's; the caller must recompute)."""
    rng = np.random.default_rng(9)
    arrays = build_arrays(rng, n_images=3, K=2, dim=8, n_queries=3, samples_per_image=2)
    raw, ex, text = arrays["raw"], arrays["expert_features"], arrays["text"]
    c = arrays["candidate_offsets"][1]  # a candidate of image 1
    raw[c] = [-1, -2, -1, -1, 0, 0, 0, 0]
    ex[c, 0] = [0, 0, 0, 0, -3, -1, -1, -2]  # every product with Raw's entries: -0.0
    ex[c, 1] = [-1, 0, -1, 0, -1, 0, -1, 0]
    q = arrays["sample_query"][arrays["sample_image"] == 1]
    text[q] = [0, 0, 0, 0, -1, -1, -1, -1]  # its dot with Raw: -0.0
    path = write_h5_cache(tmp_path / "negzero.h5", arrays, dtype="float16")
    g_ref, a_ref, _ = _reference_stats(path)
    assert np.signbit(g_ref[c, 0, 1]) and g_ref[c, 0, 1] == 0  # the case is there
    pair = arrays["iou_offsets"][np.flatnonzero(arrays["sample_image"] == 1)[0]]  # the first pair of image 1: c
    assert np.signbit(a_ref[pair, 0]) and a_ref[pair, 0] == 0
    st = reduce_cache(path)
    assert _bits(st.gram) == _bits(g_ref) and _bits(st.a) == _bits(a_ref)
    assert np.signbit(st.gram[c, 0, 1]) and np.signbit(st.a[pair, 0])


def test_the_threshold_picks_the_path_and_not_the_numbers(tmp_path, monkeypatch):
    import qmsr_oracle.stats._reduce as stats_mod

    path = _hostile_cache(tmp_path, "float16", 1.0, zeros=True, name="thr")
    calls = []
    real = stats_mod.reduce_slab
    monkeypatch.setattr(stats_mod, "reduce_slab", lambda *a, **kw: calls.append(kw["compiled"]) or real(*a, **kw))
    with_compiled = reduce_cache(path)
    monkeypatch.setitem(COMPILED_MIN_SIZE, "reduce", MinSize(10 ** 9, 10 ** 9, "candidates"))
    without = reduce_cache(path)
    assert calls and set(calls[:len(calls) // 2]) == {True} and set(calls[len(calls) // 2:]) == {False}
    assert _bits(with_compiled.gram) == _bits(without.gram) and _bits(with_compiled.a) == _bits(without.a)


def test_slabs_take_the_blas_path_while_the_kernel_loads(tmp_path, monkeypatch):
    """A process's first compiled reduction does not wait for numba: slabs run on BLAS until the kernel is in."""
    import threading

    import qmsr_oracle.stats._reduce as stats_mod

    path = _hostile_cache(tmp_path, "float16", 1.0, zeros=True, name="load")
    g_ref, a_ref, _ = _reference_stats(path)
    # a process where the kernel is not loaded yet, and whose load ends after the second slab
    ready, release = threading.Event(), threading.Event()
    monkeypatch.setattr(fused_gram, "_READY", ready)
    monkeypatch.setattr(fused_gram, "_LOADER", [])
    monkeypatch.setattr(fused_gram, "_warm", lambda: release.wait(60) and ready.set())
    assert not fused_gram.kernel_ready()
    calls = []
    real = stats_mod.reduce_slab

    def spy(*a, **kw):
        calls.append(kw["compiled"])
        if len(calls) == 2:
            release.set()
            assert ready.wait(60)
        return real(*a, **kw)

    monkeypatch.setattr(stats_mod, "reduce_slab", spy)
    st = reduce_cache(path, max_candidates=4)
    assert len(calls) > 3 and calls[:2] == [False, False] and set(calls[2:]) == {True}, calls
    assert len(fused_gram._LOADER) == 1  # one loader thread started
    fused_gram._LOADER[0].join(60)
    assert _bits(st.gram) == _bits(g_ref) and _bits(st.a) == _bits(a_ref)
    # loaded: the next reduction starts no loader and runs every slab compiled
    calls.clear()
    monkeypatch.setattr(fused_gram, "_LOADER", [])
    st = reduce_cache(path, max_candidates=4)
    assert calls and set(calls) == {True} and fused_gram._LOADER == []
    assert _bits(st.gram) == _bits(g_ref) and _bits(st.a) == _bits(a_ref)


def test_a_failed_background_load_is_raised_by_the_next_compiled_call(monkeypatch):
    import threading

    def broken():
        raise ImportError("no numba here")

    monkeypatch.setattr(fused_gram, "_READY", threading.Event())
    monkeypatch.setattr(fused_gram, "_LOADER", [])
    monkeypatch.setattr(fused_gram, "_kernel", broken)
    assert fused_gram.load_kernel().wait(60) and fused_gram.kernel_ready()  # ended: the slabs go compiled now
    fused_gram._LOADER[0].join(60)
    raw = np.ones((2, 8), np.float16)
    with pytest.raises(ImportError, match="no numba here"):
        fused_gram_dots(raw, np.ones((2, 1, 8), np.float16), np.array([0, 2]), np.array([0]), np.array([0]),
                        np.ones((1, 8)))
