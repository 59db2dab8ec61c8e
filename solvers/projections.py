"""Euclidean projections onto the routing action sets.

The capped simplex is the set of routing weights of the unrestricted space,

.. math::

    \\Delta_{\\le} = \\{ w \\in \\mathbb{R}^K : w \\ge 0,\\ \\textstyle\\sum_e w_e \\le 1 \\},

(paper Eq. 9: :math:`W_{c,e} \\ge 0`, :math:`\\sum_e W_{c,e} \\le 1`), and the
unit interval is the set of single-expert strengths :math:`\\rho \\in [0, 1]`.

The projection onto :math:`\\Delta_{\\le}` is exact and sort based: clip at 0;
if the clipped row sums to at most 1 it is the projection, otherwise the
projection is the one onto the probability simplex, computed with the
O(K log K) sort-and-threshold rule of Held, Wolfe and Crowder (1974) /
Duchi et al. (2008), "Efficient projections onto the l1-ball".

Examples
--------
>>> import numpy as np
>>> project_capped_simplex(np.array([[0.2, 0.3], [2.0, 0.0], [-1.0, 0.5]]))
array([[0.2, 0.3],
       [1. , 0. ],
       [0. , 0.5]])
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "project_capped_simplex",
    "project_capped_simplex_torch",
    "simplex_threshold_torch",
    "project_unit_interval",
    "project_unit_interval_torch",
]


def _simplex_threshold(x: np.ndarray) -> np.ndarray:
    """Threshold ``theta`` (one per row) with ``sum(max(x - theta, 0)) = 1``."""
    k = x.shape[-1]
    u = -np.sort(-x, axis=-1)
    css = np.cumsum(u, axis=-1) - 1.0
    j = np.arange(1, k + 1, dtype=x.dtype)
    cond = u - css / j > 0
    # the last index where the condition holds (it always holds at j = 1)
    r = k - 1 - np.argmax(cond[..., ::-1], axis=-1)
    return np.take_along_axis(css, r[..., None], axis=-1)[..., 0] / (r + 1)


def project_capped_simplex(x: np.ndarray) -> np.ndarray:
    """Project each row of ``x`` (last axis) onto the capped simplex.

    Parameters
    ----------
    x : ndarray, shape (..., K)
        Points to project; any finite values.

    Returns
    -------
    ndarray, shape (..., K), float64
        ``argmin_w ||w - x||_2`` over ``{w >= 0, sum w <= 1}``, row by row.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 0:
        raise ValueError("`x` must have at least one axis (the K experts); found a scalar")
    if x.shape[-1] == 0:
        return x.copy()
    if not np.all(np.isfinite(x)):
        raise ValueError("`x` must be finite")
    clipped = np.maximum(x, 0.0)
    over = clipped.sum(axis=-1) > 1.0
    out = clipped
    if np.any(over):
        rows = x[over]
        theta = _simplex_threshold(rows)
        out = clipped.copy()
        out[over] = np.maximum(rows - theta[..., None], 0.0)
    return out


def project_unit_interval(x: np.ndarray) -> np.ndarray:
    """Project onto ``[0, 1]`` elementwise (the single-expert strength set)."""
    return np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)


def project_capped_simplex_torch(x):
    """Torch version of :func:`project_capped_simplex` (last axis).

    Differentiable almost everywhere: autograd follows the piecewise-linear
    map, including the dependence of the threshold on ``x``, so the gradient
    is the Jacobian of the exact projection. Works on any device and dtype.
    """
    import torch  # start-up: torch only for the torch twins

    k = x.shape[-1]
    if k == 0:
        return x
    clipped = torch.clamp(x, min=0.0)
    over = clipped.sum(dim=-1, keepdim=True) > 1.0
    u, _ = torch.sort(x, dim=-1, descending=True)
    on_simplex = torch.clamp(x - simplex_threshold_torch(u), min=0.0)
    return torch.where(over, on_simplex, clipped)


def simplex_threshold_torch(u):
    """Threshold theta [..., 1] of the projection onto the probability simplex, from rows ``u`` sorted descending.

    The projection of a row x is ``max(x - theta, 0)`` (Duchi et al. 2008):
    theta = (sum of the r+1 largest - 1) / (r+1) for the last r with
    ``u_r - (sum_{i<=r} u_i - 1) / (r+1) > 0``.
    """
    import torch  # start-up: torch only for the torch twins

    k = u.shape[-1]
    css = torch.cumsum(u, dim=-1) - 1.0
    j = torch.arange(1, k + 1, dtype=u.dtype, device=u.device)
    cond = (u - css / j) > 0
    r = k - 1 - torch.argmax(cond.flip(-1).to(torch.int8), dim=-1, keepdim=True)
    return torch.gather(css, -1, r) / (r + 1).to(u.dtype)


def project_unit_interval_torch(x):
    """Torch version of :func:`project_unit_interval` (differentiable clamp)."""
    import torch  # start-up: torch only for the torch twins

    return torch.clamp(x, 0.0, 1.0)
