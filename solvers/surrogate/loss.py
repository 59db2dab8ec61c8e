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

import numpy as np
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


def _true_ndcg(ranks, gains, mask, idcg, k, d=None):
    """NDCG@k of the ranking ``ranks`` (NaN where IDCG = 0), [B]; ``d``: ``discount_torch(ranks)`` if known."""
    g = torch.where(mask, gains, torch.zeros_like(gains))
    dcg = (g * (discount_torch(ranks) if d is None else d) * (ranks < k)).sum(dim=1)
    return torch.where(idcg > 0, dcg / torch.where(idcg > 0, idcg, torch.ones_like(idcg)),
                       torch.full_like(idcg, math.nan))


@dataclass(frozen=True, eq=False)
class _Pairs:
    """Constant part of the pair structure of a batch, as a flat list of pairs.

    Only pairs with :math:`Y_i > Y_j` enter Eq. 15, and only a candidate whose
    gain exceeds the smallest gain of its sample can be their higher member,
    so the list holds (number of such candidates) x C pairs per sample, not
    C^2 (most candidates have IoU 0). Pair ``p`` joins the flat candidate
    indices ``hi[p] = b C + i`` and ``lo[p] = b C + j`` of sample ``row[p] = b``
    with ``base[p] = Y_i - Y_j > 0``; pairs are ordered by sample, then i,
    then j.
    """

    row: torch.Tensor
    hi: torch.Tensor
    lo: torch.Tensor
    base: torch.Tensor
    idcg: torch.Tensor
    gains: torch.Tensor
    mask: torch.Tensor
    #: The same pairs laid out by winner (for :func:`_pair_weights`' truncated path): winner
    #: ``w`` is candidate ``win_i[w]`` of sample ``win_b[w]``; ``win_ok[w, j]`` marks its pairs
    #: (row-major order over ``[n_winners, C]`` is the flat list's order), ``win_base[w, j]``
    #: is ``Y_i - Y_j`` (the flat ``base`` where ``win_ok``) and ``win_idcg[w]`` the IDCG@k
    #: of its sample (1 where 0, as the weights divide by it).
    win_b: torch.Tensor | None = None
    win_i: torch.Tensor | None = None
    win_ok: torch.Tensor | None = None
    win_base: torch.Tensor | None = None
    win_idcg: torch.Tensor | None = None


@dataclass(frozen=True, eq=False)
class _Weights:
    """The pairs with a non-zero fixed weight |dNDCG_ij| under one ranking (a subset of `_Pairs`)."""

    row: torch.Tensor
    hi: torch.Tensor
    lo: torch.Tensor
    w: torch.Tensor

    def to(self, dtype):
        return _Weights(self.row, self.hi, self.lo, self.w.to(dtype))


def _pairs(gains, mask, k):
    g = torch.where(mask, gains, torch.zeros_like(gains))
    b, c = g.shape
    if c == 0:
        gmin = g.new_zeros(b, 1)
    else:
        gmin = torch.where(mask, g, torch.full_like(g, math.inf)).amin(dim=1, keepdim=True)
    can_win = mask & (g > gmin)
    bw, iw = torch.nonzero(can_win, as_tuple=True)          # winners, by sample then index
    gw = g[bw, iw]
    ok = (gw[:, None] > g[bw]) & mask[bw]                   # [n_winners, C]
    p, j = torch.nonzero(ok, as_tuple=True)
    row = bw[p]
    hi = row * c + iw[p]
    lo = row * c + j
    base = gw[p] - g[row, j]
    idcg = _idcg(g, mask, k)
    return _Pairs(row, hi, lo, base, idcg, g, mask, win_b=bw, win_i=iw, win_ok=ok,
                  win_base=gw[:, None] - g[bw], win_idcg=torch.where(idcg > 0, idcg, torch.ones_like(idcg))[bw])


