"""Batched products that equal the fixed-order sums bit for bit (``solvers.exact_dots``, issue 12 section 2).

The claim (``docs/theory/exact-dots.md``): where a row's squared norm is at most
``2**52`` times the square of a power of two dividing all its entries, every
summation order of its dot products is exact, so a BLAS product returns the
bits of :mod:`solvers.rowsum`'s fixed order. Everything else falls back to
that order. The references here are independent: exact rational arithmetic
(``fractions``, ``math.fsum``) and the element-wise fixed order itself.
"""

from __future__ import annotations

import math
import re
from fractions import Fraction

import numpy as np
import pytest

from qmsr_oracle.execution import Execution
from qmsr_oracle.stats import read_slab, reduce_cache, reduce_images, reduce_slab
from qmsr_oracle.cache import open_cache
from solvers.exact_dots import (certify_vectors, dtype_granule, exact_dots, exact_gram, granule, upper_gram)
from solvers.rowsum import row_dots
from tests.cachegen import build_arrays, write_h5_cache


def _v2(x: float) -> float:
    """The largest power of two dividing ``x`` (exact rational arithmetic)."""
    f = Fraction(x)
    p, q = f.numerator, f.denominator
    e = (abs(p) & -abs(p)).bit_length() - 1 - (q.bit_length() - 1)  # q is a power of two
    return math.ldexp(1.0, e)


def _bits(x) -> bytes:
    return np.ascontiguousarray(x).tobytes()


# -- granule


def test_granule_is_the_largest_power_of_two_dividing_every_entry():
    rng = np.random.default_rng(0)
    rows = [rng.standard_normal(7).astype(np.float16).astype(np.float64) * 2.0 ** rng.integers(-20, 10, 7),
            np.array([0.75, 2.0, 0.0, -6.0]),
            np.array([2.0 ** -24, 3 * 2.0 ** -24, 0.0]),  # float16 subnormals
            rng.standard_normal(9).astype(np.float32).astype(np.float64),
            np.array([2.0 ** -1074, 1.0]),  # float64's least subnormal
            np.array([1e300, -3e300])]
    for r in rows:
        want = min(_v2(float(v)) for v in r if v != 0)
        assert granule(r[None])[0] == want
    assert granule(np.zeros((1, 5)))[0] == np.inf  # zero divides by anything
    assert granule(np.array([[1.0, np.nan]]))[0] == 0.0 and granule(np.array([[np.inf, 1.0]]))[0] == 0.0


def test_every_value_of_a_dtype_is_a_multiple_of_its_granule():
    bits = np.arange(65536, dtype=np.uint16).view(np.float16)
    finite = bits[np.isfinite(bits)].astype(np.float64)
    g = dtype_granule(np.float16)
    assert g == 2.0 ** -24 and np.all(np.mod(finite / g, 1.0) == 0)
    assert dtype_granule(np.float32) == 2.0 ** -149 and dtype_granule(np.float64) == 0.0


# -- the Gram


def _cases():
    rng = np.random.default_rng(1)
    unit = (rng.standard_normal((40, 6, 256)) / 16).astype(np.float16)  # |x|^2 ~ 1: the dtype's granule certifies
    wide = (rng.standard_normal((20, 4, 64)) * 2.0 ** rng.integers(-24, 15, (20, 4, 64))).astype(np.float16)
    return {
        "float16-unit": (unit, True),
        "float16-huge": ((unit.astype(np.float32) * 2.0 ** 12).astype(np.float16), True),  # tier 2 certifies
        "float16-tiny": ((unit.astype(np.float32) * 2.0 ** -12).astype(np.float16), True),  # subnormals
        "float16-wide-range": (wide, False),  # 2**-24 .. 2**15 in one row: no certificate
        "float32-full": (rng.standard_normal((30, 5, 300)).astype(np.float32), False),
        "float64-arbitrary": (rng.standard_normal((10, 3, 100)), False),
    }


