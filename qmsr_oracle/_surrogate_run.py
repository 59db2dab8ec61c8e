"""Run the surrogate kernel (``solvers.surrogate``) over ragged samples.

Samples are sorted by candidate count and padded in groups of similar
length, so padding stays small; each group gets its own seed, spawned from
the run's seed, so the result does not depend on ``n_jobs``.
"""

from __future__ import annotations

import numpy as np

from qmsr_oracle._progress import progress_bar
from solvers.intervals import score_of
from solvers.surrogate import solve_surrogate

__all__ = ["run_surrogate"]

GROUP = 512


def run_surrogate(space, G, a, iou, offsets, *, rng=None, progress=False, device="cpu", **options):
    import torch

    threads = torch.get_num_threads()
    if device == "cpu":
        # many small element-wise ops: one thread is faster than two on a shared 2-core machine
        torch.set_num_threads(1)
    try:
        return _run(space, G, a, iou, offsets, rng=rng, progress=progress, device=device, **options)
    finally:
        torch.set_num_threads(threads)


def _run(space, G, a, iou, offsets, *, rng, progress, device, **options):
    n = offsets.size - 1
    K1 = a.shape[1]
    counts = np.diff(offsets)
    order = np.argsort(counts, kind="stable")
    weights = np.zeros((a.shape[0], K1 - 1))
    seeds = np.random.SeedSequence(0 if rng is None else int(rng)).spawn(max(1, -(-n // GROUP)))
    bar = progress_bar(total=n, desc=f"surrogate {space.name}", unit="sample", enable=progress)
    for g, start in enumerate(range(0, n, GROUP)):
        idx = order[start:start + GROUP]
        c = int(counts[idx].max()) if idx.size else 0
        if c == 0:
            bar.update(idx.size)
            continue
        b = idx.size
        Gp = np.tile(np.eye(K1), (b, c, 1, 1))
        ap = np.zeros((b, c, K1))
        yp = np.zeros((b, c))
        mask = np.zeros((b, c), dtype=bool)
        for j, s in enumerate(idx):
            r0, r1 = offsets[s], offsets[s + 1]
            m = r1 - r0
            Gp[j, :m], ap[j, :m], yp[j, :m], mask[j, :m] = G[r0:r1], a[r0:r1], iou[r0:r1], True
        res = solve_surrogate(Gp, ap, yp, mask, space=space.kind,
                              allowed=space.vertex_mask, rng=np.random.default_rng(seeds[g]), device=device, **options)
        for j, s in enumerate(idx):
            r0, r1 = offsets[s], offsets[s + 1]
            weights[r0:r1] = res.solution[j, :r1 - r0]
        bar.update(b)
    bar.close()
    weights[weights < 0] = 0.0
    lam = np.concatenate([(1.0 - weights.sum(axis=1))[:, None], weights], axis=1)
    scores = score_of(G, a, lam)
    return dict(weights=weights, scores=scores, bound=None, margin=None, n_tight=0, degenerate=np.zeros(n, dtype=bool))
