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

from solvers.surrogate import _rows
from solvers.surrogate.iterate import _Adam, _evaluate, _max_abs
from solvers.surrogate.loss import _pair_loss, _pair_loss_grad, _pair_weights

__all__ = []


def _single_parts(G, a):
    """Per (candidate, expert) coefficients of the Raw-expert segment's score.

    Along :math:`\\lambda = (1 - \\rho)\\,e_0 + \\rho\\,e_e` the numerator is
    :math:`a_0 + \\rho\\,(a_e - a_0)` and the squared norm the quadratic
    :math:`G_{00} + \\rho\\,(2 (G_{0e} - G_{00}) + \\rho\\,(G_{00} - 2 G_{0e} + G_{ee}))`;
    returns ``(a0, da, g00, b1, c2)`` with ``b1 = 2 (G_0e - G_00)`` and
    ``c2 = G_00 - 2 G_0e + G_ee``.
    """
    a0 = a[..., :1]
    g00 = G[..., 0, :1]
    g0e = G[..., 0, 1:]
    gee = torch.diagonal(G, dim1=-2, dim2=-1)[..., 1:]
    return a0, a[..., 1:] - a0, g00, 2.0 * (g0e - g00), g00 - 2.0 * g0e + gee


def _single_scores(parts, rho, *, jac=False):
    """Scores of every (candidate, expert) alternative at strengths ``rho`` (and d score / d rho)."""
    a0, da, g00, b1, c2 = parts
    t = rho * c2
    q = b1 + t
    den2 = torch.addcmul(g00, rho, q).clamp_(min=1e-300)
    den = den2.sqrt()
    s = torch.addcmul(a0, rho, da).div_(den)
    if not jac:
        return s
    dden2 = q.add_(t)   # b1 + 2 rho c2
    return s, (da - 0.5 * s * dden2 / den).div_(den)