@pytest.mark.parametrize("name", list(_cases()))
def test_exact_gram_is_the_fixed_order_sum_bit_for_bit(name):
    x, certified = _cases()[name]
    x64 = x.astype(np.float64)
    ref = upper_gram(x64)
    np.testing.assert_array_equal(ref, row_dots(x64[:, :, None], x64[:, None]))
    res = exact_gram(x)
    assert _bits(res.gram) == _bits(ref)
    cert = res.granule > 0
    if certified:
        assert res.n_fallback == 0 and cert.all()
    else:  # the hostile case is real: a plain BLAS product differs from the fixed order somewhere
        assert not np.array_equal(np.matmul(x64, x64.transpose(0, 2, 1)), ref)
        assert res.n_fallback > 0
    # a certified pair's entry is the exact sum (math.fsum rounds once; the products are exact)
    for c in range(min(x.shape[0], 6)):
        for i in range(x.shape[1]):
            for j in range(x.shape[1]):
                if cert[c, i] and cert[c, j]:
                    assert res.gram[c, i, j] == math.fsum((x64[c, i] * x64[c, j]).tolist())


def test_certificate_stops_exactly_at_its_bound():
    g = 2.0 ** -10
    x = np.array([[[(2.0 ** 26 - 1) * g, g]],  # |x|^2 = (2**52 - 2**27 + 2) g^2 <= 2**52 g^2: certified
                  [[2.0 ** 26 * g, g]]])         # |x|^2 = (2**52 + 1) g^2: not
    np.testing.assert_array_equal(granule(x[:, 0]), [g, g])
    res = exact_gram(x)
    assert res.granule[0, 0] == g and res.granule[1, 0] == 0.0 and res.n_fallback == 1
    assert _bits(res.gram) == _bits(upper_gram(x))


def test_negative_zero_from_the_fixed_order_is_kept():
    """(1, +0) . (-0, -1) sums two -0.0 products: the fixed order gives -0.0, a BLAS accumulator +0.0."""
    x = np.array([[[1.0, 0.0], [-0.0, -1.0]]], dtype=np.float16)
    ref = upper_gram(x.astype(np.float64))
    assert np.signbit(ref[0, 0, 1])
    res = exact_gram(x)
    assert _bits(res.gram) == _bits(ref) and res.n_fallback == 1


def test_duplicates_get_the_same_bits_wherever_they_sit():
    rng = np.random.default_rng(2)
    base = (rng.standard_normal((12, 5, 128)) / 11).astype(np.float16)
    for n in (1, 7, 300):
        pick = rng.integers(0, 12, n)
        res = exact_gram(base[pick])
        ref = exact_gram(base).gram
        assert _bits(res.gram) == _bits(ref[pick])


def test_exact_gram_refuses_bad_shapes():
    with pytest.raises(ValueError, match=re.escape("`x` must be a 3-D array [n, k, D], found shape (3, 4)")):
        exact_gram(np.zeros((3, 4)))
    with pytest.raises(TypeError, match=re.escape("`x` must hold floating-point values, found int64")):
        exact_gram(np.zeros((1, 2, 3), dtype=np.int64))


# -- the dots with texts


@pytest.mark.parametrize("tdtype", [np.float16, np.float32])
@pytest.mark.parametrize("name", ["float16-unit", "float16-wide-range", "float32-full"])
def test_exact_dots_are_the_fixed_order_sums_bit_for_bit(name, tdtype):
    x, _ = _cases()[name]
    rng = np.random.default_rng(3)
    t = (rng.standard_normal((4, x.shape[2])) / 16).astype(tdtype)
    t[3] = 0.0
    t[3, 0] = 1.0  # dots with a one-hot text: exact zeros where x[..., 0] is zero
    res = exact_gram(x)
    t64, tg = certify_vectors(t)
    got = exact_dots(res.x, t64, x_granule=res.granule, t_granule=tg, block=7)
    ref = row_dots(res.x[:, :, None, :], t64[None, None])
    assert _bits(got) == _bits(ref)
    if tdtype == np.float16:
        assert (tg > 0).all()


