"""Training of the student router against the oracle's targets (paper Sec. III-E).

Per step, a batch of samples is routed (:class:`~qmsr_oracle.router.model.Router`)
and scored two ways from the sufficient statistics:

* the **hard** branch: the straight-through Top-1 vector of Eq. 12 fused
  with Raw by the predicted strength (Eq. 7-8): forward hard, backward
  through :math:`p_c`;
* the **soft** branch (Eq. 13): :math:`p^\\tau_c = \\operatorname{softmax}(z_c / \\tau)`
  mixes the experts; its temperature and weight are annealed and the branch
  is removed for the final stage of training.

Both are ranked by LambdaNDCG@10 (Eq. 15) and combined with the distillation,
strength, prior and centring terms (Eq. 14, 16; :mod:`qmsr_oracle.router.losses`).
AdamW, 5 % linear warm-up then cosine decay, early stopping on the validation
NDCG@10 of the hard router; the Raw-fallback threshold :math:`\\tau_\\rho` is
then chosen on the validation split only, from a grid over [0, 1] that ends with
"Raw everywhere" (:data:`RAW_EVERYWHERE`), so the router is never below Raw there.
"""

from __future__ import annotations

import copy
import math
import pathlib
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from qmsr_oracle import metrics
from qmsr_oracle._util.progress import progress_bar
from qmsr_oracle.stats import STATS_FORMAT, Stats, file_format, load_stats
from qmsr_oracle.router import losses as L
from qmsr_oracle.router.data import batch, check_no_held_out, check_targets, fingerprint, held_out_samples, load_split
from qmsr_oracle.router.model import Router, RouterConfig, one_thread
from qmsr_oracle.router._defaults import DEFAULT_EPOCHS, DEFAULT_GAMMA, DEFAULT_PATIENCE, DEFAULT_RANK_LOSS, RANK_LOSSES
from qmsr_oracle.router.scoring import fused_scores
from qmsr_oracle.router.variants import DEFAULT_VARIANT, get_variant
from qmsr_oracle.targets import Targets, read_targets
from solvers.intervals import score_of

__all__ = ["TrainConfig", "LossWeights", "TrainResult", "train_router", "DEFAULT_EPOCHS", "DEFAULT_PATIENCE",
           "TAU_GRID", "RAW_EVERYWHERE", "calibrate_tau_rho", "route_split", "route_pairs", "action_scores",
           "lr_schedule"]

#: The ``tau_rho`` of "Raw everywhere": above every strength (rho <= 1), so every candidate is kept at Raw.
RAW_EVERYWHERE = 2.0
#: The Raw-fallback grid, chosen on validation: [0, 1] in steps of 0.05, finer near 1 (where a
#: saturated sigmoid puts most strengths), then "Raw everywhere". Its last entry scores exactly Raw,
#: so the chosen router is never below Raw on the validation split.
TAU_GRID = (tuple(round(0.05 * i, 2) for i in range(0, 20))
            + (0.97, 0.98, 0.99, 0.995, 0.999, 0.9999, 1.0, RAW_EVERYWHERE))


