"""The reduction's Grams and text dots in one compiled pass per candidate (issue 12, section 2).

For every candidate ``c`` with stored feature rows :math:`v_{c,0..K}`
(Raw, then the K experts; float16 or float32) and every text row
:math:`t_q` asked for its image,

.. math::

    G_{c,ij} = \\sum_d v_{c,i,d}\\, v_{c,j,d}, \\qquad
    E_{c,i,q} = \\sum_d v_{c,i,d}\\, t_{q,d},

summed in float64 without normalisation. :func:`fused_gram_dots` converts a
candidate's K+1 rows to float64 into one small buffer (it stays in the
CPU's first-level caches), then forms the upper triangle of its Gram and its
dots with the image's texts from that buffer: the features are read from
memory once, where the batched-BLAS path (``exact_gram`` then
``exact_dots``, :func:`solvers.exact_dots.exact_gram`) writes a float64 slab
and reads it back twice. Measured on ``paper-test``:
``benchmarks/results/reduce_fused.md``.

Why the numbers are the same, bit for bit
-----------------------------------------
The sums are compiled with re-association (so they vectorise): their order
is not the fixed order of :mod:`solvers.rowsum`. That is exact wherever the
certificate of :mod:`solvers.exact_dots` holds (every partial sum is an
integer multiple of the product of the two rows' granules and representable
in float64, so every order gives the exact value, ``docs/theory/exact-dots.md``).
The caller keeps the same rule as the BLAS path: it accepts an entry only
when both rows are certified and the entry is non-zero, and recomputes every
other in the fixed order. The float16 -> float64 conversion is a table
lookup (exact: every float16 is a float64).

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> raw = (0.03 * rng.standard_normal((5, 64))).astype(np.float16)
>>> ex = (0.03 * rng.standard_normal((5, 2, 64))).astype(np.float16)
>>> text = (0.03 * rng.standard_normal((2, 64))).astype(np.float16).astype(np.float64)
>>> g, e = fused_gram_dots(raw, ex, np.array([0, 3, 5]), np.array([0, 1, 1]), np.array([1, 0, 1]), text)
>>> v = np.concatenate([raw[:, None], ex], axis=1).astype(np.float64)
>>> bool(np.array_equal(g, v @ v.transpose(0, 2, 1)))
True
>>> e.shape   # rows: (image 0, text 1) x 3 candidates, (image 1, text 0) x 2, (image 1, text 1) x 2
(7, 3)
>>> bool(np.array_equal(e[3:5], v[3:5] @ text[0]))
True
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["fused_gram_dots", "pair_rows", "kernel_ready", "load_kernel"]

#: float64 value of every float16 bit pattern (index = the pattern as uint16).
_F16_TABLE = np.arange(1 << 16, dtype=np.uint16).view(np.float16).astype(np.float64)


def _kernel():
    """The compiled kernel (:func:`solvers.fused_gram_compiled.fused`), imported on first use (numba: start-up cost)."""
    from solvers.fused_gram_compiled import fused  # numba: imported when a reduction first runs it

    return fused


#: Set once the compiled kernel has run in this process (its machine code loaded, or compiled, for the one
#: signature every call has), or once a background load (:func:`load_kernel`) has ended, well or not.
_READY = threading.Event()
_LOADER: list = []  # the background loader thread, once started
_LOADER_LOCK = threading.Lock()


def kernel_ready() -> bool:
    """Whether :func:`fused_gram_dots` runs without start-up cost now (its kernel loaded in this process)."""
    return _READY.is_set()


def _warm() -> None:
    try:
        # the docstring's example, as a call: every call has this one signature (uint16 and float32 views,
        # int64 offsets, float64 text), so its machine code is the one later calls use
        rng = np.random.default_rng(0)
        raw = (0.03 * rng.standard_normal((2, 8))).astype(np.float16)
        ex = (0.03 * rng.standard_normal((2, 1, 8))).astype(np.float16)
        fused_gram_dots(raw, ex, np.array([0, 2]), np.array([0]), np.array([0]), np.ones((1, 8)))
    except Exception:  # noqa: BLE001 - no numba, or a compile error: the next compiled call raises it in its caller
        pass
    finally:
        _READY.set()


def load_kernel() -> threading.Event:
    """Start loading the compiled kernel in a background thread (once per process); the event it sets.

    Importing numba (with the ``scipy.linalg`` it imports) and loading the
    kernel's cached machine code takes 0.6-0.8 s in a fresh process. A caller
    with slabs to reduce meanwhile runs them on the batched-BLAS reference
    (``slab_statistics(compiled=False)``, the same numbers, bit for bit), whose
    products run beside the import without the GIL, until the event is set,
    and then on the compiled pass: the first slabs no longer wait for the
    start-up. A load that fails sets the event too; the next compiled call
    then raises its error in its own thread.
    """
    with _LOADER_LOCK:
        if not _LOADER and not _READY.is_set():
            # not a daemon: a process that ends first waits for it (no interpreter shutdown under a compile)
            t = threading.Thread(target=_warm, name="solvers-fused-gram-load")
            _LOADER.append(t)
            t.start()
    return _READY


def pair_rows(image_start: np.ndarray, pair_image: np.ndarray) -> np.ndarray:
    """First row of each (image, text) pair in :func:`fused_gram_dots`' ``dots`` (length ``n_pairs + 1``).

    Pair ``p`` owns rows ``out[p]:out[p + 1]``, one per candidate of its
    image, in the candidates' order.
    """
    counts = np.diff(np.asarray(image_start, dtype=np.int64))[np.asarray(pair_image, dtype=np.int64)]
    out = np.zeros(counts.size + 1, dtype=np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def _iv(raw, experts, image_start, pair_image, pair_query, text):
    raw = np.asarray(raw)
    experts = np.asarray(experts)
    if raw.ndim != 2 or experts.ndim != 3 or experts.shape[0] != raw.shape[0] or experts.shape[2] != raw.shape[1]:
        raise ValueError(f"`raw` [n, D] and `experts` [n, K, D] must agree; found {raw.shape} and {experts.shape}")
    if raw.dtype != experts.dtype or raw.dtype not in (np.float16, np.float32):
        raise TypeError(f"`raw` and `experts` must both be float16 or float32; found {raw.dtype} and {experts.dtype}")
    image_start = np.ascontiguousarray(image_start, dtype=np.int64)
    if (image_start.ndim != 1 or image_start.size == 0 or image_start[0] != 0 or image_start[-1] != raw.shape[0]
            or np.any(np.diff(image_start) < 0)):
        raise ValueError(f"`image_start` must rise from 0 to n = {raw.shape[0]}")
    pair_image = np.ascontiguousarray(pair_image, dtype=np.int64)
    pair_query = np.ascontiguousarray(pair_query, dtype=np.int64)
    text = np.ascontiguousarray(text, dtype=np.float64)
    n_img = image_start.size - 1
    if pair_image.shape != pair_query.shape or pair_image.ndim != 1:
        raise ValueError("`pair_image` and `pair_query` must be 1-D arrays of the same length")
    if pair_image.size and (np.any(np.diff(pair_image) < 0) or pair_image[0] < 0 or pair_image[-1] >= n_img):
        raise ValueError(f"`pair_image` must be sorted image indices below {n_img}")
    if pair_query.size and (pair_query.min() < 0 or pair_query.max() >= text.shape[0]):
        raise ValueError(f"`pair_query` must index the {text.shape[0]} rows of `text`")
    if text.ndim != 2 or (text.shape[0] and text.shape[1] != raw.shape[1]):
        raise ValueError(f"`text` must be [m, D = {raw.shape[1]}]; found {text.shape}")
    return raw, experts, image_start, pair_image, pair_query, text


def fused_gram_dots(raw, experts, image_start, pair_image, pair_query, text):
    """Unnormalised Grams and text dots of a slab's candidates, in one pass (see the module notes).

    Parameters
    ----------
    raw : ndarray [n, D], float16 or float32
    experts : ndarray [n, K, D], the same dtype
        Stored features of ``n`` candidates, grouped by image.
    image_start : ndarray of int [n_images + 1]
        Image ``j`` owns candidates ``image_start[j]:image_start[j + 1]``.
    pair_image, pair_query : ndarray of int [n_pairs]
        The (image, text row) pairs whose dots are asked, sorted by image.
    text : ndarray [m, D], float64
        Text features (float64, as :func:`solvers.exact_dots.certify_vectors` gives them).

    Returns
    -------
    gram : ndarray [n, K+1, K+1]
        :math:`\\sum_d v_{c,i,d} v_{c,j,d}` (exactly symmetric).
    dots : ndarray [pair_rows(...)[-1], K+1]
        Pair ``p``'s rows (:func:`pair_rows`) hold :math:`\\sum_d v_{c,i,d}
        t_{q,d}` for the candidates ``c`` of its image, ``q = pair_query[p]``.

    Exact only where :mod:`solvers.exact_dots` certifies the rows (and the
    entry is non-zero); callers recompute the rest in the fixed order.
    """
    raw, experts, image_start, pair_image, pair_query, text = _iv(raw, experts, image_start, pair_image,
                                                                  pair_query, text)
    n, D = raw.shape
    k1 = experts.shape[1] + 1
    starts = pair_rows(image_start, pair_image)
    gram = np.empty((n, k1, k1))
    dots = np.empty((int(starts[-1]), k1))
    if n == 0:
        return gram, dots
    if D == 0:
        gram[...] = 0.0
        dots[...] = 0.0
        return gram, dots
    image_pairs = np.searchsorted(pair_image, np.arange(image_start.size), side="left").astype(np.int64)
    is16 = raw.dtype == np.float16
    empty16 = np.zeros((0, D), np.uint16), np.zeros((0, 0, D), np.uint16)
    empty32 = np.zeros((0, D), np.float32), np.zeros((0, 0, D), np.float32)
    r16, e16 = ((np.ascontiguousarray(raw).view(np.uint16), np.ascontiguousarray(experts).view(np.uint16))
                if is16 else empty16)
    r32, e32 = (np.ascontiguousarray(raw), np.ascontiguousarray(experts)) if not is16 else empty32
    if text.shape[0] == 0:
        text = np.zeros((0, D))
    _kernel()(r16, e16, r32, e32, is16, _F16_TABLE, image_start, pair_image, pair_query, starts,
              image_pairs, text, gram, dots)
    _READY.set()
    return gram, dots
