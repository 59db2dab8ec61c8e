"""LambdaNDCG@10 surrogate oracle: the paper's method (Eq. 9-11 and 15).

For one image-query sample with candidates :math:`c`, IoU gains :math:`Y_c`
and routing weights :math:`W_c`, the fused score of a candidate is (paper
Eq. 9-10, all features unit length)

.. math::

    \\lambda_c = \\big(1 - \\textstyle\\sum_e W_{c,e},\\ W_{c,1}, \\dots, W_{c,K}\\big),
    \\qquad
    S_c = \\frac{a_c^\\top \\lambda_c}{\\sqrt{\\lambda_c^\\top G_c \\lambda_c}},

with :math:`G_c` the Gram matrix of the candidate's K+1 unit features (index
0 Raw) and :math:`a_c` their dot products with the unit text feature. The
weights of all candidates of a sample are optimised jointly by the
LambdaNDCG@10 loss (paper Eq. 15)

.. math::

    \\mathcal L = \\sum_{Y_i > Y_j} |\\Delta\\mathrm{NDCG}_{ij}|\\,
    \\operatorname{softplus}\\!\\big(-\\gamma (S_i - S_j)\\big),
    \\qquad
    |\\Delta\\mathrm{NDCG}_{ij}| = \\frac{|Y_i - Y_j|\\,
    \\big|\\frac{1}{\\log_2(r_i + 2)} - \\frac{1}{\\log_2(r_j + 2)}\\big|}
    {\\mathrm{IDCG@10}},

where :math:`r` are the 0-based ranks of the current ranking (by :math:`S`,
ties broken by candidate index) and IDCG@10 is that of the whole list sorted by
IoU. With truncation (the default) only pairs with at least one member in the
current top 10 count: the LambdaMART convention of LightGBM and XGBoost
(``lambdarank_truncation_level`` / ``lambdarank_pair_method="topk"``;
Burges, "From RankNet to LambdaRank to LambdaMART", 2010). The weights
:math:`|\\Delta\\mathrm{NDCG}_{ij}|` are constants of each step (no gradient
flows through the ranking).

Two action spaces are solved, both from Raw (:math:`W = 0`) and moved only
by the loss's gradients; the best iterate by true NDCG@10 is kept per
sample, so the result is never worse than Raw:

* ``unrestricted`` (paper Eq. 9): Adam steps on :math:`W` (one second
  moment per candidate, so mass moves between experts along the gradient)
  followed by the exact Euclidean projection onto the capped simplex
  (:func:`solvers.projections.project_capped_simplex_torch`);
* ``single`` (the paper's single-expert teacher, Eq. 7): each candidate keeps
  a strength :math:`\\rho_{c,e} \\in [0, 1]` for every expert and a chosen
  expert :math:`e_c`; projected Adam steps on the strengths alternate with
  block updates of the choices (every candidate re-chooses the expert whose
  score gives the lowest loss with the others fixed, a descent step on the
  loss with the step's :math:`|\\Delta\\mathrm{NDCG}|` held fixed).

References
----------
.. [1] C. J. C. Burges, "From RankNet to LambdaRank to LambdaMART: An
   Overview", Microsoft Research MSR-TR-2010-82, 2010.
.. [2] X. Wang, C. Li, N. Golbandi, M. Bendersky, M. Najork, "The LambdaLoss
   Framework for Ranking Metric Optimization", CIKM 2018 (allRank's
   ``lambdaLoss``; the untruncated loss equals its ``lambdaRank_scheme``).
.. [3] D. P. Kingma and J. Ba, "Adam: A Method for Stochastic
   Optimization", ICLR 2015.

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
from dataclasses import dataclass, field

import numpy as np
import torch

from solvers.projections import project_capped_simplex_torch

__all__ = ["SPACES", "SurrogateResult", "lambda_ndcg_loss", "solve_surrogate"]

_BETA1, _BETA2, _ADAM_EPS = 0.9, 0.9, 1e-12


# --------------------------------------------------------------------------
# ranking pieces (all batched over samples, padded over candidates)
# --------------------------------------------------------------------------


def _ranks_order(scores, mask):
    """0-based rank of each candidate and the ranking (stable: ties by index; padding last)."""
    s = torch.where(mask, scores, torch.full_like(scores, -math.inf))
    order = torch.sort(s, dim=1, descending=True, stable=True).indices
    ar = torch.arange(s.shape[1], device=s.device).expand_as(order)
    return torch.empty_like(order).scatter_(1, order, ar), order


def _ranks(scores, mask):
    return _ranks_order(scores, mask)[0]


def _discount(ranks):
    return 1.0 / torch.log2(ranks.to(torch.float64) + 2.0)


def _idcg(gains, mask, k):
    """IDCG@k of the whole list sorted by gain, [B]."""
    g = torch.where(mask, gains, torch.zeros_like(gains))
    top = torch.sort(g, dim=1, descending=True).values[:, :k]
    disc = _discount(torch.arange(top.shape[1], device=g.device))
    return (top * disc).sum(dim=1)


def _true_ndcg(ranks, gains, mask, idcg, k):
    """NDCG@k of the ranking ``ranks`` (NaN where IDCG = 0), [B]."""
    g = torch.where(mask, gains, torch.zeros_like(gains))
    dcg = (g * _discount(ranks) * (ranks < k)).sum(dim=1)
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
    d = _discount(ranks)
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


# --------------------------------------------------------------------------
# public loss
# --------------------------------------------------------------------------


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
    _check_iou(iou, mask)
    bad = mask & ~torch.isfinite(scores.detach())
    if bool(bad.any()):
        row = int(torch.nonzero(bad)[0, 0])
        raise ValueError(f"`scores` must be finite on valid candidates; found a non-finite score in row {row}")
    gamma = _check_positive(gamma, "gamma")
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
        raise ValueError(f"`k` must be a positive integer; found {k!r}")
    return scores, iou, mask, gamma, int(k), bool(truncate)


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


# --------------------------------------------------------------------------
# scores from statistics
# --------------------------------------------------------------------------


def _lam(W):
    return torch.cat([1.0 - W.sum(dim=-1, keepdim=True), W], dim=-1)


def _scores_and_jac(G, a, W):
    """Scores [B, C] and dS/dW [B, C, K] (analytic)."""
    lam = _lam(W)
    q = torch.einsum("bcij,bcj->bci", G, lam)
    num = (a * lam).sum(dim=-1)
    den2 = torch.clamp((lam * q).sum(dim=-1), min=1e-300)
    den = torch.sqrt(den2)
    s = num / den
    dlam = a / den[..., None] - (s / den2)[..., None] * q
    return s, dlam[..., 1:] - dlam[..., :1]


def _scores(G, a, W):
    lam = _lam(W)
    num = (a * lam).sum(dim=-1)
    den2 = torch.einsum("bci,bcij,bcj->bc", lam, G, lam)
    return num / torch.sqrt(torch.clamp(den2, min=1e-300))


def _single_parts(G, a):
    """Per (candidate, expert) statistics of the Raw-expert segment."""
    a0 = a[..., :1]
    ae = a[..., 1:]
    g00 = G[..., 0, :1]
    g0e = G[..., 0, 1:]
    gee = torch.diagonal(G, dim1=-2, dim2=-1)[..., 1:]
    return a0, ae, g00, g0e, gee


def _single_scores(parts, rho, *, jac=False):
    """Scores of every (candidate, expert) alternative at strengths ``rho``."""
    a0, ae, g00, g0e, gee = parts
    u = 1.0 - rho
    num = u * a0 + rho * ae
    den2 = torch.clamp(u * u * g00 + 2.0 * rho * u * g0e + rho * rho * gee, min=1e-300)
    den = torch.sqrt(den2)
    s = num / den
    if not jac:
        return s
    dden2 = -2.0 * u * g00 + 2.0 * (u - rho) * g0e + 2.0 * rho * gee
    return s, (ae - a0) / den - 0.5 * s * dden2 / den2


class _AltPairs:
    """Pairs with a non-zero fixed weight, laid out for evaluating alternatives.

    With truncation a pair has a non-zero weight only if one member is in the
    current top k (the set ``T``), so the pairs of candidate c are those with
    the members of T (part A, ``[B, C, k]``) and, for c in T, those with the
    candidates outside T (part B, ``[B, k, C]``). Without truncation T is the
    whole list and part B is empty. A pair's term is
    ``w * softplus(sign(Y_c - Y_j) * gamma * (S_j - s_c))``.
    """

    def __init__(self, ranks, order, pairs, k, truncate, gamma):
        g, m = pairs.gains, pairs.mask
        c = g.shape[1]
        d = _discount(ranks)
        idcg = torch.where(pairs.idcg > 0, pairs.idcg, torch.ones_like(pairs.idcg))[:, None, None]
        kt = min(k, c) if truncate else c
        self.T = order[:, :kt]
        gT, dT, mT = (torch.gather(x, 1, self.T) for x in (g, d, m))
        diff = g[:, :, None] - gT[:, None, :]
        self.wA = diff.abs() * (d[:, :, None] - dT[:, None, :]).abs() * (m[:, :, None] & mT[:, None, :]) / idcg
        self.sA = torch.sign(diff) * gamma
        self.part_b = truncate and kt < c
        if self.part_b:
            diff = gT[:, :, None] - g[:, None, :]
            keep = mT[:, :, None] & (m & (ranks >= k))[:, None, :]
            self.wB = diff.abs() * (dT[:, :, None] - d[:, None, :]).abs() * keep / idcg
            self.sB = torch.sign(diff) * gamma

    def losses(self, s_alt, scores):
        """``[B, C, K]``: the terms of c's pairs if its score were ``s_alt[b, c, e]``, others fixed."""
        sp = torch.nn.functional.softplus
        ST = torch.gather(scores, 1, self.T)
        x = (self.sA * ST[:, None, :])[:, :, None, :] - self.sA[:, :, None, :] * s_alt[..., None]   # [B, C, K, k]
        out = (sp(x) * self.wA[:, :, None, :]).sum(dim=-1)
        if self.part_b:
            kk = s_alt.shape[-1]
            idx = self.T[:, :, None].expand(-1, -1, kk)
            sT = torch.gather(s_alt, 1, idx)                                                        # [B, k, K]
            x = (self.sB * scores[:, None, :])[:, :, None, :] - self.sB[:, :, None, :] * sT[..., None]  # [B, k, K, C]
            out = out.scatter_add(1, idx, (sp(x) * self.wB[:, :, None, :]).sum(dim=-1))
        return out