@dataclass(frozen=True)
class LossWeights:
    """The lambdas of Eq. 16 (the paper gives none; chosen on validation, see docs/router.md)."""

    hard: float = 1.0
    soft: float = 1.0
    distill: float = 0.1
    rho: float = 1.0
    prior: float = 0.05
    center: float = 0.01


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper Sec. IV-A where it gives them).

    ``gamma`` is the pairwise scale of LambdaNDCG@10; ``tau_start``/``tau_end``
    the soft branch's temperature annealed geometrically over the first
    ``soft_fraction`` of the steps (its weight linearly to 0), after which the
    branch is removed. ``soft_rank=False`` trains the hard branch alone from
    the first step (paper Table 5, "Soft Rank: No"; ``train --no-soft-rank``).
    ``variant`` picks the router (:data:`~qmsr_oracle.router.variants.VARIANTS`);
    a ``soft`` variant's main branch (``analysis``) ranks its soft scores (no Top-1).
    ``category_disjoint`` refuses targets containing a held-out label
    (:data:`qmsr_oracle.synth.HELD_OUT`; ``train --category-disjoint``).
    ``loss`` is the rank term's form (:data:`~qmsr_oracle.router._defaults.RANK_LOSSES`;
    ``paper``: Eq. 15 as written; ``train --loss``).
    """

    epochs: int = DEFAULT_EPOCHS
    patience: int = DEFAULT_PATIENCE
    batch_size: int = 16
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup: float = 0.05
    gamma: float = DEFAULT_GAMMA
    tau_start: float = 1.0
    tau_end: float = 0.1
    soft_fraction: float = 0.5
    seed: int = 0
    device: str = "cpu"
    hidden: int = 256
    perspectives: int = 16
    lambdas: LossWeights = field(default_factory=LossWeights)
    soft_rank: bool = True
    variant: str = DEFAULT_VARIANT
    category_disjoint: bool = False
    loss: str = DEFAULT_RANK_LOSS

    def __post_init__(self):
        for name in ("epochs", "patience", "batch_size", "hidden", "perspectives"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"`--{name.replace('_', '-')}` must be a positive integer; found {v!r}")
        for name in ("lr", "gamma", "tau_start", "tau_end"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"`{name}` must be a positive finite number; found {v!r}")
        for name in ("soft_rank", "category_disjoint"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"`{name}` must be True or False; found {getattr(self, name)!r}")
        get_variant(self.variant)  # ValueError naming the choices
        if self.loss not in RANK_LOSSES:
            raise ValueError(f"`--loss` must be one of {', '.join(RANK_LOSSES)}; found `{self.loss}`")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"`--seed` must be an integer; found {self.seed!r}")
        if self.device not in ("cpu", "cuda") and not str(self.device).startswith("cuda:"):
            raise ValueError(f"`--device` must be cpu or cuda; found `{self.device}`")
        if str(self.device).startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("`--device` cuda: no CUDA device is available")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class TrainResult:
    """A trained router and its record.

    Attributes
    ----------
    router : Router
        Weights of the best validation epoch.
    meta : dict
        The JSON config written beside the weights (architecture, training
        settings, lambdas, ``tau_rho``, experts, targets' space and solver,
        fingerprint, history).
    history : list of dict
        One entry per epoch: mean losses, validation NDCG@10, seconds.
    """

    router: Router
    meta: dict
    history: list


def lr_schedule(step, total, warmup):
    """The learning-rate factor at ``step`` of ``total``: a linear warm-up (share ``warmup``), then a cosine to 0."""
    n_warm = max(1, int(round(warmup * total)))
    if step < n_warm:
        return (step + 1) / n_warm
    t = (step - n_warm) / max(1, total - n_warm)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, t)))


def _soft_state(step, total, cfg):
    """(weight factor, temperature) of the soft branch at ``step`` (weight 0: removed)."""
    end = cfg.soft_fraction * total
    if not cfg.soft_rank or cfg.lambdas.soft <= 0 or step >= end:
        return 0.0, cfg.tau_end
    t = step / end
    return 1.0 - t, cfg.tau_start * (cfg.tau_end / cfg.tau_start) ** t


def step_losses(router, b, cfg, soft_weight, tau):
    """Loss terms of one batch (Eq. 12-16); returns (total, dict of floats)."""
    out = router(b["raw"], b["text"], b["mask"])
    mask, iou = b["mask"], b["iou"]
    lam = cfg.lambdas
    terms = {}
    s_hard = fused_scores(b["G"], b["a"], out.rho, router.mixing(out))         # Eq. 12, 7-8 (analysis: p)
    s_raw = None
    if cfg.loss != "paper":
        with torch.no_grad():
            s_raw = fused_scores(b["G"], b["a"], torch.zeros_like(out.rho), router.mixing(out))
    rank = dict(gamma=cfg.gamma, form=cfg.loss, raw_scores=s_raw)
    terms["rank_hard"] = L.rank_loss(s_hard, iou, mask, **rank)
    total = lam.hard * terms["rank_hard"]
    if soft_weight > 0:
        p_tau = torch.softmax(out.z / tau, dim=-1)                            # Eq. 13
        s_soft = fused_scores(b["G"], b["a"], out.rho, p_tau)
        terms["rank_soft"] = L.rank_loss(s_soft, iou, mask, **rank)
        total = total + lam.soft * soft_weight * terms["rank_soft"]
    terms["distill"] = L.distill_loss(out.z, b["q_star"], b["rho_star"], mask)
    terms["rho"] = L.rho_loss(out.rho, b["rho_star"], mask)
    terms["prior"] = L.prior_loss(out.z_query, b["q_star"], b["rho_star"], iou, mask)
    terms["center"] = L.center_loss(out.dz, iou, mask)
    total = (total + lam.distill * terms["distill"] + lam.rho * terms["rho"]
             + lam.prior * terms["prior"] + lam.center * terms["center"])
    return total, {k: float(v.detach()) for k, v in terms.items()}


@torch.no_grad()
def route_pairs(router, data, *, batch_size=64, device="cpu", tau_rho=0.0):
    """Per pair (in ``data``'s pair order): the routing ``(q, rho)`` of :meth:`Router.routing`, float64.

    ``q`` [n_pairs, K] is the one-hot of the chosen expert (``mask``,
    ``shared``) or the soft preference (``analysis``); ``rho`` [n_pairs]
    the strength, set to 0 below ``tau_rho`` (default 0: no fallback).
    Fixed-size batches in sample order: the same inputs give the same numbers.
    """
    router.eval()
    n_pairs = int(data.pair_offsets[-1])
    K = len(router.config.experts)
    q_all = np.zeros((n_pairs, K), dtype=np.float64)
    rho_all = np.zeros(n_pairs, dtype=np.float64)
    for s0 in range(0, data.n, batch_size):
        which = np.arange(s0, min(s0 + batch_size, data.n))
        b = batch(data, which, device=device)
        q, r = router.routing(b, tau_rho=tau_rho)
        q, r = q.to(torch.float64).cpu().numpy(), r.to(torch.float64).cpu().numpy()
        for i, w in enumerate(which):
            p0, p1 = data.pair_offsets[w], data.pair_offsets[w + 1]
            q_all[p0:p1] = q[i, :p1 - p0]
            rho_all[p0:p1] = r[i, :p1 - p0]
    return q_all, rho_all


@torch.no_grad()
def route_split(router, data, *, batch_size=64, device="cpu"):
    """Per pair (in ``data``'s pair order): chosen expert (position in the router's experts) and rho.

    The chosen expert is ``argmax p`` (for the ``analysis`` router, the
    expert it prefers most; its scores mix them, see :func:`route_pairs`).
    """
    router.eval()
    n_pairs = int(data.pair_offsets[-1])
    expert = np.zeros(n_pairs, dtype=np.int64)
    rho = np.zeros(n_pairs, dtype=np.float64)
    # fixed-size batches in sample order: the same inputs give the same numbers
    for s0 in range(0, data.n, batch_size):
        which = np.arange(s0, min(s0 + batch_size, data.n))
        b = batch(data, which, device=device)
        out = router(b["raw"], b["text"], b["mask"])
        e = out.p.argmax(dim=-1).cpu().numpy()
        r = out.rho.to(torch.float64).cpu().numpy()
        for i, w in enumerate(which):
            p0, p1 = data.pair_offsets[w], data.pair_offsets[w + 1]
            expert[p0:p1] = e[i, :p1 - p0]
            rho[p0:p1] = r[i, :p1 - p0]
    return expert, rho


def hard_scores(data, expert, rho, tau_rho):
    """Float64 scores of the hard actions (Eq. 7-8), rho below ``tau_rho`` set to 0 (Raw)."""
    st = data.stats
    rows, _ = st.pairs_of(data.samples)
    rho = np.where(rho < tau_rho, 0.0, rho)
    k = st.K
    lam = np.zeros((rows.size, k + 1))
    lam[:, 0] = 1.0 - rho
    lam[np.arange(rows.size), data.cols[1:][expert]] = rho
    return score_of(st.gram[st.pair_candidate[rows]], st.a[rows], lam), st.iou[rows]


def action_scores(data, q, rho, tau_rho):
    """Float64 scores (Eq. 8) of the actions ``(1 - rho, rho q)``, rho below ``tau_rho`` set to 0 (Raw).

    ``q`` [n_pairs, K] mixes the router's experts (``data.cols[1:]``); for a
    one-hot ``q`` this is :func:`hard_scores` (the same numbers bit for bit).
    """
    st = data.stats
    rows, _ = st.pairs_of(data.samples)
    rho = np.where(rho < tau_rho, 0.0, rho)
    lam = np.zeros((rows.size, st.K + 1))
    lam[:, 0] = 1.0 - rho
    lam[:, data.cols[1:]] = rho[:, None] * q
    return score_of(st.gram[st.pair_candidate[rows]], st.a[rows], lam), st.iou[rows]


def routed_scores(router, data, tau_rho, *, device="cpu"):
    """Evaluated scores of ``router`` on ``data`` and its routing: (scores, iou, q, rho before the fallback).

    A ``soft`` variant mixes the experts by its preference (:func:`route_pairs`); the others take the argmax.
    """
    if router.config.behaviour.soft:
        q, rho = route_pairs(router, data, device=device)
        s, iou = action_scores(data, q, rho, tau_rho)
    else:
        expert, rho = route_split(router, data, device=device)
        s, iou = hard_scores(data, expert, rho, tau_rho)
        q = np.zeros((expert.size, len(router.config.experts)))
        q[np.arange(expert.size), expert] = 1.0
    return s, iou, q, rho


def _val_ndcg(data, q, rho, tau_rho):
    s, iou = action_scores(data, q, rho, tau_rho)
    return metrics.evaluate(s, iou, data.pair_offsets).metrics["ndcg@10"]


def calibrate_tau_rho(router, val, *, device="cpu", grid=TAU_GRID):
    """The Raw-fallback threshold chosen on ``val``: ``(tau_rho, {tau: val NDCG@10})``.

    Every ``tau`` of ``grid`` is scored on ``val`` (rho below it set to 0,
    Raw); the best wins, the smallest of equal bests. With
    :data:`RAW_EVERYWHERE` in the grid the winner is never below Raw on
    ``val`` (that entry's scores are Raw's, bit for bit).
    """
    _, _, q, rho = routed_scores(router, val, 0.0, device=device)
    scores = {t: _val_ndcg(val, q, rho, t) for t in grid}
    return max(grid, key=lambda t: (scores[t], -t)), scores


def _train_iv(stats, targets, val_split, cfg):
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"`config` must be a TrainConfig; found {type(cfg).__name__}")
    idx = check_targets(targets, stats)
    if cfg.category_disjoint:
        check_no_held_out(targets, stats, idx)
    if val_split not in ("val", "train", "test"):
        raise ValueError(f"`--val-split` must be val, train or test; found `{val_split}`")
    if val_split == "test":
        raise ValueError("`--val-split` test: the test split is never used for model selection")
    val = stats.select(val_split)
    if val.size == 0:
        raise ValueError(f"`--val-split` {val_split}: the cache has no `{val_split}` samples to validate on")
    cols = np.array([0] + [stats.experts.index(e) + 1 for e in stats.experts if e in targets.allowed], dtype=np.int64)
    if cols.size < 2:
        raise ValueError("`--targets`: its space allows no expert; nothing to route")
    return idx, val, cols


def _log_default(msg):
    print(msg, file=sys.stderr, flush=True)


def train_router(cache, targets, *, config: TrainConfig | None = None, val_split="val", progress=False,
                 log=_log_default, cache_path=None) -> TrainResult:
    """Train a router on the samples of ``targets``, validating on ``val_split``.

    Parameters
    ----------
    cache : path or Stats
        The v1 cache (or its statistics file, or loaded statistics) the
        targets were made from; the Raw and text features are read from the
        cache itself (``cache_path`` or the statistics' ``cache``).
    targets : path or Targets
        A targets file of this cache's **train** samples (``qmsr-oracle solve
        --split train --out``): ``rho*`` and ``q*`` (paper Eq. 11). One with
        val or test samples, or made from another cache or other experts, is
        refused with ``ValueError``.
    config : TrainConfig, optional
    val_split : str
        Split for early stopping and the ``tau_rho`` grid (never ``test``).
    progress : bool
        Progress bar over each epoch's batches (stderr, terminals only).
    log : callable or None
        Receives one line per epoch (losses, validation NDCG@10).

    Returns
    -------
    TrainResult

    Notes
    -----
    Torch runs on one thread throughout (:func:`~qmsr_oracle.router.model.one_thread`):
    the same seed gives the same weights bit for bit whatever the machine's cores.
    """
    with one_thread():
        return _train_router(cache, targets, config=config, val_split=val_split, progress=progress, log=log,
                             cache_path=cache_path)


def _train_router(cache, targets, *, config, val_split, progress, log, cache_path):
    cfg = config or TrainConfig()
    stats = cache if isinstance(cache, Stats) else load_stats(cache, progress=progress)
    if cache_path is None and not isinstance(cache, Stats):
        if file_format(cache) != STATS_FORMAT:
            cache_path = pathlib.Path(cache)
    tg = targets if isinstance(targets, Targets) else read_targets(targets)
    idx, val_rows, cols = _train_iv(stats, tg, val_split, cfg)
    log = log or (lambda msg: None)
    t_load = time.perf_counter()
    train = load_split(stats, idx, cols=cols, cache_path=cache_path, targets=tg)
    val = load_split(stats, val_rows, cols=cols, cache_path=cache_path)
    t_load = time.perf_counter() - t_load
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    experts = tuple(stats.experts[c - 1] for c in cols[1:])
    rcfg = RouterConfig(dim=int(train.raw.shape[1]), experts=experts, hidden=cfg.hidden, perspectives=cfg.perspectives,
                        variant=cfg.variant)
    router = Router(rcfg).to(device)
    opt = torch.optim.AdamW(router.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    steps_per_epoch = math.ceil(train.n / cfg.batch_size)
    total = steps_per_epoch * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_schedule(s, total, cfg.warmup))
    history, best, best_state, bad, step = [], -math.inf, None, 0, 0
    for epoch in range(1, cfg.epochs + 1):
        t0 = time.perf_counter()
        router.train()
        perm = torch.randperm(train.n, generator=gen).numpy()
        sums: dict = {}
        bar = progress_bar(total=steps_per_epoch, desc=f"epoch {epoch}", unit="batch", enable=progress)
        for s0 in range(0, train.n, cfg.batch_size):
            soft_w, tau = _soft_state(step, total, cfg)
            b = batch(train, perm[s0:s0 + cfg.batch_size], device=device)
            loss, terms = step_losses(router, b, cfg, soft_w, tau)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            for k, v in dict(terms, total=float(loss.detach())).items():
                sums[k] = sums.get(k, 0.0) + v
            bar.update(1)
        bar.close()
        _, _, q, rho = routed_scores(router, val, 0.0, device=device)
        ndcg = _val_ndcg(val, q, rho, 0.0)
        rec = {"epoch": epoch, **{k: v / steps_per_epoch for k, v in sums.items()}, "val_ndcg@10": ndcg,
               "soft_weight": soft_w, "tau": tau, "seconds": time.perf_counter() - t0}
        history.append(rec)
        improved = ndcg > best
        if improved:
            best, best_state, bad = ndcg, copy.deepcopy(router.state_dict()), 0
        else:
            bad += 1
        log(f"epoch {epoch}/{cfg.epochs}  loss {rec['total']:.4f} (rank hard {rec['rank_hard']:.4f}"
            + (f", soft {rec['rank_soft']:.4f}" if "rank_soft" in rec else "")
            + f", distill {rec['distill']:.4f}, rho {rec['rho']:.4f}, prior {rec['prior']:.4f}, "
              f"center {rec['center']:.4f})  val NDCG@10 {ndcg:.4f}{' *' if improved else ''}  {rec['seconds']:.1f} s")
        if bad >= cfg.patience:
            log(f"early stop: no improvement of val NDCG@10 for {cfg.patience} epochs")
            break
    router.load_state_dict(best_state)
    router.eval()
    # tau_rho on the validation split only (Sec. IV-A), smallest of equal bests; "Raw everywhere" included
    tau_rho, grid = calibrate_tau_rho(router, val, device=device)
    raw_wins = tau_rho == RAW_EVERYWHERE
    best_epoch = max(history, key=lambda r: (r["val_ndcg@10"], -r["epoch"]))["epoch"]
    log(f"best epoch {best_epoch} (val NDCG@10 {best:.4f}); tau_rho {tau_rho} (val NDCG@10 {grid[tau_rho]:.4f})")
    if raw_wins:
        routed = max((t for t in TAU_GRID if t != RAW_EVERYWHERE), key=lambda t: (grid[t], -t))
        print(f"Raw wins on {val_split}: the router keeps every candidate at Raw (tau_rho {RAW_EVERYWHERE:g}; "
              f"val NDCG@10 {grid[tau_rho]:.4f}, its best routing {grid[routed]:.4f} at tau_rho {routed})",
              file=sys.stderr, flush=True)
    meta = {
        "format": "qmsr-router", "version": 1,
        "architecture": rcfg.as_dict(),
        "experts": list(rcfg.experts),
        "cache_experts": list(stats.experts),
        "tau_rho": tau_rho,
        "raw_fallback": raw_wins,
        "tau_grid": {str(t): v for t, v in grid.items()},
        "lambdas": asdict(cfg.lambdas),
        "training": {k: v for k, v in cfg.as_dict().items() if k != "lambdas"},
        "variant": rcfg.variant,
        "targets": {"space": tg.space, "solver": tg.solver, "allowed": list(tg.allowed),
                    "n_samples": int(idx.size), "cache": str(tg.attrs.get("cache", "")),
                    "n_held_out": int(held_out_samples(stats, idx).sum())},
        "fingerprint": fingerprint(stats, idx),
        "val_split": val_split, "n_val": int(val_rows.size),
        "best_epoch": best_epoch, "val_ndcg@10": best,
        "epochs_run": len(history), "load_seconds": t_load,
        "history": history,
    }
    router.meta = meta
    return TrainResult(router=router, meta=meta, history=history)
