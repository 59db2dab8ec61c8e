"""The compiled interval kernels (``solvers.intervals._compiled``) against the numpy reference, bit for bit.

``segment_intervals`` and ``hull_intervals`` run numba kernels from the
``"intervals"`` threshold of ``solvers._jit.COMPILED_MIN_SIZE`` on
(``compiled=None``, or always with ``compiled=True``); ``compiled=False`` is
the readable reference in ``solvers.intervals._reference``. Both must give the same bytes for every field on
seeded batches with hostile rows: duplicate experts, an expert equal to
``-Raw`` (degenerate), ``D < K + 1`` (singular Gram), all-negative and
all-positive cosines, tiny and huge scales, ``max_iter = 1`` (the NNLS stops),
allowed masks with only Raw, exact zeros and signed zeros, duplicated rows.
A single reordered sum, a fused multiply-add or a changed first-best rule
shows up here as flipped bits (``test_fma_or_reordering_would_be_seen``
shows that such changes are visible on these batches).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

import solvers.intervals._api as api
from solvers import _jit
from solvers.intervals import STATUS_MAX_ITER, hull_intervals, segment_intervals
from solvers.intervals._rows import _gram_checks, _quad

FIELDS = ("status", "lo", "hi", "lam_lo", "lam_hi", "degenerate", "expert_lo", "expert_hi")


def _bits_equal(x, y) -> bool:
    if x is None or y is None:
        return x is None and y is None
    x, y = np.asarray(x), np.asarray(y)
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def assert_same(got, ref):
    for f in FIELDS:
        g, r = getattr(got, f), getattr(ref, f)
        if not _bits_equal(g, r):
            bad = np.flatnonzero(np.asarray(g != r).reshape(len(np.asarray(g)), -1).any(axis=1))
            raise AssertionError(f"field `{f}` differs (bits) in {bad.size} rows, first {bad[:5].tolist()}")


def _unit(x, axis):
    return x / np.linalg.norm(x, axis=axis, keepdims=True)


def _features(rng, N, D, n, kind):
    """Unit features [N, D, n] and a unit text [N, D] of one hostile kind."""
    u = _unit(rng.standard_normal((N, D)), 1)
    spread = {"close": 0.3, "wide": 2.0}.get(kind, 1.0)
    X = _unit(u[:, :, None] + spread * rng.standard_normal((N, D, n)) / np.sqrt(D), 1)
    t = _unit(rng.standard_normal((N, D)) + 0.5 * u, 1)
    if kind == "duplicate":
        X[:, :, 2] = X[:, :, 1]
        X[:, :, n - 1] = X[:, :, 0]
    elif kind == "anti_raw":  # expert = -Raw: the origin is on a segment (degenerate)
        X[:, :, 1] = -X[:, :, 0]
    elif kind == "near_anti_raw":  # the origin at ~1e-7 .. 1e-5 from a segment (around tol = 1e-6)
        w = _unit(rng.standard_normal((N, D)), 1)
        eps = 10.0 ** rng.uniform(-7, -5, (N, 1))
        X[:, :, 1] = _unit(-X[:, :, 0] + eps * w, 1)
    elif kind == "origin_in_hull":  # the origin inside the hull, away from every segment
        X[:, :, 3] = _unit(-(X[:, :, 1] + X[:, :, 2]), 1)
    elif kind == "negative":
        t = -_unit(X.sum(axis=2), 1)
    elif kind == "positive":
        t = _unit(X.sum(axis=2), 1)
    elif kind == "orthogonal":  # a text orthogonal to Raw: a_0 = 0 exactly after the projection
        t = _unit(t - np.einsum("nd,nd->n", t, X[:, :, 0])[:, None] * X[:, :, 0], 1)
    return X, t


def _batch(seed, N=400, n=10):
    """Rows of every kind, ``D`` from 3 (singular) to 48, shuffled, with duplicated rows."""
    rng = np.random.default_rng(seed)
    kinds = ["plain", "close", "wide", "duplicate", "anti_raw", "near_anti_raw", "origin_in_hull", "negative",
             "positive", "orthogonal"]
    Gs, As = [], []
    for kind in kinds:
        for D in (3, 7, 48):
            X, t = _features(rng, N // (len(kinds) * 3) + 1, D, n, kind)
            Gs.append(np.einsum("ndi,ndj->nij", X, X))
            As.append(np.einsum("ndi,nd->ni", X, t))
    G, a = np.concatenate(Gs), np.concatenate(As)
    G = 0.5 * (G + np.swapaxes(G, 1, 2))  # exactly symmetric
    a[::11] = np.where(np.abs(a[::11]) < 0.2, 0.0, a[::11])  # exact zeros
    a[5::13, 2] = -0.0
    G[7::17] = np.eye(n)  # orthonormal features: zeros everywhere off the diagonal
    idx = rng.permutation(len(a))
    idx = np.concatenate([idx, idx[:37]])  # duplicated rows in other positions
    return np.ascontiguousarray(G[idx]), np.ascontiguousarray(a[idx])


def _masks(rng, N, n):
    m = rng.random((N, n)) < 0.5
    m[:, 0] = True
    m[::9, 1:] = False  # only Raw
    m[4::9] = True
    return m


def _both(fn, G, a, **kw):
    return fn(G, a, **kw, compiled=True), fn(G, a, **kw, compiled=False)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("fn", [segment_intervals, hull_intervals], ids=["single", "unrestricted"])
def test_compiled_equals_numpy_bit_for_bit(seed, fn):
    G, a = _batch(seed)
    got, ref = _both(fn, G, a, tol=1e-6)
    assert_same(got, ref)
    # the batches reach the branches the kernels must get right
    assert ref.degenerate.any() and not ref.degenerate.all()
    assert (ref.lo < 0).any() and (ref.lo > 0).any()


@pytest.mark.parametrize("fn", [segment_intervals, hull_intervals], ids=["single", "unrestricted"])
def test_compiled_equals_numpy_with_allowed_masks(fn):
    rng = np.random.default_rng(5)
    G, a = _batch(5)
    m = _masks(rng, *a.shape)
    got, ref = _both(fn, G, a, allowed=m, tol=1e-6)
    assert_same(got, ref)
    only_raw = ~m[:, 1:].any(axis=1)
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    np.testing.assert_array_equal(got.hi[only_raw], raw[only_raw])
    np.testing.assert_array_equal(got.lo[only_raw], raw[only_raw])
    # one mask for every row (broadcast, stride 0)
    got, ref = _both(fn, G, a, allowed=m[3], tol=1e-6)
    assert_same(got, ref)


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("scale_a, scale_g", [(1e-200, 1.0), (1e200, 1.0), (1.0, 1e-150), (1.0, 1e150),
                                              (2.0 ** -30, 2.0 ** 40)])
@pytest.mark.parametrize("fn", [segment_intervals, hull_intervals], ids=["single", "unrestricted"])
def test_compiled_equals_numpy_at_tiny_and_huge_scales(fn, scale_a, scale_g):
    G, a = _batch(7, N=200)
    got, ref = _both(fn, G * scale_g, a * scale_a, tol=1e-6)
    assert_same(got, ref)
    assert np.isfinite(ref.hi).all()


@pytest.mark.parametrize("max_iter", [1, 2, 3, 1000, 10**30])
def test_compiled_equals_numpy_when_the_nnls_stops(max_iter):
    G, a = _batch(8, N=300)
    got, ref = _both(hull_intervals, G, a, tol=1e-6, max_iter=max_iter)
    assert_same(got, ref)
    if max_iter == 1:  # the limit is reached in rows (the status comes from the kernel)
        assert (ref.status == STATUS_MAX_ITER).any()
    if max_iter >= 1000:
        assert not (ref.status == STATUS_MAX_ITER).any()


@pytest.mark.parametrize("n", [1, 2, 3, 5, 12])
@pytest.mark.parametrize("fn", [segment_intervals, hull_intervals], ids=["single", "unrestricted"])
def test_compiled_equals_numpy_for_other_sizes(fn, n):
    G, a = _batch(9, N=150, n=n) if n > 3 else _small(n)
    got, ref = _both(fn, G, a, tol=1e-6)
    assert_same(got, ref)


def _small(n):
    rng = np.random.default_rng(10 + n)
    X = _unit(rng.standard_normal((300, 4, n)), 1)
    X[::3, :, n - 1] = -X[::3, :, 0]
    t = _unit(rng.standard_normal((300, 4)), 1)
    G = np.einsum("ndi,ndj->nij", X, X)
    return 0.5 * (G + np.swapaxes(G, 1, 2)), np.einsum("ndi,nd->ni", X, t)


@pytest.mark.parametrize("fn", [segment_intervals, hull_intervals], ids=["single", "unrestricted"])
def test_compiled_one_gram_broadcast_and_empty_batches(fn):
    G, a = _batch(11, N=100)
    got, ref = _both(fn, G[0], a, tol=1e-6)  # one Gram for every row (stride 0)
    assert_same(got, ref)
    got, ref = _both(fn, G[:0], a[:0], tol=1e-6)
    assert_same(got, ref)
    assert got.lo.shape == (0,)


def test_compiled_rows_do_not_depend_on_the_batch():
    G, a = _batch(12, N=200)
    rng = np.random.default_rng(3)
    pick = rng.choice(len(a), 150)
    for fn in (segment_intervals, hull_intervals):
        whole = fn(G, a, compiled=True)
        part = fn(G[pick], a[pick], compiled=True)
        for f in ("lo", "hi", "lam_lo", "lam_hi", "degenerate", "status"):
            assert _bits_equal(getattr(part, f), getattr(whole, f)[pick]), f
        one = fn(G[pick[0]], a[pick[0]], compiled=True)
        assert _bits_equal(one.lam_hi[0], whole.lam_hi[pick[0]])


def test_auto_switches_at_the_row_threshold(monkeypatch):
    """``compiled=None``: numpy below the ``"intervals"`` threshold (no numba import), compiled from there."""
    calls = []
    real = api._compiled
    monkeypatch.setattr(api, "_compiled", lambda: calls.append(1) or real())
    G, a = _batch(14, N=100)
    monkeypatch.setitem(_jit.COMPILED_MIN_SIZE, "intervals", _jit.MinSize(len(a) + 1, len(a) + 1, "rows"))
    small = hull_intervals(G, a)
    assert calls == []
    monkeypatch.setitem(_jit.COMPILED_MIN_SIZE, "intervals", _jit.MinSize(len(a), len(a), "rows"))
    big = hull_intervals(G, a)
    assert len(calls) == 2  # the validation and the kernel
    assert_same(big, small)
    assert segment_intervals(G[:len(a) - 1], a[:len(a) - 1]) is not None and len(calls) == 2


def test_auto_in_a_fresh_process_keeps_numba_out_below_the_threshold():
    import subprocess
    import sys

    code = ("import sys, numpy as np\n"
            "import solvers.intervals as iv\n"
            "G = np.stack([np.eye(3)] * 50); a = np.full((50, 3), 0.3)\n"
            "iv.hull_intervals(G, a); iv.segment_intervals(G, a)\n"
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _hull_in_worker(G, a):
    return hull_intervals(G, a, compiled=True), segment_intervals(G, a, compiled=True)


def test_loky_workers_give_the_same_bits():
    """Workers load the cached kernels and give the parent's bytes (``--jobs``)."""
    from joblib import Parallel, delayed

    G, a = _batch(15, N=200)
    parts = [(0, 90), (90, 151), (151, len(a))]
    got = Parallel(n_jobs=2, backend="loky")(delayed(_hull_in_worker)(G[s:e], a[s:e]) for s, e in parts)
    for (s, e), (h, g) in zip(parts, got):
        assert_same(h, hull_intervals(G[s:e], a[s:e], compiled=False))
        assert_same(g, segment_intervals(G[s:e], a[s:e], compiled=False))


