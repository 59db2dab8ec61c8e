"""The rules of the v1 cache format (``docs/formats/cache.md``) as pure checks.

Constants of the format and one ``_first_bad_*`` function per rule: each
takes in-memory arrays and returns ``(row, reason)`` of the first violation,
or None. The reader turns a violation into a `CacheError` (dataset and row),
the writers into a `ValueError` naming the argument and row.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FORMAT", "VERSION", "SPLITS"]

FORMAT = "qmsr-cache"
VERSION = 1
SPLITS = ("train", "val", "test")

_FEATURE_DTYPES = (np.dtype(np.float16), np.dtype(np.float32))


def _first_bad_vector(x):
    """``(index, reason)`` of the first non-finite or all-zero vector along the last axis, or None.

    float32 and wider: one pass of max and one of min; NaN propagates through
    both, +-inf shows in one of them, and a vector is zero iff both are zero.
    float16 (whose reductions numpy emulates slowly): the largest magnitude bit
    pattern ``bits & 0x7FFF`` is 0 iff the vector is zero and at least 0x7C00
    (all-ones exponent) iff some entry is inf or NaN; the masked bits are
    formed a block of vectors at a time in one small buffer (no array as large
    as ``x``: a read of a slab validates it at about twice the speed).
    """
    if x.dtype == np.float16:
        top = _float16_top(x)
        bad = (top == 0) | (top >= 0x7C00)
    else:
        hi, lo = x.max(axis=-1), x.min(axis=-1)
        bad = ~(np.isfinite(hi) & np.isfinite(lo) & ((hi != 0) | (lo != 0)))
    if not bad.any():
        return None
    index = np.unravel_index(int(np.argmax(bad)), bad.shape)
    return index, ("non-finite value" if not np.isfinite(x[index]).all() else "zero vector")


#: Values per block of :func:`_float16_top` (256 KiB of uint16: the buffer stays in the CPU's caches).
_TOP_BLOCK = 1 << 17


def _float16_top(x):
    """``(x.view(uint16) & 0x7FFF).max(axis=-1)``, one block of vectors at a time."""
    D = x.shape[-1]
    if x.size == 0 or D == 0:
        return (x.view(np.uint16) & np.uint16(0x7FFF)).max(axis=-1)
    flat = np.ascontiguousarray(x).view(np.uint16).reshape(-1, D)
    step = max(1, _TOP_BLOCK // D)
    buf = np.empty((min(step, flat.shape[0]), D), dtype=np.uint16)
    top = np.empty(flat.shape[0], dtype=np.uint16)
    for r in range(0, flat.shape[0], step):
        b = buf[:min(step, flat.shape[0] - r)]
        np.bitwise_and(flat[r:r + b.shape[0]], np.uint16(0x7FFF), out=b)
        np.max(b, axis=-1, out=top[r:r + b.shape[0]])
    return top.reshape(x.shape[:-1])


def _first_bad_iou(iou):
    """``(row, reason)`` of the first IoU that is NaN or outside [0, 1], or None."""
    bad = ~((iou >= 0) & (iou <= 1))
    if not bad.any():
        return None
    row = int(np.argmax(bad))
    v = float(iou[row])
    return row, (f"non-finite IoU {v}" if not np.isfinite(v) else f"IoU {v:.6g} is outside [0, 1]")


def _first_bad_offset(offsets, total, total_name):
    """``(row, reason)`` where `offsets` fail to tile ``range(total)``, or None."""
    if offsets[0] != 0:
        return 0, f"first offset is {offsets[0]}, expected 0"
    down = np.flatnonzero(offsets[1:] < offsets[:-1])
    if down.size:
        r = int(down[0]) + 1
        return r, f"offsets decrease ({offsets[r]} after {offsets[r - 1]})"
    if offsets[-1] != total:
        return len(offsets) - 1, f"last offset is {offsets[-1]}, expected {total} ({total_name})"
    return None


def _first_out_of_range(index, n, what):
    bad = (index < 0) | (index >= n)
    if not bad.any():
        return None
    row = int(np.argmax(bad))
    return row, f"{what} index {index[row]} is out of range [0, {n})"


def _first_bad_length(lengths, counts, image):
    """``(sample, reason)`` of the first sample whose IoU count differs from its image's."""
    bad = np.flatnonzero(lengths != counts[image])
    if not bad.size:
        return None
    s = int(bad[0])
    return s, (f"sample {s} has {lengths[s]} IoU values but its image {image[s]} has "
               f"{counts[image[s]]} candidates")


def _first_bad_split(split):
    bad = ~np.isin(split, SPLITS)
    if not bad.any():
        return None
    row = int(np.argmax(bad))
    return row, f"split {str(split[row])!r} is not one of 'train', 'val', 'test'"