def test_exact_dots_keep_the_sign_of_zero():
    x = np.array([[[1.0, 0.0]]])
    t = np.array([[-0.0, -1.0]])
    got = exact_dots(x, t, x_granule=np.ones((1, 1)), t_granule=np.ones(1))
    assert np.signbit(got[0, 0, 0]) and _bits(got) == _bits(row_dots(x[:, :, None], t[None, None]))


# -- the reduction of a cache


def _hostile_cache(tmp_path, dtype, scale, *, zeros=False, name="c"):
    rng = np.random.default_rng(11)
    arrays = build_arrays(rng, n_images=7, K=3, dim=40, n_queries=4, samples_per_image=3)
    off = arrays["candidate_offsets"]
    for key in ("raw", "expert_features", "text"):
        arrays[key] = arrays[key] * scale
    if zeros:  # sparse features: many entries exactly zero (-0.0 products), rows still non-zero
        for key in ("raw", "expert_features", "text"):
            mask = rng.random(arrays[key].shape) < 0.6
            mask[..., 0] = False
            arrays[key] = np.where(mask, 0.0, arrays[key])
    # duplicated candidates: image 1 repeats image 0's first candidates
    m = min(off[1] - off[0], off[2] - off[1])
    arrays["raw"][off[1]:off[1] + m] = arrays["raw"][off[0]:off[0] + m]
    arrays["expert_features"][off[1]:off[1] + m] = arrays["expert_features"][off[0]:off[0] + m]
    return write_h5_cache(tmp_path / f"{name}-{dtype}-{scale}.h5", arrays, dtype=dtype)


def _reference_stats(path):
    """Gram and dots computed independently in the fixed order (solvers.rowsum only), from the stored values."""
    with open_cache(path) as c:
        raw, ex = c.read_candidates(0, c.n_candidates, dtype=None)
        text = c.read_text(np.arange(c.n_queries)).astype(np.float64)
        v = np.concatenate([raw[:, None], ex], axis=1).astype(np.float64)
        g = row_dots(v[:, :, None], v[:, None])
        norm = np.sqrt(np.diagonal(g, axis1=1, axis2=2))
        g = g / (norm[:, :, None] * norm[:, None, :])  # the former candidate_gram, step for step
        tn = np.sqrt(row_dots(text, text))
        a = np.empty((c.iou.shape[0], v.shape[1]))
        for s in range(c.n_samples):
            img, q = c.sample_image[s], c.sample_query[s]
            rows = slice(c.candidate_offsets[img], c.candidate_offsets[img + 1])
            a[c.iou_offsets[s]:c.iou_offsets[s + 1]] = row_dots(v[rows], text[q][None, None]) / (norm[rows] * tn[q])
        old_a = np.empty_like(a)  # the former definition: dots with the unit text
        unit = text / tn[:, None]
        for s in range(c.n_samples):
            img, q = c.sample_image[s], c.sample_query[s]
            rows = slice(c.candidate_offsets[img], c.candidate_offsets[img + 1])
            old_a[c.iou_offsets[s]:c.iou_offsets[s + 1]] = row_dots(v[rows], unit[q][None, None]) / norm[rows]
    return g, a, old_a


@pytest.mark.parametrize("dtype,scale,zeros", [("float16", 1.0, False), ("float16", 1.0, True),
                                               ("float16", 2.0 ** 9, False), ("float16", 2.0 ** -9, False),
                                               ("float32", 1.0, False), ("float32", 1.0, True),
                                               ("float32", 1e-30, False), ("float32", 1e30, False)])
