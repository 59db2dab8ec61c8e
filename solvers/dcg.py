"""The DCG discount and the DCG of a ranked list: one definition for every solver.

The paper's ranking metric (Sec. "Implementation details", Eq. 15's
NDCG@10) discounts the candidate at 0-based position :math:`p` by

.. math::

    d_p = \\frac{1}{\\log_2(p + 2)} ,

and the DCG of a top list :math:`a` with gains :math:`g` is
:math:`\\sum_p g_{a_p} d_p`.

Examples
--------
>>> import numpy as np
>>> discounts(3).round(6).tolist()
[1.0, 0.63093, 0.5]
>>> round(dcg(np.array([0.0, 1.0, 0.5]), np.array([1, 2])), 6)
1.315465
"""

from __future__ import annotations

import numpy as np

__all__ = ["dcg", "discount", "discount_torch", "discounts"]


def discount(ranks) -> np.ndarray:
    """:math:`1 / \\log_2(r + 2)` of each 0-based rank in `ranks` (any shape), float64."""
    return 1.0 / np.log2(np.asarray(ranks, dtype=np.float64) + 2.0)


def discount_torch(ranks):
    """Torch twin of :func:`discount`: a float64 tensor of the shape of the tensor `ranks`."""
    import torch  # start-up: torch only for the torch twin

    return 1.0 / torch.log2(ranks.to(torch.float64) + 2.0)


def discounts(m: int) -> np.ndarray:
    """:math:`d_p` for the 0-based positions ``p = 0 .. m-1``, float64 [m]."""
    return discount(np.arange(m))


def dcg(gain: np.ndarray, order: np.ndarray) -> float:
    """DCG of the list ``order`` under ``gain``, summed in position order.

    The sum runs in position order with Python floats, so every solver that
    uses it gives bitwise the same value for the same list.
    """
    d = _discount_floats(order.size)
    total = 0.0
    for p in range(order.size):
        total += float(gain[order[p]]) * d[p]
    return total


_FLOATS: dict[int, tuple[float, ...]] = {}


def _discount_floats(m: int) -> tuple[float, ...]:
    """``discounts(m)`` as Python floats, computed once per ``m`` (the same doubles)."""
    out = _FLOATS.get(m)
    if out is None:
        out = _FLOATS[m] = tuple(discounts(m).tolist())
    return out