class _AltPairs:
    """Pairs with a non-zero fixed weight, laid out for evaluating alternatives.

    With truncation a pair has a non-zero weight only if one member is in the
    current top k; :func:`solvers.surrogate.loss._pair_weights` lists exactly
    those pairs (without truncation, every pair with :math:`Y_i > Y_j`). The
    alternatives of candidate c change only the terms of c's pairs: for a
    pair (i, j) with :math:`Y_i > Y_j` the term is
    ``w * softplus(-gamma * (S_i - S_j))`` with c's alternative score in
    place of :math:`S_i` (c = i) or of :math:`S_j` (c = j). The cost is
    2 K per listed pair, not 2 k K C per sample.
    """

    def __init__(self, ranks, order, pairs, k, truncate, gamma, weights=None):
        self.w = _pair_weights(pairs, ranks, k, truncate) if weights is None else weights
        self.gamma = gamma
        self._flat = {}
        self._prev = None   # (s_alt, its version, scores, winners' terms, losers' terms) of the last call

    def _flat_index(self, kk):
        """Flat indices ``m * K + e`` of the ``[P, K]`` terms into ``[B C K]`` (winners', losers')."""
        if kk not in self._flat:
            e = torch.arange(kk, device=self.w.hi.device)
            self._flat[kk] = ((self.w.hi[:, None] * kk + e).reshape(-1), (self.w.lo[:, None] * kk + e).reshape(-1))
        return self._flat[kk]

    def losses(self, s_alt, scores):
        """``[B, C, K]``: the terms of c's pairs if its score were ``s_alt[b, c, e]``, others fixed.

        The sums run over the flattened ``[B C K]`` output with flat indices:
        each entry receives its winners' terms, then its losers', in pair
        order, as a row-wise ``index_add_`` of ``[P, K]`` rows adds them (the
        same additions, without one kernel call per pair).

        Called again with the same ``s_alt`` (the next round of a block
        update), only the terms of pairs whose other member's score moved
        are recomputed (:func:`solvers.surrogate._rows.softplus_rows` gives
        them the numbers of the whole array's softplus); the sums are redone
        in full, so the result is the full computation's, bit for bit.
        """
        b, c, kk = s_alt.shape
        w, g = self.w, self.gamma
        s = scores.reshape(-1)
        sa = s_alt.reshape(b * c, kk)
        ww = w.w[:, None]
        prev = self._prev
        if prev is not None and prev[0] is s_alt and prev[1] == s_alt._version and _rows.rows_supported(sa):
            _, _, s_old, t_hi, t_lo = prev
            moved = s.view(torch.int64) != s_old.view(torch.int64)   # any bit of the score
            n = w.hi.numel()
            r = torch.nonzero(moved.index_select(0, w.lo), as_tuple=True)[0]   # the winner's terms change
            if r.numel():
                hi, lo = w.hi.index_select(0, r), w.lo.index_select(0, r)
                x = -g * (sa.index_select(0, hi) - s.index_select(0, lo)[:, None])
                t_hi.index_copy_(0, r, _rows.softplus_rows(x, r, n) * ww.index_select(0, r))
            r = torch.nonzero(moved.index_select(0, w.hi), as_tuple=True)[0]   # the loser's terms change
            if r.numel():
                hi, lo = w.hi.index_select(0, r), w.lo.index_select(0, r)
                x = -g * (s.index_select(0, hi)[:, None] - sa.index_select(0, lo))
                t_lo.index_copy_(0, r, _rows.softplus_rows(x, r, n) * ww.index_select(0, r))
        else:
            sp = torch.nn.functional.softplus
            s_hi, s_lo = s.index_select(0, w.hi), s.index_select(0, w.lo)
            t_hi = sp(-g * (sa.index_select(0, w.hi) - s_lo[:, None])) * ww     # [P, K]: the winner moves
            t_lo = sp(-g * (s_hi[:, None] - sa.index_select(0, w.lo))) * ww     # [P, K]: the loser moves
        self._prev = (s_alt, s_alt._version, s.clone(), t_hi, t_lo)
        f_hi, f_lo = self._flat_index(kk)
        out = s_alt.new_zeros(b * c * kk).index_add_(0, f_hi, t_hi.reshape(-1)).index_add_(0, f_lo, t_lo.reshape(-1))
        return out.reshape(b, c, kk)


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
        block = t % opts.switch_every == 0   # a block update (if the loop goes on) needs the loss
        ranks, order, weights, loss, gS = _evaluate(S, pairs, tracker, _weights_of(rho, choice), gamma, hist, opts,
                                                    need_loss=block)
        if t == opts.max_iter or converged:
            break
        changed = False
        if block:
            alt = _AltPairs(ranks, order, pairs, opts.k, opts.truncate, gamma, weights=weights)
            choice, S, changed = _block_update(alt, s_alt, choice, S, loss, weights, pairs, gamma, banned,
                                               opts.max_rounds)
            if changed:
                _, gS = _pair_loss_grad(S, weights, pairs, gamma, with_loss=False)
        # every strength moves by the loss's derivative at the candidate's current score
        # (exact for the chosen expert; the first-order estimate for the alternatives)
        step = adam.step(gS[..., None] * ds * free, opts.lr)
        rho_new = torch.clamp(rho - step, 0.0, 1.0) * free
        converged = opts.can_stop and not changed and _max_abs(rho_new - rho) <= opts.tol
        rho = rho_new
    return t, converged, hist


def _weights_of(rho, choice):
    """The weights W of strengths ``rho`` and choices ``choice``, built for the samples the tracker asks for."""
    def rows(idx):
        ch, r = choice[idx][..., None], rho[idx]
        return torch.zeros_like(r).scatter_(2, ch, torch.gather(r, 2, ch))
    return rows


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


def _init_single(rng, b, c, allowed, restart, *, vertex=None):
    """Start ``restart`` (0: Raw; else random), or the expert ``vertex`` at full strength for every candidate."""
    kk = allowed.shape[0] - 1
    ok = allowed[1:].cpu().numpy()
    if vertex is not None:
        rho = torch.zeros(b, c, kk, dtype=torch.float64)
        rho[..., vertex] = 1.0
        return rho, torch.full((b, c), vertex, dtype=torch.int64)
    first = int(np.argmax(ok)) if ok.any() else 0
    if restart == 0 or not ok.any():
        return torch.zeros(b, c, kk, dtype=torch.float64), torch.full((b, c), first, dtype=torch.int64)
    rho = rng.uniform(size=(b, c, kk)) * ok
    choice = np.flatnonzero(ok)[rng.integers(0, ok.sum(), size=(b, c))]
    return torch.from_numpy(rho), torch.from_numpy(choice.astype(np.int64))
