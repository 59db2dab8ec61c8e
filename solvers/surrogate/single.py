"""The ``single`` action space of the surrogate: one expert per candidate, at a strength.

Candidate ``c`` keeps a strength :math:`\\rho_{c,e} \\in [0, 1]` for every
expert and a chosen expert :math:`e_c` (the paper's single-expert teacher,
Eq. 7): its score is that of the Raw-expert segment point
:math:`(1 - \\rho)\\,\\mathrm{Raw} + \\rho\\,E_{e_c}` (Eq. 10).
Projected Adam steps on the strengths alternate with block updates of the
choices (:func:`_block_update`): every candidate re-chooses the expert
whose score gives the lowest loss with the others fixed, a descent step on
the loss with the step's :math:`|\\Delta\\mathrm{NDCG}|` held fixed
(:class:`_AltPairs` evaluates all alternatives at once).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from solvers.surrogate.iterate import _Adam, _evaluate, _max_abs
from solvers.dcg import discount_torch
from solvers.surrogate.loss import _pair_loss, _pair_loss_grad

__all__ = []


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
        d = discount_torch(ranks)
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


def _run_single(G, a, pairs, init, tracker, allowed, gammas, opts):
    """Alternating projected Adam on strengths and block updates of the expert choices."""
    rho, choice = init
    allowed_e = allowed[1:]
    scored = pairs.idcg > 0
    free = (pairs.mask[..., None] & allowed_e & scored[:, None, None]).to(torch.float64)
    rho = rho * free
    banned = ~(allowed_e & pairs.mask[..., None])   # [B, C, K]
    parts = _single_parts(G, a)
    adam = _Adam(rho)
    hist = ([], [])
    converged = False
    t = 0
    for t in range(opts.max_iter + 1):
        gamma = float(gammas[t])
        s_alt, ds = _single_scores(parts, rho, jac=True)
        S = torch.gather(s_alt, 2, choice[..., None])[..., 0]
        W = torch.zeros_like(rho).scatter_(2, choice[..., None], torch.gather(rho, 2, choice[..., None]))
        ranks, order, weights, loss, gS = _evaluate(S, pairs, tracker, W, gamma, hist, opts)
        if t == opts.max_iter or converged:
            break
        changed = False
        if t % opts.switch_every == 0:
            alt = _AltPairs(ranks, order, pairs, opts.k, opts.truncate, gamma)
            choice, S, changed = _block_update(alt, s_alt, choice, S, loss, weights, pairs, gamma, banned,
                                               opts.max_rounds)
            if changed:
                loss, gS = _pair_loss_grad(S, weights, pairs, gamma)
        # every strength moves by the loss's derivative at the candidate's current score
        # (exact for the chosen expert; the first-order estimate for the alternatives)
        step = adam.step(gS[..., None] * ds * free, opts.lr)
        rho_new = torch.clamp(rho - step, 0.0, 1.0) * free
        converged = opts.can_stop and not changed and _max_abs(rho_new - rho) <= opts.tol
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


def _init_single(rng, b, c, allowed, restart):
    kk = allowed.shape[0] - 1
    ok = allowed[1:].cpu().numpy()
    first = int(np.argmax(ok)) if ok.any() else 0
    if restart == 0 or not ok.any():
        return torch.zeros(b, c, kk, dtype=torch.float64), torch.full((b, c), first, dtype=torch.int64)
    rho = rng.uniform(size=(b, c, kk)) * ok
    choice = np.flatnonzero(ok)[rng.integers(0, ok.sum(), size=(b, c))]
    return torch.from_numpy(rho), torch.from_numpy(choice.astype(np.int64))
