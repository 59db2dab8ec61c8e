"""The LambdaNDCG@k loss of the paper (Eq. 15), batched over samples in torch.

This is the ranking kernel shared by the surrogate oracle and by any model
trained on the same objective (the student router reuses
:func:`lambda_ndcg_loss` on its own scores). For scores :math:`S`, gains
:math:`Y` and the 0-based ranks :math:`r` of the current ranking (ties by
candidate index)

.. math::

    \\mathcal L = \\sum_{Y_i > Y_j,\\ \\min(r_i, r_j) < k}
    \\frac{|Y_i - Y_j|\\,|D(r_i) - D(r_j)|}{\\mathrm{IDCG@}k}\\,
    \\operatorname{softplus}\\!\\big(-\\gamma(S_i - S_j)\\big),
    \\qquad D(r) = \\frac{1}{\\log_2(r + 2)},

with IDCG@k that of the whole list sorted by gain. With truncation (the
default) only pairs with a member in the current top k count: the
LambdaMART convention of LightGBM and XGBoost
(``lambdarank_truncation_level`` / ``lambdarank_pair_method="topk"``; Burges
2010). The :math:`|\\Delta\\mathrm{NDCG}_{ij}|` weights are constants of
each step (no gradient flows through the ranking).

The private pieces (ranks, pair structure ``_Pairs``, fixed pair weights,
the loss and its analytic gradient in the scores) are what the solvers of
:mod:`solvers.surrogate` iterate on; all are batched over samples
``[B, C]`` and padded over candidates (``mask``).

Examples
--------
>>> import torch
>>> scores = torch.tensor([[0.3, 0.2, 0.1]], dtype=torch.float64)
>>> iou = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
>>> mask = torch.ones(1, 3, dtype=torch.bool)
>>> loss = lambda_ndcg_loss(scores, iou, mask, gamma=10.0)
>>> round(float(loss[0]), 6)
0.525701
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from solvers._validate import check_int, check_iou_torch, check_real
from solvers.dcg import discount_torch

__all__ = ["lambda_ndcg_loss"]


def _ranks_order(scores, mask):
    """0-based rank of each candidate and the ranking (stable: ties by index; padding last)."""
    s = torch.where(mask, scores, torch.full_like(scores, -math.inf))
    order = torch.sort(s, dim=1, descending=True, stable=True).indices
    ar = torch.arange(s.shape[1], device=s.device).expand_as(order)
    return torch.empty_like(order).scatter_(1, order, ar), order


def _ranks(scores, mask):
    return _ranks_order(scores, mask)[0]


def _idcg(gains, mask, k):
    """IDCG@k of the whole list sorted by gain, [B]."""
    g = torch.where(mask, gains, torch.zeros_like(gains))
    top = torch.sort(g, dim=1, descending=True).values[:, :k]
    disc = discount_torch(torch.arange(top.shape[1], device=g.device))
    return (top * disc).sum(dim=1)


def _true_ndcg(ranks, gains, mask, idcg, k):
    """NDCG@k of the ranking ``ranks`` (NaN where IDCG = 0), [B]."""
    g = torch.where(mask, gains, torch.zeros_like(gains))
    dcg = (g * discount_torch(ranks) * (ranks < k)).sum(dim=1)
    return torch.where(idcg > 0, dcg / torch.where(idcg > 0, idcg, torch.ones_like(idcg)),
                       torch.full_like(idcg, math.nan))


@dataclass(frozen=True, eq=False)
class _Pairs:
    """Constant part of the pair structure of a batch.

    Only a candidate whose gain exceeds the smallest gain of its sample can be
    the higher member of a pair, so pairs are stored as ``[B, R, C]`` with the
    R "winners" of each sample (``win``: their candidate indices, ``wmask``:
    which of the R slots are real) and ``base[b, i, j] = (Y_i - Y_j)_+``.
    """

    win: torch.Tensor
    wmask: torch.Tensor
    base: torch.Tensor
    idcg: torch.Tensor
    gains: torch.Tensor
    mask: torch.Tensor


def _pairs(gains, mask, k):
    g = torch.where(mask, gains, torch.zeros_like(gains))
    if g.shape[1] == 0:
        gmin = g.new_zeros(g.shape[0], 1)
    else:
        gmin = torch.where(mask, g, torch.full_like(g, math.inf)).amin(dim=1, keepdim=True)
    can_win = mask & (g > gmin)
    r_max = int(can_win.sum(dim=1).max()) if g.shape[0] > 0 else 0
    win = torch.sort(can_win.to(torch.int8), dim=1, descending=True, stable=True).indices[:, :r_max]
    wmask = torch.gather(can_win, 1, win)
    gw = torch.gather(g, 1, win)
    base = torch.clamp(gw[:, :, None] - g[:, None, :], min=0.0)
    base = base * (wmask[:, :, None] & mask[:, None, :])
    return _Pairs(win, wmask, base, _idcg(g, mask, k), g, mask)


def _pair_weights(pairs, ranks, k, truncate):
    """|dNDCG_ij| of the current ranking, [B, R, C] (constants: no grad)."""
    d = discount_torch(ranks)
    rw = torch.gather(ranks, 1, pairs.win)
    dw = torch.gather(d, 1, pairs.win)
    w = pairs.base * torch.abs(dw[:, :, None] - d[:, None, :])
    if truncate:
        w = w * ((rw[:, :, None] < k) | (ranks[:, None, :] < k))
    idcg = torch.where(pairs.idcg > 0, pairs.idcg, torch.ones_like(pairs.idcg))
    return w / idcg[:, None, None]


def _pair_loss(scores, weights, pairs, gamma):
    """sum_ij w_ij softplus(-gamma (S_i - S_j)) per sample (autograd-able)."""
    s = torch.where(pairs.mask, scores, torch.zeros_like(scores))
    sw = torch.gather(s, 1, pairs.win)
    x = -gamma * (sw[:, :, None] - s[:, None, :])
    return (weights * torch.nn.functional.softplus(x)).sum(dim=(1, 2))


def _pair_loss_grad(scores, weights, pairs, gamma):
    """Loss per sample and its gradient w.r.t. the scores (analytic)."""
    s = torch.where(pairs.mask, scores, torch.zeros_like(scores))
    sw = torch.gather(s, 1, pairs.win)
    x = -gamma * (sw[:, :, None] - s[:, None, :])
    loss = (weights * torch.nn.functional.softplus(x)).sum(dim=(1, 2))
    lam = gamma * weights * torch.sigmoid(x)   # d loss / d S_j of pair (i, j); minus that for S_i
    grad = lam.sum(dim=1)
    grad = grad.scatter_add(1, pairs.win, -lam.sum(dim=2))
    return loss, grad


def _lambda_ndcg_loss_iv(scores, iou, mask, gamma, k, truncate):
    if not isinstance(scores, torch.Tensor):
        raise TypeError(f"`scores` must be a torch.Tensor; found {type(scores).__name__}")
    if scores.ndim != 2:
        raise ValueError(f"`scores` must have shape [B, C]; found shape {tuple(scores.shape)}")
    if not scores.is_floating_point():
        raise TypeError(f"`scores` must be a floating tensor; found dtype {scores.dtype}")
    iou = torch.as_tensor(iou, device=scores.device)
    mask = torch.as_tensor(mask, device=scores.device)
    if iou.shape != scores.shape:
        raise ValueError(f"`iou` must have the shape of `scores` {tuple(scores.shape)}; found {tuple(iou.shape)}")
    if mask.shape != scores.shape:
        raise ValueError(f"`mask` must have the shape of `scores` {tuple(scores.shape)}; found {tuple(mask.shape)}")
    if mask.dtype != torch.bool:
        raise TypeError(f"`mask` must be a bool tensor; found dtype {mask.dtype}")
    iou = iou.to(scores.dtype)
    check_iou_torch(iou, mask)
    bad = mask & ~torch.isfinite(scores.detach())
    if bool(bad.any()):
        row = int(torch.nonzero(bad)[0, 0])
        raise ValueError(f"`scores` must be finite on valid candidates; found a non-finite score in row {row}")
    gamma = check_real(gamma, "gamma", low=0.0, strict=True)
    k = check_int(k, "k", low=1)
    return scores, iou, mask, gamma, k, bool(truncate)


def lambda_ndcg_loss(scores, iou, mask, *, gamma=1.0, k=10, truncate=True):
    """LambdaNDCG@k loss of each sample (paper Eq. 15).

    .. math::

        \\mathcal L = \\sum_{Y_i > Y_j,\\ \\min(r_i, r_j) < k}
        \\frac{|Y_i - Y_j|\\,|D(r_i) - D(r_j)|}{\\mathrm{IDCG@}k}\\,
        \\operatorname{softplus}\\!\\big(-\\gamma(S_i - S_j)\\big),
        \\qquad D(r) = \\frac{1}{\\log_2(r + 2)},

    with :math:`r` the 0-based ranks by ``scores`` (ties by candidate index)
    and IDCG@k that of the whole list sorted by IoU. Without truncation every
    pair with :math:`Y_i > Y_j` counts (the discounts are never truncated).

    Parameters
    ----------
    scores : Tensor [B, C], floating
        Candidate scores; the loss is differentiable in them.
    iou : Tensor [B, C]
        Gains :math:`Y` (IoU in [0, 1]).
    mask : Tensor [B, C] bool
        Valid (non-padding) candidates.
    gamma : float
        Pairwise score scale :math:`\\gamma` (> 0).
    k : int
        Truncation level and IDCG cut-off (10 in the paper).
    truncate : bool
        Keep only pairs with a member in the current top k.

    Returns
    -------
    Tensor [B]
        Loss per sample (0 for a sample without pairs). The
        :math:`|\\Delta\\mathrm{NDCG}|` weights are constants (no gradient
        through the ranking).
    """
    scores, iou, mask, gamma, k, truncate = _lambda_ndcg_loss_iv(scores, iou, mask, gamma, k, truncate)
    with torch.no_grad():
        pairs = _pairs(iou.to(torch.float64), mask, k)
        weights = _pair_weights(pairs, _ranks(scores.detach(), mask), k, truncate).to(scores.dtype)
    return _pair_loss(scores, weights, pairs, gamma)
