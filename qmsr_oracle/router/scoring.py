"""Scores of routing actions from the sufficient statistics (paper Eq. 7-8, 12-13).

A candidate's action mixes its unit Raw feature with its unit expert features,
:math:`F_c = (1 - \\rho_c) \\hat R_c + \\rho_c \\sum_e m_{c,e} \\hat E_{c,e}` with
mixing weights :math:`m_c` on the simplex: the one-hot of the chosen expert
for hard routing (Eq. 7; the straight-through vector of Eq. 12 in training)
or :math:`p^\\tau_c` for the soft branch (Eq. 13). With
:math:`\\lambda_c = (1 - \\rho_c, \\rho_c m_c)`, the Gram :math:`G_c` of the
candidate's K+1 unit features and their dots :math:`a_c` with the unit text
(:mod:`qmsr_oracle.stats`),

.. math::

    S_c = \\cos(F_c, \\hat T) = \\frac{a_c^\\top \\lambda_c}{\\sqrt{\\lambda_c^\\top G_c \\lambda_c}}
    \\qquad \\text{(Eq. 8)},

so no D-dimensional expert feature is needed to train or evaluate a router
(evaluation scores the hard actions in float64 with
:func:`solvers.intervals.score_of`, the function that scores the baselines).
"""

from __future__ import annotations

import torch

__all__ = ["fused_scores", "ste_onehot"]


def ste_onehot(p: torch.Tensor) -> torch.Tensor:
    """Straight-through Top-1 vector (paper Eq. 12): ``h + p - sg(p)``.

    The forward value is exactly the one-hot of ``argmax p`` (``p - p`` is 0
    in floating point); the gradient is that of ``p``.
    """
    h = torch.nn.functional.one_hot(p.argmax(dim=-1), p.shape[-1]).to(p.dtype)
    return h + (p - p.detach())


def fused_scores(G: torch.Tensor, a: torch.Tensor, rho: torch.Tensor, mix: torch.Tensor) -> torch.Tensor:
    """Eq. 8 scores of the actions ``(1 - rho, rho * mix)`` (batched, padded).

    Parameters
    ----------
    G : Tensor [..., K+1, K+1]
        Gram of the unit (Raw, expert...) features (identity at padding is safe).
    a : Tensor [..., K+1]
        Their dots with the unit text.
    rho : Tensor [...]
        Strengths in [0, 1].
    mix : Tensor [..., K]
        Expert mixing weights on the simplex.

    Returns
    -------
    Tensor [...]
        :math:`S_c`; the denominator is clamped at 1e-12 (it vanishes only
        if an expert feature equals minus the Raw one and rho = 1/2).
    """
    lam = torch.cat([(1.0 - rho)[..., None], rho[..., None] * mix], dim=-1)
    num = (a * lam).sum(dim=-1)
    quad = (lam[..., None, :] @ G @ lam[..., :, None])[..., 0, 0]
    return num / torch.sqrt(quad.clamp_min(1e-24))
