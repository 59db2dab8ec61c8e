"""Softplus of some rows of an array with the numbers the whole array would get, bit for bit.

Torch's CPU element-wise kernels run the vector body (SLEEF) over blocks of
``BLOCK`` elements of a contiguous array and the scalar function (libm) over
the remainder at its end, and the two differ in the last bit for some inputs
(about 5% of softplus values). So ``softplus(x)[rows]`` is not always
``softplus(x[rows])``: a value's bits depend on whether its position in the
whole array falls in the vector body or the remainder. :func:`softplus_rows`
reproduces the whole array's numbers on a subset of its rows: the entries
whose position lies in the body go through the vector path (an array padded
to a multiple of ``BLOCK``), the at most ``BLOCK - 1`` in the remainder
through the scalar path (an array shorter than ``BLOCK``).

That model of the kernel is checked once per process (:func:`rows_supported`)
on probes where the two paths differ; where it does not hold (another
build, more than one thread, not the CPU), callers compute the whole array
instead, so the numbers never depend on it.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

__all__ = ["rows_supported", "softplus_rows"]


def _sp(x):
    return torch.nn.functional.softplus(x)


@functools.lru_cache(maxsize=1)
def _block() -> int | None:
    """The vector block of softplus on float64 (elements), or None if the model above cannot be confirmed."""
    rng = np.random.default_rng(12345)
    probe = None
    for v in rng.normal(0.0, 10.0, size=4096):
        one = _sp(torch.tensor([v], dtype=torch.float64))[0]
        many = _sp(torch.full((256,), v, dtype=torch.float64))[0]
        if one.item() != many.item():
            probe, vec = v, many.item()
            break
    if probe is None:   # no value tells the paths apart: the model cannot be checked
        return None
    block = next((n for n in range(1, 257) if _sp(torch.full((n,), probe, dtype=torch.float64))[0].item() == vec),
                 None)
    if block is None:
        return None
    # the model on random arrays of awkward lengths: every subset of rows must give the whole array's bits
    for n_rows, k in ((1001, 9), (37, 3), (513, 1), (6, 5)):
        x = torch.from_numpy(rng.normal(0.0, 15.0, size=(n_rows, k)))
        full = _sp(x)
        for frac in (0.1, 0.5, 1.0):
            rows = torch.from_numpy(np.flatnonzero(rng.random(n_rows) < frac))
            got = _softplus_rows(x.index_select(0, rows), rows, n_rows, block)
            if got.numpy().tobytes() != full.index_select(0, rows).numpy().tobytes():
                return None
    return block


def rows_supported(x: torch.Tensor) -> bool:
    """Whether :func:`softplus_rows` reproduces the whole array's numbers for arrays like ``x`` here."""
    return (x.device.type == "cpu" and x.dtype == torch.float64 and torch.get_num_threads() == 1
            and _block() is not None)


def softplus_rows(x_rows: torch.Tensor, rows: torch.Tensor, n_rows: int) -> torch.Tensor:
    """``softplus(x)[rows]`` of a contiguous ``x`` [n_rows, K], from ``x_rows = x[rows]`` alone.

    Only where :func:`rows_supported` holds.
    """
    return _softplus_rows(x_rows, rows, n_rows, _block())


def _softplus_rows(x_rows, rows, n_rows, block):
    m, k = x_rows.shape
    flat = x_rows.reshape(-1)
    n = n_rows * k
    start = n - n % block                                  # the whole array's scalar remainder
    padded = flat.new_zeros(-(-flat.numel() // block) * block)
    padded[: flat.numel()] = flat
    out = _sp(padded)[: flat.numel()]                     # every entry through the vector body
    if k == 0 or start == n:
        return out.reshape(m, k)
    late = torch.nonzero(rows >= start // k, as_tuple=True)[0]   # the rows that can reach the remainder
    if late.numel():
        pos = (rows.index_select(0, late)[:, None] * k + torch.arange(k)).reshape(-1)
        idx = (late[:, None] * k + torch.arange(k)).reshape(-1)[pos >= start]
        if idx.numel():                                    # fewer than `block`: the scalar path
            out.index_copy_(0, idx, _sp(flat.index_select(0, idx)))
    return out.reshape(m, k)