def test_gram_checks_compiled_equal_numpy():
    from solvers.intervals import _compiled as C

    G, _ = _batch(13, N=100)
    G = G.copy()
    G[3, 2, 5] += 1e-3  # asymmetric
    G[4, 1, 1] = 0.0  # zero diagonal
    G[5, 6, 6] = -2.0  # negative diagonal
    G[6, 0, 3] = np.nan
    G[7, 9, 9] = np.inf
    (finite, asym, pos, scale), (finite_r, asym_r, pos_r, scale_r) = C.gram_checks_of(G), _gram_checks(G)
    assert _bits_equal(finite, finite_r) and _bits_equal(pos, pos_r) and _bits_equal(scale, scale_r)
    assert _bits_equal(asym[finite_r], asym_r[finite_r])  # (a non-finite row is refused before its asym is read)
    assert finite_r.sum() == len(G) - 2 and not finite_r[6] and not finite_r[7]
    assert not pos_r[4] and not pos_r[5] and pos_r.sum() == len(G) - 2
    assert asym_r[3] == pytest.approx(1e-3, rel=1e-6) and (asym_r[finite_r] < 1e-15).sum() == len(G) - 3


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize(("G", "a", "msg"), [
    (np.array([[1.0, 0.5], [0.0, 1.0]]), np.zeros(2), "`G` must be symmetric; row 0 has |G - G.T| max 0.5"),
    (np.stack([np.eye(2), np.diag([1.0, 0.0])]), np.zeros(2), "`G` must have a positive diagonal; row 1 has min 0.0"),
    (np.stack([np.eye(2), np.diag([1.0, -3.0])]), np.zeros(2),
     "`G` must have a positive diagonal; row 1 has min -3.0"),
    (np.stack([np.eye(2), np.array([[1.0, np.inf], [np.inf, 1.0]])]), np.zeros(2), "`G` must be finite; row 1 is not"),
])
def test_validation_messages_are_the_same_for_both(compiled, G, a, msg):
    for fn in (segment_intervals, hull_intervals):
        with pytest.raises(ValueError, match=re.escape(msg)):
            fn(G, a, compiled=compiled)
    for fn in (segment_intervals, hull_intervals):
        with pytest.raises(ValueError, match=re.escape("`compiled` must be True, False or None; found 'cuda'")):
            fn(np.eye(2), np.zeros(2), compiled="cuda")


