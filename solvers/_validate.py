"""Input validation shared by the kernels of :mod:`solvers`.

Each public entry point has its own ``_<fn>_iv`` helper (scipy's
``_milp_iv``), built from these pieces. Messages name the argument in
backticks, say what was required and what was found, and give the row
where there is one; user input raises `ValueError` or `TypeError`, never
``assert``.
"""

from __future__ import annotations

from numbers import Integral

import numpy as np

__all__ = ["as_vector", "check_int", "score_box"]


def as_vector(x, name: str, n: int | None = None) -> np.ndarray:
    """`x` as a finite 1-D float64 array (of length `n`, the length of `lo`, when given)."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be a 1-D array of real numbers; found {type(x).__name__}") from None
    if arr.ndim != 1:
        raise ValueError(f"`{name}` must be 1-D; found shape {arr.shape}")
    if n is not None and arr.size != n:
        raise ValueError(f"`{name}` must have the length of `lo` ({n}); found {arr.size}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"`{name}` must be finite; found {arr[bad[0]]} at row {bad[0]}")
    return arr


def check_int(x, name: str, *, low: int) -> int:
    """`x` as a Python int, at least `low` (``bool`` is refused)."""
    if isinstance(x, bool) or not isinstance(x, Integral):
        raise TypeError(f"`{name}` must be an integer; found {type(x).__name__}")
    if x < low:
        raise ValueError(f"`{name}` must be >= {low}; found {x}")
    return int(x)


def score_box(lo, hi, gain=None):
    """``(lo, hi)`` or ``(lo, hi, gain)`` as float64 vectors: finite, ``lo <= hi``, ``gain >= 0``."""
    lo = as_vector(lo, "lo")
    hi = as_vector(hi, "hi", lo.size)
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        r = bad[0]
        raise ValueError(f"`lo` must be <= `hi`; found lo={lo[r]} > hi={hi[r]} at row {r}")
    if gain is None:
        return lo, hi
    gain = as_vector(gain, "gain", lo.size)
    bad = np.flatnonzero(gain < 0)
    if bad.size:
        raise ValueError(f"`gain` must be >= 0; found {gain[bad[0]]} at row {bad[0]}")
    return lo, hi, gain

