"""The surrogate oracle's driver: :func:`solve_surrogate` over batches, restarts and spaces.

Samples are grouped by candidate count (valid candidates packed to the
front, so batches carry little padding); each batch runs the action space's
runner (:data:`RUNNERS`: ``single`` or ``unrestricted``) from Raw and from
``restarts`` random starts, and the best iterate by true NDCG@k is kept per
sample, so the result is never worse than Raw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from solvers._validate import as_float64_tensor, check_iou_torch
from solvers.surrogate.iterate import _Tracker
from solvers.surrogate.loss import _pairs
from solvers.surrogate.options import SurrogateOptions
from solvers.surrogate.single import _init_single, _run_single
from solvers.surrogate.unrestricted import _init_unrestricted, _run_unrestricted, _scores

__all__ = ["RUNNERS", "SurrogateResult", "solve_surrogate"]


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
        ``"loss"`` and ``"ndcg"``: float64 [n_runs, n_iter + 1] (runs: Raw,
        then the vertex starts, then the restarts), the mean
        over scored samples of the loss (at that step's gamma; NaN with
        ``track_loss=False``) and of the true
        NDCG@10 of each iterate (a batch that stopped early keeps its last
        values); ``"gamma"``: [n_iter + 1] the schedule.
    """

    status: str
    value: np.ndarray
    solution: np.ndarray
    scores: np.ndarray
    n_iter: int
    history: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class _Problem:
    """The checked inputs of :func:`solve_surrogate`, float64 on ``device``."""

    G: torch.Tensor          # [B, C, K+1, K+1]
    a: torch.Tensor          # [B, C, K+1]
    iou: torch.Tensor        # [B, C], 0 on padding
    mask: torch.Tensor       # [B, C] bool
    allowed: torch.Tensor    # [K+1] bool, allowed[0] (Raw) True
    device: torch.device


def _solve_surrogate_iv(G, a, iou, mask, space, allowed, rng, device, options):
    """``(problem, options, rng)``: the checked arrays, a `SurrogateOptions` and a Generator."""
    if space not in RUNNERS:
        raise ValueError(f"`space` must be one of {sorted(RUNNERS)}; found {space!r}")
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"`device` must name a torch device; found {device!r}") from err
    G = as_float64_tensor(G, "G", device)
    a = as_float64_tensor(a, "a", device)
    iou = as_float64_tensor(iou, "iou", device)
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
    check_iou_torch(iou, mask)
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
    options = SurrogateOptions(**options)
    iou = torch.where(mask, iou, torch.zeros_like(iou))
    rng = np.random.default_rng(rng)
    return _Problem(G, a, iou, mask, allowed, device), options, rng


def _clean_padding(G, a, mask):
    """Padding gets a harmless Gram (Raw alone) and zero text dots, so that no NaN appears."""
    k1 = a.shape[-1]
    eye = torch.zeros(k1, k1, dtype=G.dtype, device=G.device)
    eye[0, 0] = 1.0
    return torch.where(mask[..., None, None], G, eye), torch.where(mask[..., None], a, torch.zeros_like(a))