def test_fma_or_reordering_would_be_seen():
    """The batches are sensitive: summing ``_bilinear`` in another order, or fusing its
    multiply-adds, changes bits of the scores (so the bit-for-bit tests can fail)."""
    G, a = _batch(0)
    ref = hull_intervals(G, a, compiled=False)
    lam = ref.lam_hi
    quad = _quad(G, lam)
    rev = np.zeros(len(a))  # the same sums, right to left
    n = a.shape[1]
    for i in range(n - 1, -1, -1):
        inner = G[:, i, n - 1] * lam[:, n - 1]
        for j in range(n - 2, -1, -1):
            inner = inner + G[:, i, j] * lam[:, j]
        rev = rev + lam[:, i] * inner
    assert (rev != quad).sum() > 10
    fused = np.einsum("ni,nij,nj->n", lam, G, lam)  # BLAS/SIMD order
    assert (fused != quad).sum() > 10


def test_the_benchmark_check_fails_on_a_tampered_answer():
    import dataclasses

    from benchmarks.intervals_speed import AnswerMismatch, check_same

    G, a = _batch(16, N=60)
    ref = hull_intervals(G, a, compiled=False)
    check_same(hull_intervals(G, a, compiled=True), ref, "unrestricted")
    hi = ref.hi.copy()
    hi[7] = np.nextafter(hi[7], 2.0)  # one ulp in one row
    with pytest.raises(AnswerMismatch, match="differ in \\['hi'\\]"):
        check_same(dataclasses.replace(ref, hi=hi), ref, "unrestricted")
    seg = segment_intervals(G, a, compiled=False)
    with pytest.raises(AnswerMismatch, match="expert_hi"):
        check_same(dataclasses.replace(seg, expert_hi=seg.expert_hi + 1), seg, "single")


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("big", [1e299, 2e300, 1e306, 1.5e308])
@pytest.mark.parametrize("fn", [segment_intervals, hull_intervals], ids=["single", "unrestricted"])
def test_compiled_equals_numpy_with_huge_gram_entries(fn, big):
    """Symmetric, positive diagonal, entries near the overflow limit: overflows and NaNs come out alike."""
    G, a = _batch(17, N=120, n=6)
    G = G.copy()
    G[::2, 0, 3] = G[::2, 3, 0] = big
    G[1::3, 2, 4] = G[1::3, 4, 2] = -big
    G[2::5, 0, 1] = G[2::5, 1, 0] = -big
    with np.errstate(all="ignore"):
        got, ref = _both(fn, G, a, tol=1e-6)
    assert_same(got, ref)