# --------------------------------------------------------------------------
# solver
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SurrogateResult:
    """Result of :func:`solve_surrogate`.

    Attributes
    ----------
    status : str
        ``"converged"`` when every batch and restart met ``tol`` before
        ``max_iter``, else ``"max_iter"``.
    value : ndarray float64 [B]
        Best true NDCG@10 over the iterates (and restarts) of each sample;
        NaN for unscored samples (IDCG@10 = 0).
    solution : ndarray float64 [B, C, K]
        Weights W of the best iterate (0 on padding and on unscored samples);
        in the capped simplex, with at most one non-zero per row for
        ``single``.
    scores : ndarray float64 [B, C]
        Scores of ``solution`` (NaN on padding).
    n_iter : int
        Largest number of gradient steps taken by a batch in a restart.
    history : dict
        ``"loss"`` and ``"ndcg"``: float64 [restarts + 1, n_iter + 1], the mean
        over scored samples of the loss (at that step's gamma) and of the true
        NDCG@10 of each iterate (a batch that stopped early keeps its last
        values); ``"gamma"``: [n_iter + 1] the schedule.
    """

    status: str
    value: np.ndarray
    solution: np.ndarray
    scores: np.ndarray
    n_iter: int
    history: dict = field(default_factory=dict)


def _check_positive(x, name):
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise TypeError(f"`{name}` must be a real number; found {type(x).__name__}")
    x = float(x)
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"`{name}` must be finite and > 0; found {x!r}")
    return x


