"""Input validation shared by the kernels of :mod:`solvers` (and the domain's helpers).

Each public entry point has its own ``_<fn>_iv`` helper (scipy's
``_milp_iv``), built from these pieces. Messages have one shape,
``` `name` must <requirement>; found <what was given> ```, and give the row
where there is one; user input raises `ValueError` (a bad value) or
`TypeError` (a bad type), never ``assert``.

Examples
--------
>>> check_int(3, "k", low=1)
3
>>> check_int(0, "k", low=1)
Traceback (most recent call last):
    ...
ValueError: `k` must be >= 1; found 0
>>> check_real(-1, "tol", low=0.0)
Traceback (most recent call last):
    ...
ValueError: `tol` must be finite and >= 0; found -1.0
"""

from __future__ import annotations

import math
from numbers import Integral

import numpy as np

__all__ = ["as_float64_tensor", "as_vector", "check_int", "check_iou_torch", "check_real", "score_box"]


def check_int(x, name: str, *, low: int) -> int:
    """`x` as a Python int, at least `low` (``bool`` is refused)."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, Integral):
        raise TypeError(f"`{name}` must be an integer; found {type(x).__name__}")
    if x < low:
        raise ValueError(f"`{name}` must be >= {low}; found {x}")
    return int(x)


def check_real(x, name: str, *, low: float, strict: bool = False) -> float:
    """`x` as a finite Python float, ``>= low`` (``> low`` when `strict`); ``bool`` is refused."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise TypeError(f"`{name}` must be a real number; found {type(x).__name__}")
    x = float(x)
    if not (math.isfinite(x) and (x > low if strict else x >= low)):
        raise ValueError(f"`{name}` must be finite and {'>' if strict else '>='} {low:g}; found {x!r}")
    return x


def as_vector(x, name: str, n: int | None = None, *, like: str = "lo") -> np.ndarray:
    """`x` as a finite 1-D float64 array (of length `n`, the length of `like`, when given)."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be a 1-D array of real numbers; found {type(x).__name__}") from None
    if arr.ndim != 1:
        raise ValueError(f"`{name}` must be 1-D; found shape {arr.shape}")
    if n is not None and arr.size != n:
        raise ValueError(f"`{name}` must have the length of `{like}` ({n}); found {arr.size}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"`{name}` must be finite; found {arr[bad[0]]} at row {bad[0]}")
    return arr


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


def as_float64_tensor(x, name: str, device):
    """`x` (a tensor or ndarray of real numbers) as a float64 torch tensor on `device`."""
    import torch  # start-up: torch only where a tensor is checked

    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"`{name}` must be a torch.Tensor or ndarray; found {type(x).__name__}")
    if not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
        raise TypeError(f"`{name}` must be a real tensor; found dtype {x.dtype}")
    return x.to(device=device, dtype=torch.float64)


def check_iou_torch(iou, mask) -> None:
    """Every valid (``mask``) entry of the tensor `iou` lies in [0, 1] (NaN does not)."""
    import torch  # start-up: torch only where a tensor is checked

    bad = mask & ~((iou >= 0) & (iou <= 1))
    if bool(bad.any()):
        row = int(torch.nonzero(bad)[0, 0])
        raise ValueError(f"`iou` must lie in [0, 1] on valid candidates; found {float(iou[bad][0])!r} in row {row}")
