"""Small-budget student runs shared by the lambda search and the teacher study.

A *run* trains a router with :func:`qmsr_oracle.router.train_router` on the
first ``n_train`` samples of a targets file (in the file's order), validates
on the whole val split, and scores the trained router on the requested
splits with the hard actions of ``evaluate`` (Eq. 6-8, ``tau_rho`` from the
val grid). Each run is one seeded, single-threaded process task, so its
numbers do not depend on how many run side by side (``--jobs``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
import statistics
import time

import numpy as np

__all__ = ["subset_targets", "run_student", "run_many", "seed_spread", "stats_path_of"]


def stats_path_of(cache, stats=None) -> pathlib.Path:
    """The statistics file of ``cache`` (``stats`` if given, else CACHE with ``.stats.h5``; the cache if absent)."""
    cache = pathlib.Path(cache)
    p = pathlib.Path(stats) if stats else cache.with_name(cache.name.removesuffix(".h5") + ".stats.h5")
    return p if p.is_file() else cache


@functools.lru_cache(maxsize=2)
def _stats(path: str):
    from qmsr_oracle import load_stats
    return load_stats(path)


@functools.lru_cache(maxsize=8)
def _targets(path: str):
    from qmsr_oracle import read_targets
    return read_targets(path)


def subset_targets(tg, n: int):
    """The first ``n`` samples of a :class:`~qmsr_oracle.targets.Targets` (all of it when ``n`` >= its size)."""
    m = int(tg.index.size)
    if n >= m:
        return tg
    if n < 1:
        raise ValueError(f"`--n-train` must be at least 1; found {n}")
    off = np.asarray(tg.offsets, dtype=np.int64)
    p1 = int(off[n])
    opt = lambda x: None if x is None else np.asarray(x)[:n]  # noqa: E731
    return dataclasses.replace(
        tg, index=np.asarray(tg.index)[:n], ndcg=np.asarray(tg.ndcg)[:n], bound=opt(tg.bound),
        certified=opt(tg.certified), offsets=off[:n + 1].copy(), weights=np.asarray(tg.weights)[:p1],
        rho=np.asarray(tg.rho)[:p1], q=np.asarray(tg.q)[:p1], score=np.asarray(tg.score)[:p1])


def _split_metrics(stats, router, cache, split):
    from qmsr_oracle import metrics
    from qmsr_oracle.router.data import load_split
    from qmsr_oracle.router.train import hard_scores, route_split

    experts = tuple(router.meta["experts"])
    cols = np.array([0] + [stats.experts.index(e) + 1 for e in experts], dtype=np.int64)
    data = load_split(stats, stats.select(split), cols=cols, cache_path=cache)
    expert, rho = route_split(router, data)
    tau = float(router.meta["tau_rho"])
    s, iou = hard_scores(data, expert, rho, tau)
    m = dict(metrics.evaluate(s, iou, data.pair_offsets).metrics)
    kept = rho >= tau if tau > 0 else rho > 0
    use = np.bincount(expert[kept], minlength=len(experts))
    m["raw_share"] = float(1.0 - kept.mean())
    m["top_expert_share"] = float(use.max() / max(1, use.sum()))
    return m


def run_student(*, cache, stats, targets, n_train, epochs, seed, lambdas=None, threads=1, splits=("test",),
                tag=None) -> dict:
    """Train one student and score it; returns a JSON-able record.

    ``lambdas`` is a dict of :class:`~qmsr_oracle.router.LossWeights` fields
    overriding the defaults (``{"soft": 0}``: the hard branch alone, the
    paper's "Soft Rank: No").
    """
    import torch
    from qmsr_oracle.router import LossWeights, TrainConfig, train_router

    torch.set_num_threads(threads)
    st = _stats(str(stats))
    tg = subset_targets(_targets(str(targets)), n_train)
    lam = LossWeights(**(lambdas or {}))
    cfg = TrainConfig(epochs=epochs, patience=epochs, seed=seed, lambdas=lam)
    t0 = time.perf_counter()
    res = train_router(st, tg, config=cfg, cache_path=pathlib.Path(cache), log=None)
    t_train = time.perf_counter() - t0
    meta = res.meta
    rec = {"tag": tag, "targets": str(targets), "space": tg.space, "solver": tg.solver, "seed": seed,
           "n_train": int(tg.index.size), "epochs": epochs, "lambdas": meta["lambdas"],
           "best_epoch": meta["best_epoch"], "val_ndcg@10_tau0": meta["val_ndcg@10"],
           "tau_rho": meta["tau_rho"], "val_ndcg@10": meta["tau_grid"][str(meta["tau_rho"])],
           "history": [{k: v for k, v in h.items()} for h in res.history],
           "seconds_train": t_train, "fingerprint": meta["fingerprint"]}
    t0 = time.perf_counter()
    for split in splits:
        rec[split] = _split_metrics(st, res.router, pathlib.Path(cache), split)
    rec["seconds_eval"] = time.perf_counter() - t0
    return rec


def run_many(tasks, *, jobs=1, verbose=True):
    """Run :func:`run_student` over ``tasks`` (dicts of its keyword arguments), ``jobs`` processes (joblib)."""
    from joblib import Parallel, delayed

    out = Parallel(n_jobs=jobs, backend="loky", verbose=10 if verbose else 0)(
        delayed(run_student)(**t) for t in tasks)
    return list(out)


def seed_spread(values) -> dict:
    """Mean, sample standard deviation (ddof 1) and range of per-seed values."""
    v = [float(x) for x in values]
    sd = statistics.stdev(v) if len(v) > 1 else math.nan
    return {"n": len(v), "mean": statistics.fmean(v), "sd": sd, "min": min(v), "max": max(v),
            "range": max(v) - min(v), "values": v}