def _pair_weights(pairs, ranks, k, truncate, d=None):
    """The pairs with a non-zero |dNDCG_ij| of the ranking ``ranks`` and those weights (constants).

    ``d``: ``discount_torch(ranks)`` when the caller has it already (the same
    numbers). With truncation the weights are computed on the winner layout
    (:func:`_pair_weights_top`), giving the numbers and order of the flat
    computation below bit for bit.
    """
    r = ranks.reshape(-1)
    d = discount_torch(r) if d is None else d.reshape(-1)
    if truncate and pairs.win_ok is not None:
        return _pair_weights_top(pairs, r, d, k)
    w = pairs.base * torch.abs(d[pairs.hi] - d[pairs.lo])
    if truncate:
        w = w * ((r[pairs.hi] < k) | (r[pairs.lo] < k))
    idcg = torch.where(pairs.idcg > 0, pairs.idcg, torch.ones_like(pairs.idcg))
    w = w / idcg[pairs.row]
    keep = torch.nonzero(w > 0, as_tuple=True)[0]
    return _Weights(pairs.row[keep], pairs.hi[keep], pairs.lo[keep], w[keep])


def _pair_weights_top(pairs, r, d, k):
    """:func:`_pair_weights` with truncation, on the dense ``[n_winners, C]`` layout of the pairs.

    Winner ``w``'s pairs are a row of the layout, so the discounts of the
    pairs' lower members are a gather of whole rows and every pair's weight
    ``(Y_i - Y_j) |D(r_i) - D(r_j)| / IDCG`` is the same product and quotient
    of the same doubles as in the flat list; a truncated pair (weight 0 in
    the flat list) and a pair whose weight underflows to 0 are dropped alike,
    and ``nonzero`` of the row-major layout keeps the flat list's order.
    """
    b, c = pairs.mask.shape
    bw, iw = pairs.win_b, pairs.win_i
    dd = d.reshape(b, c)
    top = (r < k).reshape(b, c)
    wi = iw[:, None]
    d_rows, top_rows = dd.index_select(0, bw), top.index_select(0, bw)   # [n_winners, C]: each winner's sample
    w = pairs.win_base * torch.abs(torch.gather(d_rows, 1, wi) - d_rows) / pairs.win_idcg[:, None]
    keep = pairs.win_ok & (top_rows | torch.gather(top_rows, 1, wi)) & (w > 0)
    flat = _flatnonzero(keep)                           # row-major: the flat list's order
    p = torch.div(flat, max(c, 1), rounding_mode="floor")
    row = bw.index_select(0, p)
    return _Weights(row, row * c + iw.index_select(0, p), row * c + (flat - p * c),
                    w.reshape(-1).index_select(0, flat))


def _flatnonzero(mask):
    """Flat indices of the True entries of ``mask`` in row-major order, int64 (numpy's on the CPU: faster)."""
    if mask.device.type == "cpu":
        return torch.from_numpy(np.flatnonzero(mask.numpy()).astype(np.int64, copy=False))
    return torch.nonzero(mask.reshape(-1), as_tuple=True)[0]


def _pair_loss(scores, weights, pairs, gamma):
    """sum_ij w_ij softplus(-gamma (S_i - S_j)) per sample (autograd-able)."""
    s = torch.where(pairs.mask, scores, torch.zeros_like(scores)).reshape(-1)
    x = -gamma * (s.index_select(0, weights.hi) - s.index_select(0, weights.lo))
    terms = weights.w * torch.nn.functional.softplus(x)
    return scores.new_zeros(scores.shape[0]).index_add(0, weights.row, terms)


def _pair_loss_grad(scores, weights, pairs, gamma, *, with_loss=True):
    """Loss per sample and its gradient w.r.t. the scores (analytic); the loss is None unless ``with_loss``."""
    s = torch.where(pairs.mask, scores, torch.zeros_like(scores)).reshape(-1)
    x = -gamma * (s.index_select(0, weights.hi) - s.index_select(0, weights.lo))
    loss = None
    if with_loss:
        loss = scores.new_zeros(scores.shape[0]).index_add_(0, weights.row,
                                                            weights.w * torch.nn.functional.softplus(x))
    lam = gamma * weights.w * torch.sigmoid(x)   # d loss / d S_j of pair (i, j); minus that for S_i
    grad = torch.zeros_like(s).index_add_(0, weights.lo, lam).index_add_(0, weights.hi, -lam)
    return loss, grad.reshape(scores.shape)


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
