"""The ``unrestricted`` action space of the surrogate: projected Adam on the capped simplex.

Candidate ``c`` mixes Raw and the K experts with weights :math:`W_c` in the
capped simplex (paper Eq. 9); its fused score (Eq. 10, unit features)

.. math::

    \\lambda_c = \\big(1 - \\textstyle\\sum_e W_{c,e},\\ W_{c,1}, \\dots, W_{c,K}\\big),
    \\qquad
    S_c = \\frac{a_c^\\top \\lambda_c}{\\sqrt{\\lambda_c^\\top G_c \\lambda_c}},

and its analytic Jacobian in :math:`W_c` come from the candidate's Gram
:math:`G_c` and text dots :math:`a_c`. Each step is an Adam step with one
second moment per candidate (mass moves between experts along the gradient)
followed by the exact Euclidean projection onto the capped simplex
(:func:`solvers.projections.project_capped_simplex_torch`; :func:`_project`
gives its numbers, sorting only the rows over the cap).
"""

from __future__ import annotations

import numpy as np
import torch

from solvers.projections import simplex_threshold_torch
from solvers.surrogate.iterate import _Adam, _evaluate, _max_abs

__all__ = []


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


def _project(x):
    """:func:`solvers.projections.project_capped_simplex_torch` of ``x`` [..., K], sorting only the rows over the cap.

    A row whose clipped weights sum to at most 1 is its clipping; only the
    others need the sort-and-threshold rule, and that rule acts on each row
    alone (a sort and a cumulative sum along the row, then element-wise
    steps), so running it on those rows gives the full computation's numbers
    bit for bit (``tests/test_surrogate_speed.py``). On the CPU the rows are
    sorted by numpy: the same values (equal values are indistinguishable, and
    the order of zeros of either sign cannot change a threshold or a
    comparison with 0). No autograd.
    """
    k = x.shape[-1]
    clipped = torch.clamp(x, min=0.0)
    if k == 0:
        return clipped
    over = torch.nonzero((clipped.sum(dim=-1, keepdim=True) > 1.0).reshape(-1), as_tuple=True)[0]
    if over.numel() == 0:
        return clipped
    rows = x.reshape(-1, k).index_select(0, over)
    if rows.device.type == "cpu":   # numpy's sort of short rows is faster; the same values
        u = torch.from_numpy(-np.sort(-rows.numpy(), axis=-1))
    else:
        u, _ = torch.sort(rows, dim=-1, descending=True)
    out = clipped.reshape(-1, k)
    out.index_copy_(0, over, torch.clamp(rows - simplex_threshold_torch(u), min=0.0))
    return out.reshape(x.shape)


def _run_unrestricted(G, a, pairs, W0, tracker, allowed, gammas, opts):
    """Projected Adam on W in the capped simplex; returns (n_steps, converged, history)."""
    allowed_e = allowed[1:]
    free = (pairs.mask[..., None] & allowed_e & (pairs.idcg > 0)[:, None, None]).to(torch.float64)
    W = W0 * free
    adam = _Adam(W, block=True)
    hist = ([], [])
    converged = False
    t = 0
    for t in range(opts.max_iter + 1):
        S, jac = _scores_and_jac(G, a, W)
        _, _, _, _, gS = _evaluate(S, pairs, tracker, W, float(gammas[t]), hist, opts)
        if t == opts.max_iter or converged:
            break
        step = adam.step(gS[..., None] * jac * free, opts.lr)
        W_new = _project(W - step) * free
        converged = opts.can_stop and _max_abs(W_new - W) <= opts.tol
        W = W_new
    return t, converged, hist


def _init_unrestricted(rng, b, c, allowed, restart, *, vertex=None):
    """Start ``restart`` (0: Raw; else uniform on the capped simplex), or the expert ``vertex`` for every candidate."""
    kk = allowed.shape[0] - 1
    if vertex is not None:
        W = torch.zeros(b, c, kk, dtype=torch.float64)
        W[..., vertex] = 1.0
        return W
    if restart == 0:
        return torch.zeros(b, c, kk, dtype=torch.float64)
    # uniform on the capped simplex over Raw and the allowed experts
    e = rng.exponential(size=(b, c, kk + 1)) * allowed.cpu().numpy()
    lam = e / e.sum(axis=-1, keepdims=True)
    return torch.from_numpy(lam[..., 1:].copy())
