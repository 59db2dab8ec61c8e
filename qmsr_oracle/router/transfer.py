"""Routing transfer (paper Sec. IV-D, Table 3; issue 11 §3): a study of the analysis router.

Does the best routing of a mask depend on the mask and on the query? The
analysis router gives every candidate :math:`c` of a sample a soft expert
preference :math:`q_c` (on the simplex over the K experts) and a strength
:math:`\\rho_c \\in [0, 1]`; its score is Eq. 8 with the mixing weights
:math:`q_c`,

.. math::

    S_c(q, \\rho) = \\frac{a_c^\\top \\lambda}{\\sqrt{\\lambda^\\top G_c \\lambda}},
    \\qquad \\lambda = (1 - \\rho,\\ \\rho\\, q),

from the candidate's Gram :math:`G_c` and text dots :math:`a_c` (the
sufficient statistics; no D-dimensional feature). A *transfer event*
replaces a target candidate's parameters by a donor's, keeps the target's
own :math:`G_c, a_c` (its Raw and expert features), keeps every other
candidate's score, and re-ranks the target. Three parts are transferred:
``rho`` (:math:`S_c(q_c, \\rho_d)`), ``q`` (:math:`S_c(q_d, \\rho_c)`) and
``rho+q`` (:math:`S_c(q_d, \\rho_d)`).

Definitions, exactly
--------------------
* **Targets.** The positives of a sample are its candidates with IoU > 0;
  :math:`m` is the median of their IoUs (``numpy.median``: the mean of the
  two middle values for an even count). A *target* is a candidate with IoU
  strictly above :math:`m`. So candidates tied at the median are not
  targets, and a sample with a single positive, or whose positives all have
  the same IoU, has no target (nothing lies above its median); a sample
  with two positives has the better one as its target (when they differ).
* **Cross-mask.** For a target :math:`c` of sample :math:`s`, every other
  candidate :math:`d \\ne c` of the same sample is a donor, one event per
  (target, donor). Using every donor instead of a seeded draw of one makes
  the study deterministic without a seed; the mean over events is the
  expectation over a uniformly drawn donor.
* **Cross-query.** For a target :math:`c` of sample :math:`s` (image
  :math:`i`, query :math:`t`), every other analysed sample :math:`s'` of
  the same image with a different query (``samples/query`` differs) is a
  donor, one event per (target, donor sample): the donor parameters are the
  router's :math:`(q_c, \\rho_c)` for *the same mask* under the query of
  :math:`s'`, applied to the target's statistics under query :math:`t`.
* **Rank.** 1-based position by score, descending; equal scores rank the
  lower candidate index first (``metrics.ranking(ties="stable")``). The
  rank after a transfer is
  :math:`1 + \\#\\{j \\ne c : S_j > S'_c \\lor (S_j = S'_c \\land j < c)\\}`.
  ``delta_rank`` is the mean over events of rank after minus rank before
  (signed: a transfer that helps counts negative); ``top10_loss`` is the
  share of events whose target was in the top 10 before and is not after
  (denominator: all events).
* **Confidence intervals.** Image-grouped percentile bootstrap: the groups
  are the images that own at least one event; each replicate draws as many
  images as there are groups, uniformly with replacement
  (``numpy.random.default_rng(seed).integers(0, G, size=(B, G))``, one
  draw shared by the three parts and both statistics of a setting), takes
  every event of every drawn image (an image drawn twice counts twice) and
  computes the ratio mean; the interval is the 2.5 % and 97.5 %
  ``numpy.quantile`` (linear) of the B replicates. Rank changes and top-10
  losses are integers, so each replicate's sums are exact integers: the
  numbers do not depend on summation order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qmsr_oracle.router.variants import DEFAULT_VARIANT, VARIANTS
from solvers.intervals import score_of

__all__ = ["PARTS", "SETTINGS", "TOP_K", "TransferEvents", "TransferResult", "target_candidates",
           "soft_scores", "stable_ranks", "transfer_events", "cross_mask_events", "cross_query_events",
           "grouped_bootstrap", "summarise", "routing_transfer", "transfer_of_router", "TRANSFER_VARIANTS"]

#: The variants the study accepts: a soft preference q and a strength rho of each candidate's own (``analysis``).
TRANSFER_VARIANTS = tuple(v.name for v in VARIANTS.values() if v.soft and not v.per_sample)
PARTS = ("rho", "q", "rho+q")
SETTINGS = ("cross_mask", "cross_query")
TOP_K = 10
LEVEL = 0.95


def target_candidates(iou) -> np.ndarray:
    """Indices of the target candidates of one sample (IoU strictly above the median positive IoU).

    >>> target_candidates(np.array([0.0, 0.9, 0.5, 0.7, 0.0])).tolist()
    [1]
    >>> target_candidates(np.array([0.0, 0.6])).tolist()   # one positive: no target
    []
    """
    iou = np.asarray(iou, dtype=np.float64)
    pos = iou[iou > 0]
    if pos.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(iou > np.median(pos)).astype(np.int64)


def soft_scores(G, a, q, rho) -> np.ndarray:
    """Eq. 8 scores of the soft actions :math:`\\lambda = (1 - \\rho, \\rho q)` (float64, row-deterministic).

    ``G`` [N, K+1, K+1], ``a`` [N, K+1], ``q`` [N, K], ``rho`` [N]. Raises
    ``ValueError`` where the fused feature vanishes (no score).
    """
    q = np.asarray(q, dtype=np.float64)
    rho = np.asarray(rho, dtype=np.float64)
    lam = np.concatenate([(1.0 - rho)[:, None], rho[:, None] * q], axis=1)
    s = score_of(np.asarray(G, dtype=np.float64), np.asarray(a, dtype=np.float64), lam)
    if not np.all(np.isfinite(s)):
        r = int(np.flatnonzero(~np.isfinite(s))[0])
        raise ValueError(f"routing row {r}: the fused feature vanishes (rho {rho[r]:g}); it has no score")
    return s


def stable_ranks(scores) -> np.ndarray:
    """1-based ranks of one sample's scores, descending, lower index first on ties.

    >>> stable_ranks(np.array([0.2, 0.5, 0.2, 0.9])).tolist()
    [3, 2, 4, 1]
    """
    scores = np.asarray(scores, dtype=np.float64)
    order = np.lexsort((np.arange(scores.size), -scores))
    out = np.empty(scores.size, dtype=np.int64)
    out[order] = np.arange(1, scores.size + 1)
    return out


@dataclass(frozen=True, eq=False)
class TransferEvents:
    """Events of one sample (arrays over events).

    Attributes
    ----------
    target : ndarray int64
        Candidate index (within the sample) of each event's target.
    rank_before : ndarray int64
        The target's 1-based rank with its own parameters.
    delta : dict of str to ndarray int64
        Per part (``rho``, ``q``, ``rho+q``): rank after minus rank before.
    lost : dict of str to ndarray bool
        Per part: in the top 10 before and not after.
    rho_change : ndarray float64
        :math:`|\\rho_d - \\rho_c|`, how far the transferred strength is from the target's.
    q_change : ndarray float64
        Total variation :math:`\\tfrac12 \\lVert q_d - q_c \\rVert_1` between the preferences.
    """

    target: np.ndarray
    rank_before: np.ndarray
    delta: dict
    lost: dict
    rho_change: np.ndarray
    q_change: np.ndarray

    @property
    def n(self) -> int:
        return int(self.target.shape[0])

    @staticmethod
    def concat(parts) -> "TransferEvents":
        parts = list(parts)
        if not parts:
            z = np.zeros(0, dtype=np.int64)
            return TransferEvents(z, z, {p: z for p in PARTS}, {p: z.astype(bool) for p in PARTS},
                                  z.astype(float), z.astype(float))
        cat = np.concatenate
        return TransferEvents(cat([e.target for e in parts]), cat([e.rank_before for e in parts]),
                              {p: cat([e.delta[p] for e in parts]) for p in PARTS},
                              {p: cat([e.lost[p] for e in parts]) for p in PARTS},
                              cat([e.rho_change for e in parts]), cat([e.q_change for e in parts]))


def _rank_against(scores, target, new) -> np.ndarray:
    """1-based rank of candidate ``target[i]`` if its score were ``new[i]``, the others unchanged."""
    C = scores.shape[0]
    j = np.arange(C)
    s = scores[None, :]
    v = new[:, None]
    above = (s > v) | ((s == v) & (j[None, :] < target[:, None]))
    above[np.arange(target.size), target] = False
    return 1 + above.sum(axis=1).astype(np.int64)


def _events_iv(G, a, q, rho):
    G = np.asarray(G, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    rho = np.asarray(rho, dtype=np.float64)
    C = a.shape[0] if a.ndim == 2 else -1
    if a.ndim != 2 or G.shape != (C, a.shape[1], a.shape[1]):
        raise ValueError(f"`G` must be [C, K+1, K+1] and `a` [C, K+1]; found {G.shape} and {a.shape}")
    if q.shape != (C, a.shape[1] - 1):
        raise ValueError(f"`q` must have shape {(C, a.shape[1] - 1)}; found {q.shape}")
    if rho.shape != (C,):
        raise ValueError(f"`rho` must have shape {(C,)}; found {rho.shape}")
    for name, x in (("q", q), ("rho", rho)):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"`{name}` must be finite")
    if np.any(rho < 0) or np.any(rho > 1):
        raise ValueError("`rho` must lie in [0, 1]")
    if np.any(q < 0):
        raise ValueError("`q` must be non-negative (a distribution over the experts)")
    return G, a, q, rho


def transfer_events(G, a, q, rho, target, donor_q, donor_rho, *, scores=None) -> TransferEvents:
    """Events of one sample: target ``target[i]`` receives ``(donor_q[i], donor_rho[i])``.

    Parameters
    ----------
    G : [C, K+1, K+1], a : [C, K+1]
        The sample's statistics (its candidates' Grams, their dots with its text).
    q : [C, K], rho : [C]
        The router's parameters of the sample's candidates (their scores, and
        the target's own part that a one-part transfer keeps).
    target : int [N]
        Target candidate of each event.
    donor_q : [N, K], donor_rho : [N]
        The donor parameters of each event.
    scores : [C], optional
        The sample's scores ``soft_scores(G, a, q, rho)`` if already computed.
    """
    G, a, q, rho = _events_iv(G, a, q, rho)
    target = np.asarray(target, dtype=np.int64)
    donor_q = np.asarray(donor_q, dtype=np.float64).reshape(target.size, q.shape[1])
    donor_rho = np.asarray(donor_rho, dtype=np.float64).reshape(target.size)
    if scores is None:
        scores = soft_scores(G, a, q, rho)
    before = stable_ranks(scores)[target]
    Gt, at = G[target], a[target]
    new = {"rho": (q[target], donor_rho), "q": (donor_q, rho[target]), "rho+q": (donor_q, donor_rho)}
    delta, lost = {}, {}
    for part in PARTS:
        qq, rr = new[part]
        after = _rank_against(scores, target, soft_scores(Gt, at, qq, rr)) if target.size else before
        delta[part] = after - before
        lost[part] = (before <= TOP_K) & (after > TOP_K)
    return TransferEvents(target, before, delta, lost, np.abs(donor_rho - rho[target]),
                          0.5 * np.abs(donor_q - q[target]).sum(axis=1))


def cross_mask_events(G, a, q, rho, iou, *, scores=None) -> TransferEvents:
    """Cross-mask events of one sample: every target gets every other candidate's parameters."""
    G, a, q, rho = _events_iv(G, a, q, rho)
    C = rho.shape[0]
    tg = target_candidates(iou)
    t = np.repeat(tg, C - 1)
    d = (np.arange(C - 1)[None, :] + (np.arange(C - 1)[None, :] >= tg[:, None])).reshape(-1)  # all j != t
    return transfer_events(G, a, q, rho, t, q[d], rho[d], scores=scores)


def cross_query_events(G, a, q, rho, iou, donor_q, donor_rho, *, scores=None) -> TransferEvents:
    """Cross-query events of one sample and its donor samples of the same image.

    ``donor_q`` [C, K] and ``donor_rho`` [C] (or [n_donors, C, K] and
    [n_donors, C]) are the router's parameters of the same candidates (same
    order) under each donor's query; each target gets its own mask's
    parameters from each donor (events ordered by donor, then target).
    """
    G, a, q, rho = _events_iv(G, a, q, rho)
    donor_q = np.asarray(donor_q, dtype=np.float64)
    donor_rho = np.asarray(donor_rho, dtype=np.float64)
    if donor_q.shape == q.shape and donor_rho.shape == rho.shape:
        donor_q, donor_rho = donor_q[None], donor_rho[None]
    if donor_q.shape[1:] != q.shape or donor_rho.shape[1:] != rho.shape or donor_q.shape[0] != donor_rho.shape[0]:
        raise ValueError(f"the donor's routing must have the shapes {q.shape} and {rho.shape}; "
                         f"found {donor_q.shape} and {donor_rho.shape}")
    tg = target_candidates(iou)
    n = donor_q.shape[0]
    return transfer_events(G, a, q, rho, np.tile(tg, n), donor_q[:, tg].reshape(-1, q.shape[1]),
                           donor_rho[:, tg].reshape(-1), scores=scores)


def grouped_bootstrap(values, groups, *, n_boot=1000, seed=0, level=LEVEL) -> np.ndarray:
    """Image-grouped percentile bootstrap intervals of event means.

    Parameters
    ----------
    values : int array [N, M]
        M integer statistics per event (rank changes, 0/1 losses).
    groups : int array [N]
        Group (image) of each event.
    n_boot : int
        Replicates B.
    seed : int
        Seed of ``numpy.random.default_rng``; the draw
        ``integers(0, G, size=(B, G))`` picks the groups of every replicate
        (G = number of distinct groups, in sorted order).

    Returns
    -------
    ndarray float64 [M, 2]
        The ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of the
        replicate means (NaN when there is no event).

    Examples
    --------
    With one event per group it is the ordinary bootstrap of the events:

    >>> x = np.array([[0], [1], [5], [2]])
    >>> ci = grouped_bootstrap(x, np.arange(4), n_boot=200, seed=3)
    >>> idx = np.random.default_rng(3).integers(0, 4, size=(200, 4))
    >>> bool(np.all(ci[0] == np.quantile(x[:, 0][idx].mean(axis=1), [0.025, 0.975])))
    True
    """
    values = np.asarray(values)
    if values.ndim == 1:
        values = values[:, None]
    if not np.issubdtype(values.dtype, np.integer) and not np.issubdtype(values.dtype, np.bool_):
        raise TypeError(f"`values` must be integers (exact replicate sums); found dtype {values.dtype}")
    values = values.astype(np.int64)
    groups = np.asarray(groups)
    if groups.shape != values.shape[:1]:
        raise ValueError(f"`groups` must have shape {values.shape[:1]}; found {groups.shape}")
    if isinstance(n_boot, bool) or not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise ValueError(f"`--bootstrap` must be a positive integer; found {n_boot!r}")
    if not 0 < level < 1:
        raise ValueError(f"`level` must lie in (0, 1); found {level!r}")
    M = values.shape[1]
    if values.shape[0] == 0:
        return np.full((M, 2), np.nan)
    _, gid = np.unique(groups, return_inverse=True)
    n_groups = int(gid.max()) + 1
    sums = np.zeros((n_groups, M), dtype=np.int64)
    np.add.at(sums, gid, values)
    counts = np.bincount(gid, minlength=n_groups).astype(np.int64)
    rng = np.random.default_rng(seed)
    draw = rng.integers(0, n_groups, size=(n_boot, n_groups))
    q = [round((1 - level) / 2, 12), round((1 + level) / 2, 12)]    # 0.025, 0.975 exactly for 0.95
    means = np.empty((n_boot, M))
    for b0 in range(0, n_boot, 256):                       # bounded memory: [256, G] counts at a time
        blk = draw[b0:b0 + 256]
        w = np.zeros((blk.shape[0], n_groups), dtype=np.int64)
        np.add.at(w, (np.repeat(np.arange(blk.shape[0]), n_groups), blk.reshape(-1)), 1)
        means[b0:b0 + blk.shape[0]] = (w @ sums) / (w @ counts)[:, None]   # integer products: exact
    return np.quantile(means, q, axis=0).T


def summarise(events: TransferEvents, groups, *, n_boot=1000, seed=0) -> dict:
    """The JSON object of one setting: per part the means and their grouped intervals, events, groups."""
    groups = np.asarray(groups)
    cols = []
    for part in PARTS:
        cols += [events.delta[part], events.lost[part].astype(np.int64)]
    values = np.stack(cols, axis=1) if events.n else np.zeros((0, 2 * len(PARTS)), dtype=np.int64)
    ci = grouped_bootstrap(values, groups, n_boot=n_boot, seed=seed)
    out = {}
    for i, part in enumerate(PARTS):
        d, l = values[:, 2 * i], values[:, 2 * i + 1]
        out[part] = {"delta_rank": float(d.sum() / d.size) if d.size else math.nan,
                     "delta_rank_ci": [float(ci[2 * i, 0]), float(ci[2 * i, 1])],
                     "top10_loss": float(l.sum() / l.size) if l.size else math.nan,
                     "top10_loss_ci": [float(ci[2 * i + 1, 0]), float(ci[2 * i + 1, 1])]}
    out["events"] = events.n
    out["groups"] = int(np.unique(groups).size)
    # how different the transferred parameters are (optional keys, after the contract's)
    out["mean_rho_change"] = float(np.mean(events.rho_change)) if events.n else math.nan
    out["mean_q_change"] = float(np.mean(events.q_change)) if events.n else math.nan
    return out


@dataclass(frozen=True, eq=False)
class TransferResult:
    """Result of :func:`routing_transfer`.

    Attributes
    ----------
    settings : dict
        ``cross_mask`` and ``cross_query``: the JSON objects of :func:`summarise`.
    events : dict of str to TransferEvents
        Every event of each setting.
    event_sample : dict of str to ndarray
        Position (into ``samples``) of each event's target sample.
    n_samples, n_targets : int
        Samples analysed, and their target candidates.
    n_boot, seed : int
    """

    settings: dict
    events: dict
    event_sample: dict
    n_samples: int
    n_targets: int
    n_boot: int
    seed: int

    def as_json(self) -> dict:
        """``analyze transfer --json``: the contract keys first, then the counts."""
        out = {k: self.settings[k] for k in SETTINGS}
        out.update(n_samples=self.n_samples, n_targets=self.n_targets, bootstrap=self.n_boot, seed=self.seed,
                   level=LEVEL)
        return out


def routing_transfer(stats, samples, q, rho, *, cols=None, n_boot=1000, seed=0) -> TransferResult:
    """Table 3 from a router's per-candidate parameters.

    Parameters
    ----------
    stats : Stats
        Sufficient statistics holding ``samples``.
    samples : int array [n]
        Sample rows analysed (cross-query donors are taken among them).
    q : [n_pairs, K'], rho : [n_pairs]
        The router's parameters per pair, in ``stats.pairs_of(samples)`` order;
        ``q`` over the experts of statistics columns ``cols[1:]``.
    cols : int array [K'+1], optional
        Statistics columns of (Raw, the router's experts); default all.
    """
    samples = np.asarray(samples, dtype=np.int64)
    cols = np.arange(stats.K + 1) if cols is None else np.asarray(cols, dtype=np.int64)
    rows, offsets = stats.pairs_of(samples)
    q = np.asarray(q, dtype=np.float64)
    rho = np.asarray(rho, dtype=np.float64)
    if q.shape != (rows.size, cols.size - 1) or rho.shape != (rows.size,):
        raise ValueError(f"routing must be q [{rows.size}, {cols.size - 1}] and rho [{rows.size}] "
                         f"(one row per pair of the samples); found {q.shape} and {rho.shape}")
    cand = stats.pair_candidate[rows]
    image = stats.sample_image[samples]
    query = stats.sample_query[samples]
    by_image = {}
    for i, im in enumerate(image.tolist()):
        by_image.setdefault(im, []).append(i)
    mask_ev, query_ev, mask_of, query_of = [], [], [], []
    n_targets = 0
    for i in range(samples.size):
        p0, p1 = int(offsets[i]), int(offsets[i + 1])
        G = stats.gram[cand[p0:p1]][:, cols][:, :, cols]
        a = stats.a[rows[p0:p1]][:, cols]
        iou = stats.iou[rows[p0:p1]]
        qi, ri = q[p0:p1], rho[p0:p1]
        n_targets += target_candidates(iou).size
        scores = soft_scores(G, a, qi, ri)                  # once per sample: the other candidates' scores
        ev = cross_mask_events(G, a, qi, ri, iou, scores=scores)
        mask_ev.append(ev)
        mask_of.append(np.full(ev.n, i))
        donors = [j for j in by_image[int(image[i])] if j != i and query[j] != query[i]]
        if donors:
            dq = np.stack([q[offsets[j]:offsets[j + 1]] for j in donors])
            dr = np.stack([rho[offsets[j]:offsets[j + 1]] for j in donors])
            ev = cross_query_events(G, a, qi, ri, iou, dq, dr, scores=scores)
            query_ev.append(ev)
            query_of.append(np.full(ev.n, i))
    events = {"cross_mask": TransferEvents.concat(mask_ev), "cross_query": TransferEvents.concat(query_ev)}
    event_sample = {"cross_mask": np.concatenate(mask_of) if mask_of else np.zeros(0, np.int64),
                    "cross_query": np.concatenate(query_of) if query_of else np.zeros(0, np.int64)}
    settings = {k: summarise(events[k], image[event_sample[k]], n_boot=n_boot, seed=seed) for k in SETTINGS}
    return TransferResult(settings=settings, events=events, event_sample=event_sample, n_samples=int(samples.size),
                          n_targets=n_targets, n_boot=int(n_boot), seed=int(seed))


# ----------------------------------------------------------------------------
# from a trained router


def transfer_of_router(cache, router, *, split="test", n_boot=1000, seed=0, cache_path=None,
                       progress=False) -> TransferResult:
    """:func:`routing_transfer` of a trained analysis router on ``split`` of ``cache``.

    The router's per-candidate ``(q, rho)`` come from
    :func:`qmsr_oracle.router.train.route_pairs` (``Router.routing``): the soft
    preference :math:`q_c = \\operatorname{softmax}(z_c)` and the raw strength
    :math:`\\rho_c` (no Raw fall-back below ``tau_rho``: the analysis uses the
    continuous parameters it transfers). Only routers of a variant of
    :data:`TRANSFER_VARIANTS` (``analysis``: soft, one decision per candidate)
    are accepted (``ValueError`` otherwise).
    """
    # start-up cost: torch, only when the study runs (``analyze --help`` lists it through this module)
    from qmsr_oracle.router.evaluate import router_split
    from qmsr_oracle.router.io import load_router
    from qmsr_oracle.router.train import route_pairs

    if split not in ("test", "val", "train", "all"):
        raise ValueError(f"`--split` must be one of test, train, val, all; found `{split}`")
    if isinstance(n_boot, bool) or not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise ValueError(f"`--bootstrap` must be a positive integer; found {n_boot!r}")
    if not hasattr(router, "meta"):
        router = load_router(router)
    variant = getattr(router.config, "variant", DEFAULT_VARIANT)
    if variant not in TRANSFER_VARIANTS:
        raise ValueError(f"`--router` is a `{variant}` router; the transfer study needs the unrestricted analysis "
                         f"router (soft q and rho per candidate): `qmsr-oracle train --variant {TRANSFER_VARIANTS[0]}`")
    # every row (as `evaluate`): the router's data loader indexes the cache's own rows
    stats, samples, cols, data = router_split(router, cache, split, cache_path=cache_path, progress=progress)
    q, rho = route_pairs(router, data, tau_rho=0.0)     # raw strengths: no Raw fall-back in the analysis
    return routing_transfer(stats, samples, q, rho, cols=cols, n_boot=n_boot, seed=seed)
