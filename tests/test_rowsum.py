"""Row-deterministic sums (``solvers.rowsum``) and the reduction built on them (issue 8, section 0)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solvers.reduction import candidate_gram, image_dots, text_rows
from solvers.exact_dots import upper_gram
from solvers.rowsum import fold_sum, row_dots, tree_sum


def _tree_reference(x):
    """The fixed order written recursively: fold the second half (ceil split) onto the first."""
    x = list(x)
    while len(x) > 1:
        h = (len(x) + 1) // 2
        x = [x[i] + x[i + h] if i + h < len(x) else x[i] for i in range(h)]
    return x[0] if x else 0.0


@pytest.mark.parametrize("n", [0, 1, 2, 3, 7, 64, 1000, 1023])
def test_tree_sum_is_the_stated_order(n):
    rng = np.random.default_rng(n)
    x = rng.standard_normal((4, n)) * 10.0 ** rng.integers(-8, 8, (4, n))
    got = tree_sum(x)
    for r in range(4):
        assert got[r] == _tree_reference(x[r])  # bitwise: the same operations in the same order
        # and accurate: a pairwise sum errs by at most ~log2(n) eps sum|x|
        assert abs(got[r] - math.fsum(x[r])) <= (math.log2(max(n, 2)) + 1) * 2.3e-16 * np.abs(x[r]).sum()
    if n:
        np.testing.assert_array_equal(fold_sum(np.ascontiguousarray(x.T)), got)


def test_row_dots_do_not_depend_on_position_or_block():
    """The same row at any position of any batch and block size gives the same bits."""
    rng = np.random.default_rng(5)
    base = rng.standard_normal((30, 257)).astype(np.float32).astype(np.float64)
    t = rng.standard_normal(257)
    ref = np.array([_tree_reference(list(base[i] * t)) for i in range(30)])
    for block in (1, 257, 1000, 1 << 19):
        pick = rng.integers(0, 30, 200)
        np.testing.assert_array_equal(row_dots(base[pick], t[None], block=block), ref[pick])


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_duplicate_candidates_get_bitwise_identical_statistics(dtype):
    """Candidates with the same stored features, anywhere in a chunk, get the same Gram and dots
    (batched BLAS products gave such rows one-ulp-apart dots)."""
    rng = np.random.default_rng(9)
    raw = rng.standard_normal((40, 96)).astype(dtype)
    ex = (raw[:, None] + 0.3 * rng.standard_normal((40, 4, 96))).astype(dtype)
    pick = np.concatenate([np.arange(40), rng.integers(0, 40, 160)])
    g, rows = candidate_gram(raw[pick], ex[pick])
    text = rng.standard_normal((3, 96)).astype(dtype)
    dots = image_dots(rows, 0, pick.size, text_rows(text))
    for j in range(40, pick.size):
        i = pick[j]
        assert g[j].tobytes() == g[i].tobytes() and dots[j].tobytes() == dots[i].tobytes()
    np.testing.assert_array_equal(g, np.swapaxes(g, 1, 2))
    # against float64 matrix products: the same statistics to rounding
    V = np.concatenate([raw[pick][:, None], ex[pick]], axis=1).astype(np.float64)
    V /= np.linalg.norm(V, axis=-1, keepdims=True)
    np.testing.assert_allclose(g, V @ np.swapaxes(V, 1, 2), rtol=0, atol=1e-14)
    T = text.astype(np.float64) / np.linalg.norm(text.astype(np.float64), axis=1, keepdims=True)
    np.testing.assert_allclose(dots, V @ T.T, rtol=0, atol=1e-14)


@pytest.mark.parametrize("shape", [(0, 3, 5), (1, 1, 1), (7, 4, 33), (50, 10, 64), (5, 3, 0)])
def test_upper_gram_equals_the_full_fixed_order_product(shape):
    v = np.random.default_rng(1).standard_normal(shape)
    ref = row_dots(v[:, :, None, :], v[:, None, :, :])
    np.testing.assert_array_equal(upper_gram(v, block=500), ref)
