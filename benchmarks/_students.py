"""Small-budget student runs shared by the lambda search and the teacher study.

A *run* trains a router with :func:`qmsr_oracle.router.train_router` on the
first ``n_train`` samples of a targets file (in the file's order), validates
on the first ``n_val`` samples of the val split (early stopping and the
``tau_rho`` grid), and scores the trained router on the requested splits
with the hard actions of ``evaluate`` (Eq. 6-8). Each run is one seeded,
single-threaded process task, so its numbers do not depend on how many run
side by side (``--jobs``).

Training is deterministic bit for bit on CPU (tested in
``tests/test_router_train.py``), so a run whose training identity (the
training samples and their targets, the val samples, the whole training
configuration (epochs, seed, lambdas, gamma, ...), and the router code with its
defaults) was already trained can reuse that router: with
``runs_dir`` set, each trained router is stored there (safetensors + JSON,
:func:`~qmsr_oracle.router.save_router`) under the SHA-256 of that identity,
and found again by it. Only the training is reused; every split is scored
afresh.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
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


def with_val_subset(stats, n_val):
    """``stats`` with only the first ``n_val`` val samples labelled ``val`` (the rest ``val-unused``; None: all)."""
    if n_val is None:
        return stats
    val = stats.select("val")
    if n_val < 1:
        raise ValueError(f"`--n-val` must be at least 1; found {n_val}")
    if n_val >= val.size:
        return stats
    split = np.asarray(stats.split).astype(object)
    split[val[n_val:]] = "val-unused"
    return dataclasses.replace(stats, split=split.astype(str), _pair_candidate=[])


_CODE = ("model.py", "train.py", "losses.py", "scoring.py", "data.py", "_defaults.py")


def training_identity(stats, tg, *, epochs, seed, lambdas, extra=None) -> str:
    """SHA-256 of everything a trained router depends on (see the module docstring)."""
    from qmsr_oracle.router.data import fingerprint
    import qmsr_oracle.router as rpkg

    h = hashlib.sha256()
    h.update(fingerprint(stats, np.asarray(tg.index, dtype=np.int64)).encode())
    h.update(fingerprint(stats, stats.select("val")).encode())
    for x in (tg.rho, tg.q):
        h.update(np.ascontiguousarray(x).tobytes())
    h.update(json.dumps({"epochs": epochs, "seed": seed, "lambdas": lambdas, "space": tg.space,
                         "solver": tg.solver, "extra": extra}, sort_keys=True).encode())
    base = pathlib.Path(rpkg.__file__).parent
    for name in _CODE:
        h.update((base / name).read_bytes())
    return h.hexdigest()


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
    # the same routing without the Raw fallback (tau_rho = 0): what the router itself learnt
    s0, _ = hard_scores(data, expert, rho, 0.0)
    m["ndcg@10_tau0"] = metrics.evaluate(s0, iou, data.pair_offsets).metrics["ndcg@10"]
    kept = rho >= tau if tau > 0 else rho > 0
    use = np.bincount(expert[kept], minlength=len(experts))
    m["raw_share"] = float(1.0 - kept.mean())
    m["top_expert_share"] = float(use.max() / max(1, use.sum()))
    return m


def run_student(*, cache, stats, targets, n_train, epochs, seed, lambdas=None, threads=1, splits=("test",),
                tag=None, n_val=None, runs_dir=None) -> dict:
    """Train one student (or reuse its stored twin, see the module docstring) and score it.

    ``lambdas`` is a dict of :class:`~qmsr_oracle.router.LossWeights` fields
    overriding the defaults (``{"soft": 0}``: the hard branch alone, the
    paper's "Soft Rank: No"). Returns a JSON-able record.
    """
    import torch
    from dataclasses import asdict
    from qmsr_oracle.router import LossWeights, TrainConfig, load_router, save_router, train_router

    torch.set_num_threads(threads)
    st = with_val_subset(_stats(str(stats)), n_val)
    tg = subset_targets(_targets(str(targets)), n_train)
    lam = LossWeights(**(lambdas or {}))
    cfg = TrainConfig(epochs=epochs, patience=epochs, seed=seed, lambdas=lam)
    # the whole configuration (gamma, loss form, lr, ...), not only what the budget varies: a default
    # that changes (gamma 100 -> 10) is another identity, never a stored twin
    key = training_identity(st, tg, epochs=epochs, seed=seed, lambdas=asdict(lam),
                            extra={"config": asdict(cfg)})
    store = pathlib.Path(runs_dir) / key if runs_dir else None
    reused = store is not None and (store / "record.json").is_file()
    if reused:
        router = load_router(store)
        rec = json.loads((store / "record.json").read_text())
    else:
        t0 = time.perf_counter()
        res = train_router(st, tg, config=cfg, cache_path=pathlib.Path(cache), log=None)
        t_train = time.perf_counter() - t0
        router, meta = res.router, res.meta
        rec = {"space": tg.space, "solver": tg.solver, "seed": seed,
               "n_train": int(tg.index.size), "n_val": meta["n_val"], "epochs": epochs, "lambdas": meta["lambdas"],
               "best_epoch": meta["best_epoch"], "val_ndcg@10_tau0": meta["val_ndcg@10"],
               "tau_rho": meta["tau_rho"], "val_ndcg@10": meta["tau_grid"][str(meta["tau_rho"])],
               "history": [dict(h) for h in res.history], "seconds_train": t_train,
               "fingerprint": meta["fingerprint"], "identity": key}
        if store is not None:
            save_router(router, dict(meta, seconds=t_train), store)
            tmp = store / "record.json.tmp"
            tmp.write_text(json.dumps(rec, indent=1, default=float) + "\n")
            tmp.replace(store / "record.json")
    rec = dict(rec, tag=tag, targets=str(targets), reused=reused)
    t0 = time.perf_counter()
    for split in splits:
        rec[split] = _split_metrics(st, router, pathlib.Path(cache), split)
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
