"""What both surrogate runners share: Adam, the best iterate, one evaluation step.

Each step of either action space scores the candidates, ranks them, tracks
the best iterate by true NDCG@k (:class:`_Tracker`), recomputes the fixed
:math:`|\\Delta\\mathrm{NDCG}|` pair weights of the new ranking and takes
the loss's gradient in the scores (:func:`_evaluate`); the weights then move
by an Adam step (:class:`_Adam`, Kingma and Ba 2015) and a projection.
"""

from __future__ import annotations

import math

import torch

from solvers.dcg import discount_torch
from solvers.surrogate.loss import _pair_loss_grad, _pair_weights, _ranks_order, _true_ndcg

__all__ = ["ADAM_BETAS", "ADAM_EPS"]

#: Adam's first-moment decay: Kingma and Ba's default.
_BETA1 = 0.9

#: Adam's second-moment decay. Deliberately *not* Kingma and Ba's default
#: 0.999 but equal to ``_BETA1``; two reasons:
#:
#: * A bounded step. With equal decays the bias-corrected moments are
#:   averages with the same weights, so by Cauchy-Schwarz
#:   :math:`\hat m_i^2 \le \hat v_i` per coordinate and, with the second
#:   moment shared by a candidate's K weights (``block=True``),
#:   :math:`\tfrac1K \sum_i \hat m_i^2 \le \hat v`: no step moves a weight
#:   (``single``) or a candidate's weights in RMS (``unrestricted``) by more
#:   than ``lr``, so ``lr`` is a trust radius in the units of the weights
#:   (the capped simplex, strengths in [0, 1]). With 0.999 a gradient that
#:   grows after small ones (a new ranking) gives steps of
#:   2.3 ``lr`` (``test_adam_step_never_exceeds_lr``).
#: * A short memory (about 10 steps) of a gradient whose scale changes with
#:   every ranking change, since the pair weights are recomputed each step.
#:
#: Measured on the default data (``small`` preset, seed 0; defaults otherwise;
#: mean NDCG@10, ``solve_space(..., solver="surrogate")``), beta2 = 0.9 / 0.99 /
#: 0.999: val unrestricted 0.72765 / 0.72738 / 0.72737 (exact 0.74346), val
#: single 0.72473 / 0.72357 / 0.72375 (exact 0.73805), test unrestricted
#: 0.81405 / 0.81339 / 0.81310 (exact 0.82296). Small gains, all one way;
#: ``tests/test_surrogate.py::test_adam_step_never_exceeds_lr`` checks the bound.
_BETA2_BOUNDED_STEP = _BETA1

#: Adam's epsilon, far below the gradients of scores that are cosines.
_ADAM_EPS = 1e-12

#: The surrogate's Adam ``(beta1, beta2)`` and epsilon, for a plain re-implementation to compare with
#: (``benchmarks/_common.py``'s baseline takes them from here, so it cannot drift).
ADAM_BETAS = (_BETA1, _BETA2_BOUNDED_STEP)
ADAM_EPS = _ADAM_EPS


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
        self.v.mul_(_BETA2_BOUNDED_STEP).add_(sq, alpha=1 - _BETA2_BOUNDED_STEP)
        # lr * mhat / (sqrt(vhat) + eps), the same operations in place on two temporaries
        den = (self.v / (1 - _BETA2_BOUNDED_STEP ** self.t)).sqrt_().add_(_ADAM_EPS)
        return (self.m / (1 - _BETA1 ** self.t)).mul_(lr).div_(den)


class _Tracker:
    """Best iterate by true NDCG@10 (strict improvement, so Raw wins ties)."""

    def __init__(self, b, c, kk, device):
        self.value = torch.full((b,), -math.inf, dtype=torch.float64, device=device)
        self.W = torch.zeros(b, c, kk, dtype=torch.float64, device=device)
        self.S = torch.zeros(b, c, dtype=torch.float64, device=device)

    def update(self, ndcg, W, S):
        """Keep the iterate ``(W, S)`` of the samples whose ``ndcg`` beats their best so far.

        ``W`` is the weights ``[B, C, K]`` or a function of sample indices
        returning those samples' weights (only the improved samples' are
        built); the improved rows are copied in place.
        """
        better = ndcg > self.value   # False for NaN (unscored)
        if bool(better.any()):
            self.value = torch.where(better, ndcg, self.value)
            idx = torch.nonzero(better, as_tuple=True)[0]
            self.W[idx] = W(idx) if callable(W) else W[idx]
            self.S[idx] = S[idx]


def _evaluate(S, pairs, tracker, W, gamma, hist, opts, need_loss=False):
    """Ranking, true NDCG (tracked), fixed weights, loss and dL/dS at the step's ``gamma``.

    The loss (its softplus per pair) is computed when the history records
    it (``opts.track_loss``) or the caller needs it (``need_loss``); else it
    is None and the history's loss NaN. The gradient does not depend on it.
    """
    ranks, order = _ranks_order(S, pairs.mask)
    d = discount_torch(ranks)   # once for both (the same numbers as computing it in each)
    ndcg = _true_ndcg(ranks, pairs.gains, pairs.mask, pairs.idcg, opts.k, d=d)
    tracker.update(ndcg, W, S)
    weights = _pair_weights(pairs, ranks, opts.k, opts.truncate, d=d)
    loss, gS = _pair_loss_grad(S, weights, pairs, gamma, with_loss=opts.track_loss or need_loss)
    scored = pairs.idcg > 0
    hist[0].append(_masked_sum(loss, scored) if opts.track_loss else math.nan)
    hist[1].append(_masked_sum(ndcg, scored))
    return ranks, order, weights, loss, gS


def _max_abs(x):
    return float(x.abs().max()) if x.numel() else 0.0


def _masked_sum(x, m):
    return float(torch.where(m, x, torch.zeros_like(x)).sum())
