"""Training losses of the router (paper Eq. 14-16).

All terms take padded batches (``mask`` [B, C] marks valid candidates) and
the oracle's targets :math:`\\rho^*_c` and :math:`q^*_c` (Eq. 11; zeros where
:math:`\\rho^* = 0`). With the active set :math:`\\mathcal A = \\{c : \\rho^*_c > 0\\}`:

.. math::

    \\mathcal L_{distill} &= -\\frac{\\sum_{c \\in \\mathcal A} \\rho^*_c \\sum_e q^*_{c,e} \\log p_{c,e}}
                                  {\\sum_{c \\in \\mathcal A} \\rho^*_c}
    \\qquad \\mathcal L_\\rho = \\operatorname{mean}_{c\\ valid} \\operatorname{SmoothL1}(\\rho_c, \\rho^*_c)
    \\qquad (14) \\\\
    \\mathcal L_{prior} &= \\operatorname{mean}_b\\ -\\sum_e \\pi_{b,e} \\log \\operatorname{softmax}(z^{query}_b)_e,
    \\qquad \\pi_b = \\frac{\\sum_{c \\in \\mathcal A} Y_c \\rho^*_c q^*_c}{\\sum_{c \\in \\mathcal A} Y_c \\rho^*_c} \\\\
    \\mathcal L_{center} &= \\operatorname{mean}_b \\Big\\lVert \\frac{\\sum_c Y_c \\Delta z_c}{\\sum_c Y_c} \\Big\\rVert^2 \\\\
    \\mathcal L_{rank} &= \\operatorname{mean}_b \\text{LambdaNDCG@10}(S_b)
    \\quad (15,\\ :func:`solvers.surrogate.loss.lambda_ndcg_loss`) \\\\
    \\mathcal L &= \\lambda_h \\mathcal L^{hard}_{rank} + \\lambda_a \\mathcal L^{soft}_{rank}
        + \\lambda_d \\mathcal L_{distill} + \\lambda_\\rho \\mathcal L_\\rho
        + \\lambda_p \\mathcal L_{prior} + \\lambda_c \\mathcal L_{center} \\quad (16)

:math:`\\mathcal L_{distill}` sums over the active candidates of the whole
batch (Eq. 14 as written); :math:`\\mathcal L_{prior}` and
:math:`\\mathcal L_{center}` average over the samples whose weights do not
all vanish (a sample without an active relevant candidate, or without any
relevant one, has no prior target or no weighted mean). A batch where a
term has nothing to average contributes 0 for it.
"""

from __future__ import annotations

import torch

from qmsr_oracle.router._defaults import DEFAULT_RANK_LOSS, RANK_LOSSES
from solvers.surrogate.loss import lambda_ndcg_loss

__all__ = ["distill_loss", "rho_loss", "prior_loss", "center_loss", "rank_loss", "RANK_LOSSES", "DEFAULT_RANK_LOSS"]


def _zero(x):
    return x.sum() * 0.0


def distill_loss(z, q_star, rho_star, mask):
    """:math:`\\mathcal L_{distill}` of Eq. 14 from the logits ``z`` [B, C, K]."""
    active = mask & (rho_star > 0)
    w = torch.where(active, rho_star, torch.zeros_like(rho_star))
    den = w.sum()
    if float(den) <= 0:
        return _zero(z)
    logp = torch.log_softmax(z, dim=-1)
    ce = -(torch.where(active[..., None], q_star * logp, torch.zeros_like(logp))).sum(dim=-1)
    return (w * ce).sum() / den


def rho_loss(rho, rho_star, mask):
    """:math:`\\mathcal L_\\rho` of Eq. 14: SmoothL1 (beta 1) averaged over valid candidates."""
    n = mask.sum()
    if int(n) == 0:
        return _zero(rho)
    e = torch.nn.functional.smooth_l1_loss(rho, rho_star.to(rho.dtype), reduction="none", beta=1.0)
    return torch.where(mask, e, torch.zeros_like(e)).sum() / n


def prior_loss(z_query, q_star, rho_star, iou, mask):
    """:math:`\\mathcal L_{prior}`: cross-entropy of softmax(z_query) [B, K] to the relevance-weighted q*."""
    w = torch.where(mask & (rho_star > 0), iou * rho_star, torch.zeros_like(rho_star))
    tot = w.sum(dim=1)
    keep = tot > 0
    if not bool(keep.any()):
        return _zero(z_query)
    pi = (w[..., None] * q_star).sum(dim=1) / torch.where(keep, tot, torch.ones_like(tot))[:, None]
    ce = -(pi * torch.log_softmax(z_query, dim=-1)).sum(dim=-1)
    return ce[keep].mean()


def center_loss(dz, iou, mask):
    """:math:`\\mathcal L_{center}`: squared norm of the relevance-weighted mean of dz [B, C, K]."""
    w = torch.where(mask, iou, torch.zeros_like(iou))
    tot = w.sum(dim=1)
    keep = tot > 0
    if not bool(keep.any()):
        return _zero(dz)
    mean = (w[..., None] * dz).sum(dim=1) / torch.where(keep, tot, torch.ones_like(tot))[:, None]
    return mean.square().sum(dim=-1)[keep].mean()


def rank_loss(scores, iou, mask, *, gamma, form="paper", raw_scores=None):
    """:math:`\\mathcal L_{rank}` of Eq. 15, the surrogate's LambdaNDCG@10 kernel, averaged over the batch.

    ``form="raw-normalised"`` divides each sample's term by its value at
    ``raw_scores`` (the Raw scores [B, C], no gradient); a sample whose
    term at Raw is 0 (no pair) contributes 0, as in the paper's form.
    """
    per = lambda_ndcg_loss(scores, iou, mask, gamma=gamma, k=10)
    if form == "paper":
        return per.mean()
    if form != "raw-normalised":
        raise ValueError(f"`--loss` must be one of {', '.join(RANK_LOSSES)}; found `{form}`")
    if raw_scores is None:
        raise ValueError("the raw-normalised rank loss needs `raw_scores`")
    with torch.no_grad():
        at_raw = lambda_ndcg_loss(raw_scores.detach().to(scores.dtype), iou, mask, gamma=gamma, k=10)
    keep = at_raw > 0
    return torch.where(keep, per / torch.where(keep, at_raw, torch.ones_like(at_raw)), torch.zeros_like(per)).mean()