def _check_iou(iou, mask):
    bad = mask & ~((iou >= 0) & (iou <= 1))
    if bool(bad.any()):
        row = int(torch.nonzero(bad)[0, 0])
        raise ValueError(f"`iou` must lie in [0, 1] on valid candidates; found {float(iou[bad][0])!r} in row {row}")


def _as_float64(x, name, device):
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"`{name}` must be a torch.Tensor or ndarray; found {type(x).__name__}")
    if not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
        raise TypeError(f"`{name}` must be a real tensor; found dtype {x.dtype}")
    return x.to(device=device, dtype=torch.float64)


def _solve_surrogate_iv(G, a, iou, mask, space, allowed, gamma, gamma_final, max_iter, lr, restarts, tol,
                        rng, device, batch_size, switch_every, max_rounds):
    if space not in SPACES:
        raise ValueError(f"`space` must be one of {sorted(SPACES)}; found {space!r}")
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"`device` must name a torch device; found {device!r}") from err
    G = _as_float64(G, "G", device)
    a = _as_float64(a, "a", device)
    iou = _as_float64(iou, "iou", device)
    if isinstance(mask, np.ndarray):
        mask = torch.from_numpy(mask)
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise TypeError(f"`mask` must be a bool tensor; found {getattr(mask, 'dtype', type(mask).__name__)}")
    mask = mask.to(device)
    if a.ndim != 3 or a.shape[-1] < 1:
        raise ValueError(f"`a` must have shape [B, C, K+1]; found {tuple(a.shape)}")
    b, c, k1 = a.shape
    if tuple(G.shape) != (b, c, k1, k1):
        raise ValueError(f"`G` must have shape {(b, c, k1, k1)} (from `a`); found {tuple(G.shape)}")
    if tuple(iou.shape) != (b, c):
        raise ValueError(f"`iou` must have shape {(b, c)}; found {tuple(iou.shape)}")
    if tuple(mask.shape) != (b, c):
        raise ValueError(f"`mask` must have shape {(b, c)}; found {tuple(mask.shape)}")
    _check_iou(iou, mask)
    for name, x in (("G", G), ("a", a)):
        bad = mask & ~torch.isfinite(x).flatten(2).all(dim=-1)
        if bool(bad.any()):
            row = int(torch.nonzero(bad)[0, 0])
            raise ValueError(f"`{name}` must be finite on valid candidates; found a non-finite entry in row {row}")
    if allowed is None:
        allowed = torch.ones(k1, dtype=torch.bool)
    else:
        allowed = torch.as_tensor(np.asarray(allowed) if not isinstance(allowed, torch.Tensor) else allowed)
        if allowed.dtype != torch.bool or tuple(allowed.shape) != (k1,):
            raise ValueError(f"`allowed` must be a bool vector of length K+1 = {k1}; "
                             f"found dtype {allowed.dtype}, shape {tuple(allowed.shape)}")
        if not bool(allowed[0]):
            raise ValueError("`allowed[0]` (Raw) must be True; found False")
    allowed = allowed.to(device)
    gamma = _check_positive(gamma, "gamma")
    gamma_final = None if gamma_final is None else _check_positive(gamma_final, "gamma_final")
    lr = _check_positive(lr, "lr")
    for name, v, lo in (("max_iter", max_iter, 0), ("restarts", restarts, 0), ("batch_size", batch_size, 1),
                        ("switch_every", switch_every, 1), ("max_rounds", max_rounds, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"`{name}` must be an integer >= {lo}; found {v!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.integer, np.floating)) or not tol >= 0:
        raise ValueError(f"`tol` must be a number >= 0; found {tol!r}")
    iou = torch.where(mask, iou, torch.zeros_like(iou))
    rng = np.random.default_rng(rng)
    return (G, a, iou, mask, allowed, gamma, gamma_final, int(max_iter), lr, int(restarts), float(tol), rng,
            device, int(batch_size), int(switch_every), int(max_rounds))


def _clean_padding(G, a, mask):
    """Padding gets a harmless Gram (Raw alone) and zero text dots, so that no NaN appears."""
    k1 = a.shape[-1]
    eye = torch.zeros(k1, k1, dtype=G.dtype, device=G.device)
    eye[0, 0] = 1.0
    return torch.where(mask[..., None, None], G, eye), torch.where(mask[..., None], a, torch.zeros_like(a))


def _gamma_schedule(gamma, gamma_final, max_iter):
    if gamma_final is None or max_iter == 0:
        return np.full(max_iter + 1, gamma)
    t = np.arange(max_iter + 1) / max_iter
    return gamma * (gamma_final / gamma) ** t


class _Adam:
    """Adam (Kingma and Ba, 2015) with one state per coordinate or per block.

    With ``block=True`` the second moment is shared by the last axis (one per
    candidate): the step keeps the direction of the candidate's gradient
    within its weight vector, so mass moves between experts along the
    simplex instead of every coordinate moving at the same normalised speed.
    """

    def __init__(self, like, *, block=False):
        self.block = block
        self.m = torch.zeros_like(like)
        self.v = torch.zeros_like(like[..., :1] if block else like)
        self.t = 0

    def step(self, grad, lr):
        self.t += 1
        self.m.mul_(_BETA1).add_(grad, alpha=1 - _BETA1)
        sq = (grad * grad).mean(dim=-1, keepdim=True) if self.block else grad * grad
        self.v.mul_(_BETA2).add_(sq, alpha=1 - _BETA2)
        mhat = self.m / (1 - _BETA1 ** self.t)
        vhat = self.v / (1 - _BETA2 ** self.t)
        return lr * mhat / (torch.sqrt(vhat) + _ADAM_EPS)


class _Tracker:
    """Best iterate by true NDCG@10 (strict improvement, so Raw wins ties)."""

    def __init__(self, b, c, kk, device):
        self.value = torch.full((b,), -math.inf, dtype=torch.float64, device=device)
        self.W = torch.zeros(b, c, kk, dtype=torch.float64, device=device)
        self.S = torch.zeros(b, c, dtype=torch.float64, device=device)

    def update(self, ndcg, W, S):
        better = ndcg > self.value   # False for NaN (unscored)
        if bool(better.any()):
            self.value = torch.where(better, ndcg, self.value)
            self.W = torch.where(better[:, None, None], W, self.W)
            self.S = torch.where(better[:, None], S, self.S)


def _evaluate(S, pairs, tracker, W, cfg, t, hist):
    """Ranking, true NDCG (tracked), fixed weights, loss and dL/dS at step t."""
    ranks, order = _ranks_order(S, pairs.mask)
    ndcg = _true_ndcg(ranks, pairs.gains, pairs.mask, pairs.idcg, cfg["k"])
    tracker.update(ndcg, W, S)
    weights = _pair_weights(pairs, ranks, cfg["k"], cfg["truncate"])
    loss, gS = _pair_loss_grad(S, weights, pairs, float(cfg["gammas"][t]))
    scored = pairs.idcg > 0
    hist[0].append(_masked_sum(loss, scored))
    hist[1].append(_masked_sum(ndcg, scored))
    return ranks, order, weights, loss, gS


def _run_unrestricted(G, a, pairs, W0, tracker, cfg):
    """Projected Adam on W in the capped simplex; returns (n_steps, converged, history)."""
    allowed_e = cfg["allowed"][1:]
    free = (pairs.mask[..., None] & allowed_e & (pairs.idcg > 0)[:, None, None]).to(torch.float64)
    W = W0 * free
    adam = _Adam(W, block=True)
    hist = ([], [])
    converged = False
    t = 0
    for t in range(cfg["max_iter"] + 1):
        S, jac = _scores_and_jac(G, a, W)
        _, _, _, _, gS = _evaluate(S, pairs, tracker, W, cfg, t, hist)
        if t == cfg["max_iter"] or converged:
            break
        step = adam.step(gS[..., None] * jac * free, cfg["lr"])
        W_new = project_capped_simplex_torch(W - step) * free
        converged = cfg["can_stop"] and _max_abs(W_new - W) <= cfg["tol"]
        W = W_new
    return t, converged, hist


def _run_single(G, a, pairs, init, tracker, cfg):
    """Alternating projected Adam on strengths and block updates of the expert choices."""
    rho, choice = init
    allowed_e = cfg["allowed"][1:]
    scored = pairs.idcg > 0
    free = (pairs.mask[..., None] & allowed_e & scored[:, None, None]).to(torch.float64)
    rho = rho * free
    banned = ~(allowed_e & pairs.mask[..., None])   # [B, C, K]
    parts = _single_parts(G, a)
    adam = _Adam(rho)
    hist = ([], [])
    converged = False
    t = 0
    for t in range(cfg["max_iter"] + 1):
        gamma = float(cfg["gammas"][t])
        s_alt, ds = _single_scores(parts, rho, jac=True)
        S = torch.gather(s_alt, 2, choice[..., None])[..., 0]
        W = torch.zeros_like(rho).scatter_(2, choice[..., None], torch.gather(rho, 2, choice[..., None]))
        ranks, order, weights, loss, gS = _evaluate(S, pairs, tracker, W, cfg, t, hist)
        if t == cfg["max_iter"] or converged:
            break
        changed = False
        if t % cfg["switch_every"] == 0:
            alt = _AltPairs(ranks, order, pairs, cfg["k"], cfg["truncate"], gamma)
            choice, S, changed = _block_update(alt, s_alt, choice, S, loss, weights, pairs, gamma, banned,
                                               cfg["max_rounds"])
            if changed:
                loss, gS = _pair_loss_grad(S, weights, pairs, gamma)
        # every strength moves by the loss's derivative at the candidate's current score
        # (exact for the chosen expert; the first-order estimate for the alternatives)
        step = adam.step(gS[..., None] * ds * free, cfg["lr"])
        rho_new = torch.clamp(rho - step, 0.0, 1.0) * free
        converged = cfg["can_stop"] and not changed and _max_abs(rho_new - rho) <= cfg["tol"]
        rho = rho_new
    return t, converged, hist


def _block_update(alt, s_alt, choice, S, loss, weights, pairs, gamma, banned, max_rounds):
    """Re-choose experts (weights fixed) until no choice changes or ``max_rounds``.

    Each round evaluates, for every candidate and expert, the loss with that
    candidate moved to the expert's score and the others fixed (only the
    pairs containing the candidate change). All improving candidates switch at
    once when that lowers the loss (Jacobi step); otherwise, in that sample,
    only the candidate with the largest decrease switches (Gauss-Southwell
    step), so each round strictly decreases the fixed-weight loss.
    """
    changed = False
    for _ in range(max_rounds):
        terms = alt.losses(s_alt, S)
        terms = torch.where(banned, torch.full_like(terms, math.inf), terms)
        cur = torch.gather(terms, 2, choice[..., None])[..., 0]
        best, best_e = terms.min(dim=2)
        gain = torch.where(pairs.mask & torch.isfinite(best), cur - best, torch.zeros_like(cur))
        # a relative threshold: decreases at rounding level of the loss are not moves
        improve = gain > 1e-12 * torch.clamp(loss.abs(), min=1e-300)[:, None]
        active = improve.any(dim=1)
        if not bool(active.any()):
            break
        changed = True
        prop = torch.where(improve, best_e, choice)
        loss_prop = _pair_loss(torch.gather(s_alt, 2, prop[..., None])[..., 0], weights, pairs, gamma)
        c_star = torch.where(improve, gain, torch.zeros_like(gain)).argmax(dim=1, keepdim=True)
        single = choice.scatter(1, c_star, torch.gather(best_e, 1, c_star))
        new = torch.where((loss_prop < loss)[:, None], prop, single)
        choice = torch.where(active[:, None], new, choice)
        S = torch.gather(s_alt, 2, choice[..., None])[..., 0]
        loss = _pair_loss(S, weights, pairs, gamma)
    return choice, S, changed


def _max_abs(x):
    return float(x.abs().max()) if x.numel() else 0.0


def _masked_sum(x, m):
    return float(torch.where(m, x, torch.zeros_like(x)).sum())


def _init_unrestricted(rng, b, c, allowed, restart):
    kk = allowed.shape[0] - 1
    if restart == 0:
        return torch.zeros(b, c, kk, dtype=torch.float64)
    # uniform on the capped simplex over Raw and the allowed experts
    e = rng.exponential(size=(b, c, kk + 1)) * allowed.cpu().numpy()
    lam = e / e.sum(axis=-1, keepdims=True)
    return torch.from_numpy(lam[..., 1:].copy())


def _init_single(rng, b, c, allowed, restart):
    kk = allowed.shape[0] - 1
    ok = allowed[1:].cpu().numpy()
    first = int(np.argmax(ok)) if ok.any() else 0
    if restart == 0 or not ok.any():
        return torch.zeros(b, c, kk, dtype=torch.float64), torch.full((b, c), first, dtype=torch.int64)
    rho = rng.uniform(size=(b, c, kk)) * ok
    choice = np.flatnonzero(ok)[rng.integers(0, ok.sum(), size=(b, c))]
    return torch.from_numpy(rho), torch.from_numpy(choice.astype(np.int64))


#: Action spaces: name -> (initialiser, runner).
SPACES = {
    "single": (_init_single, _run_single),
    "unrestricted": (_init_unrestricted, _run_unrestricted),
}


def _to_device(init, device):
    if isinstance(init, tuple):
        return tuple(x.to(device) for x in init)
    return init.to(device)


def _take_init(init, rows, col):
    if isinstance(init, tuple):
        return tuple(x[rows, col] for x in init)
    return init[rows, col]


def solve_surrogate(G, a, iou, mask, *, space="unrestricted", allowed=None, gamma=500.0, gamma_final=None,
                    max_iter=150, lr=0.2, restarts=0, tol=1e-9, rng=None, device="cpu", k=10, truncate=True,
                    batch_size=256, switch_every=5, max_rounds=3):
    """Surrogate oracle: minimise LambdaNDCG@10 over the routing weights (paper Eq. 9-11, 15).

    For every sample, independently,

    .. math::

        \\min_{W}\\ \\sum_{Y_i > Y_j} |\\Delta\\mathrm{NDCG}_{ij}|\\,
        \\operatorname{softplus}\\!\\big(-\\gamma_t (S_i(W_i) - S_j(W_j))\\big),
        \\qquad S_c(W_c) = \\frac{a_c^\\top \\lambda_c}{\\sqrt{\\lambda_c^\\top G_c \\lambda_c}},

    over :math:`W_c` in the capped simplex (``unrestricted``, Eq. 9) or with
    one non-zero weight :math:`\\rho_c \\in [0, 1]` per candidate (``single``,
    Eq. 7), starting from Raw and moving only by the loss's gradients; the
    :math:`|\\Delta\\mathrm{NDCG}|` weights are recomputed from the ranking at
    every step. The best iterate by true NDCG@10 is returned per sample.

    Parameters
    ----------
    G : Tensor float64 [B, C, K+1, K+1]
        Gram matrix of each candidate's unit features (index 0 Raw).
    a : Tensor float64 [B, C, K+1]
        Dot products of those features with the unit text feature.
    iou : Tensor [B, C]
        Gains (IoU in [0, 1]).
    mask : Tensor bool [B, C]
        Valid candidates (the rest is padding).
    space : {"single", "unrestricted"}
        Action space (keys of :data:`SPACES`).
    allowed : bool array [K+1] or None
        Vertices the space may use; ``allowed[0]`` (Raw) must be True.
        Default: all.
    gamma : float
        Pairwise score scale :math:`\\gamma`. The scores are cosines whose
        reachable ranges are a few hundredths wide, so :math:`\\gamma` must be
        large for the softplus to resolve them (with :math:`\\gamma = 1` the
        loss is nearly linear in the scores); 500 was best among 1-2000 on
        synthetic data shaped like the paper's cache.
    gamma_final : float or None
        If given, :math:`\\gamma_t` follows the geometric schedule
        :math:`\\gamma (\\gamma_{final}/\\gamma)^{t/T}` from ``gamma`` at step 0
        to ``gamma_final`` at step ``max_iter`` = T (and the ``tol`` stop is
        disabled).
    max_iter : int
        Gradient steps per restart.
    lr : float
        Adam step size. ``unrestricted``: Adam with one second moment per
        candidate (shared by its K weights, so a step keeps the direction of
        the candidate's gradient and has RMS ``lr`` per weight);
        ``single``: plain per-coordinate Adam on the strengths.
    restarts : int
        Extra runs from random starts drawn from ``rng`` (uniform on the
        capped simplex for ``unrestricted``; uniform strengths and choices for
        ``single``). Run 0 always starts from Raw.
    tol : float
        A batch stops when no weight moved by more than ``tol`` in a step (and,
        for ``single``, no choice changed).
    rng : None, int or numpy.random.Generator
        Seed of the restarts.
    device : str or torch.device
        Where to compute (``"cpu"``, ``"cuda"``).
    k : int
        The cut-off of NDCG@k and of the truncation (10 in the paper).
    truncate : bool
        LambdaMART truncation (pairs with a member in the current top k).
    batch_size : int
        Samples optimised together (samples are grouped by candidate count and
        their valid candidates packed, so batches carry little padding).
        Working memory per batch: about ``batch_size * C * (R + 2 k K)``
        doubles (R: the largest count of candidates above their sample's
        smallest gain), ``batch_size * C^2 * K`` for ``single`` without
        truncation. The result does not depend on it beyond rounding.
    switch_every : int
        ``single``: steps between block updates of the expert choices.
    max_rounds : int
        ``single``: rounds of re-choosing per block update.

    Returns
    -------
    SurrogateResult

    Notes
    -----
    The :math:`|\\Delta\\mathrm{NDCG}|` weights change with the ranking, so the
    loss is not one fixed objective: iterates keep moving between rankings
    and the best one visited is returned. Its NDCG@10 is a lower bound of the
    exact optimum (:mod:`solvers.topk` over :mod:`solvers.intervals`).
    On 256 synthetic samples shaped like the paper's cache (~84 candidates,
    K = 9), from Raw 0.323 the defaults reach 0.893 (``unrestricted``) and
    0.888 (``single``) against exact optima 0.919 and 0.915; four restarts
    reach 0.907 and 0.904.

    ``single``: the strength of each candidate's non-chosen experts moves by
    the loss's derivative at the candidate's current score (first-order
    estimate of the derivative at the alternative's score); each block update
    then re-chooses experts with their current strengths, exactly evaluated.

    Speed (CPU, one torch thread, ~84 candidates, K = 9, defaults): about
    25 s (``unrestricted``) and 61 s (``single``) per 1,000 samples. The
    work is many small element-wise kernels: on cores shared with other
    processes, ``torch.set_num_threads(1)`` was several times faster than
    two threads.

    Examples
    --------
    >>> import torch
    >>> G = torch.tensor([[[[1.0, 0.9], [0.9, 1.0]], [[1.0, 0.9], [0.9, 1.0]]]], dtype=torch.float64)
    >>> a = torch.tensor([[[0.3, 0.2], [0.25, 0.4]]], dtype=torch.float64)
    >>> iou = torch.tensor([[0.0, 0.8]], dtype=torch.float64)
    >>> res = solve_surrogate(G, a, iou, torch.ones(1, 2, dtype=torch.bool), max_iter=50)
    >>> float(res.value[0]), bool(res.scores[0, 1] > res.scores[0, 0])
    (1.0, True)
    """
    (G, a, iou, mask, allowed, gamma, gamma_final, max_iter, lr, restarts, tol, rng, device, batch_size,
     switch_every, max_rounds) = _solve_surrogate_iv(G, a, iou, mask, space, allowed, gamma, gamma_final,
                                                     max_iter, lr, restarts, tol, rng, device, batch_size,
                                                     switch_every, max_rounds)
    b, c, k1 = a.shape
    kk = k1 - 1
    init_fn, run_fn = SPACES[space]
    inits = [init_fn(rng, b, c, allowed, r) for r in range(restarts + 1)]
    if not bool(allowed[1:].any()):   # nothing to route: Raw is the only action
        init_fn, run_fn = SPACES["unrestricted"]
        inits = [torch.zeros(b, c, kk, dtype=torch.float64)]
        max_iter, restarts = 0, 0
    gammas = _gamma_schedule(gamma, gamma_final, max_iter)
    cfg = dict(allowed=allowed, gammas=gammas, max_iter=max_iter, lr=lr, tol=tol, k=int(k),
               truncate=bool(truncate), can_stop=gamma_final is None or gamma_final == gamma,
               switch_every=switch_every, max_rounds=max_rounds)
    best_W = torch.zeros(b, c, kk, dtype=torch.float64, device=device)
    best_S = torch.zeros(b, c, dtype=torch.float64, device=device)
    best_v = torch.full((b,), math.nan, dtype=torch.float64, device=device)
    hist_loss = np.zeros((restarts + 1, max_iter + 1))
    hist_ndcg = np.zeros((restarts + 1, max_iter + 1))
    n_scored = 0
    n_iter = 0
    converged_all = True
    # batches of samples of similar size, valid candidates moved to the front (less padding)
    n_valid = mask.sum(dim=1).cpu().numpy()
    by_size = np.argsort(n_valid, kind="stable")
    cols_all = torch.sort((~mask).to(torch.int8), dim=1, stable=True).indices
    with torch.no_grad():
        for start in range(0, b, batch_size):
            sel = torch.from_numpy(by_size[start:start + batch_size]).to(device)
            width = max(int(n_valid[by_size[start:start + batch_size]].max()), 1)
            col = cols_all[sel, :width]
            rows = sel[:, None]
            mb = mask[rows, col]
            Gb, ab = _clean_padding(G[rows, col], a[rows, col], mb)
            pairs = _pairs(iou[rows, col], mb, cfg["k"])
            n_scored += int((pairs.idcg > 0).sum())
            tracker = _Tracker(Gb.shape[0], width, kk, device)
            rows_cpu, col_cpu = rows.cpu(), col.cpu()
            for r in range(restarts + 1):
                init = _to_device(_take_init(inits[r], rows_cpu, col_cpu), device)
                steps, conv, (hl, hn) = run_fn(Gb, ab, pairs, init, tracker, cfg)
                n_iter = max(n_iter, steps)
                converged_all &= bool(conv)
                hist_loss[r] += np.asarray(hl + [hl[-1]] * (max_iter + 1 - len(hl)))
                hist_ndcg[r] += np.asarray(hn + [hn[-1]] * (max_iter + 1 - len(hn)))
            best_W[rows, col] = tracker.W
            best_S[rows, col] = tracker.S
            best_v[sel] = torch.where(pairs.idcg > 0, tracker.value, torch.full_like(tracker.value, math.nan))
        # unscored samples keep Raw; padding has no score
        unscored = torch.isnan(best_v)
        best_W[unscored] = 0.0
        if bool(unscored.any()):
            Gu, au = _clean_padding(G[unscored], a[unscored], mask[unscored])
            best_S[unscored] = _scores(Gu, au, torch.zeros_like(best_W[unscored]))
        best_S = torch.where(mask, best_S, torch.full_like(best_S, math.nan))
    denom = max(n_scored, 1)
    history = {"loss": hist_loss[:, : n_iter + 1] / denom, "ndcg": hist_ndcg[:, : n_iter + 1] / denom,
               "gamma": gammas[: n_iter + 1].copy()}
    return SurrogateResult(
        status="converged" if converged_all else "max_iter",
        value=best_v.cpu().numpy(),
        solution=best_W.cpu().numpy(),
        scores=best_S.cpu().numpy(),
        n_iter=int(n_iter),
        history=history,
    )