def test_reduce_cache_gives_the_fixed_order_statistics_bit_for_bit(tmp_path, dtype, scale, zeros):
    path = _hostile_cache(tmp_path, dtype, scale, zeros=zeros)
    g, a, old_a = _reference_stats(path)
    for max_candidates, n_jobs in ((4096, 1), (5, 2), (1, 1)):
        st = reduce_cache(path, max_candidates=max_candidates, execution=Execution(jobs=n_jobs))
        assert _bits(st.gram) == _bits(g), (max_candidates, n_jobs)
        assert _bits(st.a) == _bits(a), (max_candidates, n_jobs)
    # the dots equal the former unit-text dots to rounding (|a| <= 1; a few ulps of 1)
    np.testing.assert_allclose(st.a, old_a, rtol=0, atol=1e-14)
    with open_cache(path) as c:  # any block inside a slab: the same bits
        slab = read_slab(c, np.arange(c.n_images), np.arange(c.n_samples))
        for block in (1, 3):
            gb, ab = reduce_slab(c, slab, block=block)
            assert _bits(gb) == _bits(g) and _bits(ab) == _bits(a)


def test_reduce_images_is_the_per_chunk_kernel(tmp_path):
    """Any partition of the images (and any sample order) gives the full reduction's rows."""
    path = _hostile_cache(tmp_path, "float16", 1.0)
    full = reduce_cache(path)
    with open_cache(path) as c:
        rng = np.random.default_rng(4)
        for images in (np.array([2, 3, 4]), np.array([0, 5]), np.array([6])):
            samples = rng.permutation(np.flatnonzero(np.isin(c.sample_image, images)))
            gram, a = reduce_images(c, images, samples)
            cand = np.concatenate([np.arange(c.candidate_offsets[i], c.candidate_offsets[i + 1]) for i in images])
            pairs = np.concatenate([np.arange(c.iou_offsets[s], c.iou_offsets[s + 1]) for s in samples])
            assert _bits(gram) == _bits(full.gram[cand]) and _bits(a) == _bits(full.a[pairs])
        gram, a = reduce_images(c, np.array([1]), np.array([], dtype=np.int64))
        assert a.shape == (0, c.K + 1) and _bits(gram) == _bits(full.gram[c.candidate_offsets[1]:c.candidate_offsets[2]])
        with pytest.raises(ValueError, match=re.escape("`images` must be sorted unique image rows of")):
            reduce_images(c, np.array([3, 2]), np.array([], dtype=np.int64))
        with pytest.raises(ValueError, match=re.escape("`samples`: every sample's image must be among `images`")):
            reduce_images(c, np.array([0]), np.flatnonzero(c.sample_image == 1))


# -- the floor benchmark's answer check


def test_floor_check_passes_on_the_statistics_and_fails_on_a_flipped_bit(tmp_path):
    import h5py

    from benchmarks.floor import AnswerMismatch, check_statistics, floor
    from qmsr_oracle.stats import write_stats

    path = _hostile_cache(tmp_path, "float16", 1.0)
    stats = write_stats(reduce_cache(path), tmp_path / "s.stats.h5")
    for backend in ("torch.bmm", "numpy.matmul"):
        first = floor(path, 6, backend=backend)["_first"]
        out = check_statistics(path, stats, n_images=7, seed=0, first_gram=first, reference=stats)
        assert out["images"] == 7 and out["floor_slab_bitwise_equal"] and out["a_max_abs_diff_to_reference"] == 0
    for name, row in (("stats/gram", 3), ("stats/a", 5)):
        bad = tmp_path / f"bad-{name.replace('/', '-')}.h5"
        bad.write_bytes(stats.read_bytes())
        with h5py.File(bad, "r+") as f:
            x = f[name][()]
            x.reshape(x.shape[0], -1)[row, 0] = np.nextafter(x.reshape(x.shape[0], -1)[row, 0], 2.0)  # one ulp
            f[name][...] = x
        with pytest.raises(AnswerMismatch, match="differ"):
            check_statistics(path, bad, n_images=7, seed=0, first_gram=first)