#: The runner of each action space: name -> (initialiser, runner). Not to be confused
#: with the domain's registry of action spaces, :data:`qmsr_oracle.spaces.SPACES`.
RUNNERS = {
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
                    max_iter=40, lr=0.2, restarts=2, tol=1e-9, rng=None, device="cpu", k=10, truncate=True,
                    batch_size=256, switch_every=5, max_rounds=3, vertex_starts=False, track_loss=True):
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
        Action space (keys of :data:`RUNNERS`).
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
        Gradient steps per run (40; the paper's method: 150).
    lr : float
        Adam step size. ``unrestricted``: Adam with one second moment per
        candidate (shared by its K weights, so a step keeps the direction of
        the candidate's gradient and has RMS ``lr`` per weight);
        ``single``: plain per-coordinate Adam on the strengths.
    restarts : int
        Extra runs from random starts drawn from ``rng`` (uniform on the
        capped simplex for ``unrestricted``; uniform strengths and choices for
        ``single``). Run 0 always starts from Raw. Default 2: from Raw alone
        the gradient stalls on worlds whose experts sit far from Raw
        (``docs/results/surrogate.md``); the paper's method is 0
        (``SURROGATE_PRESETS["paper"]``).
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
        Working memory per batch: about ``batch_size * C * K`` doubles plus
        a few per pair with :math:`Y_i > Y_j` (the pairs are a flat list: the
        relevant candidates of each sample times its C, not padded), ``K``
        per pair with a non-zero weight for ``single``. The result does not
        depend on it beyond rounding.
    switch_every : int
        ``single``: steps between block updates of the expert choices.
    max_rounds : int
        ``single``: rounds of re-choosing per block update.
    vertex_starts : bool
        Also run from each allowed expert vertex (every candidate of the
        sample on that expert: ``W = e_j``, or strength 1 on expert j for
        ``single``), one run per expert, after the run from Raw and before
        the random restarts; the best iterate over all runs is kept. No exact
        information is used. About K + 1 times the time of the default.
    track_loss : bool
        Record the loss of every iterate in ``history["loss"]`` (NaN
        without); the iterates and the result do not depend on it, and
        not computing it saves a softplus per pair and step.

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
    K = 9), from Raw 0.323 the paper's settings (one run, 150 steps) reach 0.893 (``unrestricted``) and
    0.888 (``single``) against exact optima 0.919 and 0.915; four restarts
    reach 0.907 and 0.904.

    ``single``: the strength of each candidate's non-chosen experts moves by
    the loss's derivative at the candidate's current score (first-order
    estimate of the derivative at the alternative's score); each block update
    then re-chooses experts with their current strengths, exactly evaluated.

    Speed (CPU, one torch thread, ~84 candidates, K = 9, the paper's settings; all
    6,377 ``paper-test`` samples, ``benchmarks/surrogate_speed.py --against``,
    a load average of 3.5-5.3 on 2 cores): 55.5 CPU s (``unrestricted``)
    and 94.7 CPU s (``single``), about 9 and 15 ms per sample, with the
    numbers of the code before the issue-12 speed-up bit for bit (104.6 and
    170.8 CPU s). The work is many small element-wise kernels, bound by
    memory traffic: on cores shared with other processes,
    ``torch.set_num_threads(1)`` was several times faster than two threads.
    With one thread the later rounds of ``single``'s block updates
    recompute only what moved (:mod:`solvers.surrogate._rows`); with more,
    the same numbers come from the full computation.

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
    problem, opts, rng = _solve_surrogate_iv(
        G, a, iou, mask, space, allowed, rng, device,
        dict(gamma=gamma, gamma_final=gamma_final, max_iter=max_iter, lr=lr, restarts=restarts, tol=tol, k=k,
             truncate=truncate, batch_size=batch_size, switch_every=switch_every, max_rounds=max_rounds,
             vertex_starts=vertex_starts, track_loss=track_loss))
    G, a, iou, mask, allowed, device = (problem.G, problem.a, problem.iou, problem.mask, problem.allowed,
                                        problem.device)
    b, c, k1 = a.shape
    kk = k1 - 1
    init_fn, run_fn = RUNNERS[space]
    inits = [init_fn(rng, b, c, allowed, 0)]
    if opts.vertex_starts:
        inits += [init_fn(rng, b, c, allowed, 0, vertex=int(e)) for e in torch.nonzero(allowed[1:]).flatten()]
    inits += [init_fn(rng, b, c, allowed, r) for r in range(1, opts.restarts + 1)]
    if not bool(allowed[1:].any()):   # nothing to route: Raw is the only action
        init_fn, run_fn = RUNNERS["unrestricted"]
        inits = [torch.zeros(b, c, kk, dtype=torch.float64)]
        opts = replace(opts, max_iter=0, restarts=0)
    max_iter, batch_size = opts.max_iter, opts.batch_size
    n_runs = len(inits)
    gammas = opts.gamma_schedule()
    best_W = torch.zeros(b, c, kk, dtype=torch.float64, device=device)
    best_S = torch.zeros(b, c, dtype=torch.float64, device=device)
    best_v = torch.full((b,), math.nan, dtype=torch.float64, device=device)
    hist_loss = np.zeros((n_runs, max_iter + 1))
    hist_ndcg = np.zeros((n_runs, max_iter + 1))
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
            pairs = _pairs(iou[rows, col], mb, opts.k)
            n_scored += int((pairs.idcg > 0).sum())
            tracker = _Tracker(Gb.shape[0], width, kk, device)
            rows_cpu, col_cpu = rows.cpu(), col.cpu()
            for r in range(n_runs):
                init = _to_device(_take_init(inits[r], rows_cpu, col_cpu), device)
                steps, conv, (hl, hn) = run_fn(Gb, ab, pairs, init, tracker, allowed, gammas, opts)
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
