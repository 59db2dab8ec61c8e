"""The paper's surrogate oracle (LambdaNDCG@10, Eq. 15) over groups of samples, seeded per group."""

from __future__ import annotations

import contextlib

import time

import numpy as np

from qmsr_oracle.spaces import KINDS
from qmsr_oracle.oracle._result import _tick
from solvers.intervals import score_of
from solvers.ragged import ragged_rows

__all__ = ["GROUP", "run_surrogate", "surrogate_groups", "group_seed", "solve_group", "run_surrogate_groups"]


def _solve_surrogate(space, G, a, iou, offsets, *, timings, rng=None, progress=False, **options):

    t0 = time.perf_counter()
    out = run_surrogate(space, G, a, iou, offsets, rng=rng, progress=progress, **options)
    _tick(timings, "search", t0)
    return out


GROUP = 512


@contextlib.contextmanager
def one_torch_thread(device="cpu"):
    """Torch on one intra-op thread inside (on the CPU), restored after.

    The surrogate's many small element-wise ops run faster on one thread than on two on a shared
    2-core machine, and its kernels take one path whatever the machine's thread count (the same
    bits on every machine).
    """
    import torch  # start-up: torch loads with the first surrogate solve only

    threads = torch.get_num_threads()
    if device == "cpu":
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def run_surrogate(space, G, a, iou, offsets, *, rng=None, progress=False, device="cpu", **options):
    with one_torch_thread(device):
        return _run(space, G, a, iou, offsets, rng=rng, progress=progress, device=device, **options)


def surrogate_groups(counts: np.ndarray) -> list[np.ndarray]:
    """The run's groups: positions of its samples sorted by candidate count, ``GROUP`` at a time.

    Group ``g`` is solved with the seed ``SeedSequence(seed).spawn(n_groups)[g]``
    (:func:`group_seed`): a sample's result depends on its group and the run's
    seed only, so any chunking of whole groups gives the same numbers.
    """
    counts = np.asarray(counts)
    order = np.argsort(counts, kind="stable")
    return [order[s:s + GROUP] for s in range(0, counts.size, GROUP)]


def group_seed(seed, g: int) -> np.random.SeedSequence:
    """The seed of group ``g``: ``SeedSequence(seed).spawn(n)[g]`` for any ``n > g``."""
    return np.random.SeedSequence(0 if seed is None else int(seed), spawn_key=(int(g),))


def solve_group(space, G, a, iou, offsets, idx, seed_seq, *, device="cpu", **options) -> np.ndarray:
    """Surrogate weights [rows of ``idx``'s samples, K] of one group (sample positions ``idx``, in its order).

    Returns the weights of the pairs of ``idx``'s samples, concatenated in
    the order of ``idx`` (unclipped, as the kernel returns them).
    """
    from solvers.surrogate import solve_surrogate  # torch: loaded by the first surrogate solve only

    K1 = a.shape[1]
    counts = np.diff(offsets)
    c = int(counts[idx].max()) if idx.size else 0
    if c == 0:
        return np.zeros((0, K1 - 1))
    b = idx.size
    Gp = np.tile(np.eye(K1), (b, c, 1, 1))
    ap = np.zeros((b, c, K1))
    yp = np.zeros((b, c))
    mask = np.zeros((b, c), dtype=bool)
    for j, s in enumerate(idx):
        r0, r1 = offsets[s], offsets[s + 1]
        m = r1 - r0
        Gp[j, :m], ap[j, :m], yp[j, :m], mask[j, :m] = G[r0:r1], a[r0:r1], iou[r0:r1], True
    # the history's loss is not used here: not computing it saves a softplus per pair and step
    res = solve_surrogate(Gp, ap, yp, mask, space=KINDS[space.kind].surrogate, allowed=space.vertex_mask,
                          rng=np.random.default_rng(seed_seq), device=device, **{"track_loss": False, **options})
    return np.concatenate([res.solution[j, :counts[s]] for j, s in enumerate(idx)], axis=0)


def _run(space, G, a, iou, offsets, *, rng, progress, device, **options):
    n = offsets.size - 1
    K1 = a.shape[1]
    counts = np.diff(offsets)
    weights = np.zeros((a.shape[0], K1 - 1))
    from qmsr_oracle._util.progress import progress_bar  # tqdm: not loaded by `import qmsr_oracle.oracle`

    bar = progress_bar(total=n, desc=f"surrogate {space.name}", unit="sample", enable=progress)
    for g, idx in enumerate(surrogate_groups(counts)):
        w = solve_group(space, G, a, iou, offsets, idx, group_seed(rng, g), device=device, **options)
        if w.shape[0]:
            weights[ragged_rows(offsets, idx)[0]] = w
        bar.update(idx.size)
    bar.close()
    return _finish(G, a, weights, n)


def run_surrogate_groups(space, G, a, iou, offsets, groups, seed, *, device="cpu", **options) -> np.ndarray:
    """Weights [pairs, K] of the samples of ``groups`` (``[(g, positions)]``: groups of a run seeded ``seed``).

    The numbers of those groups in :func:`run_surrogate` over the whole run,
    bit for bit (each group is seeded by its index ``g`` in the run).
    """
    weights = np.zeros((a.shape[0], a.shape[1] - 1))
    for g, idx in groups:
        idx = np.asarray(idx, dtype=np.int64)
        w = solve_group(space, G, a, iou, offsets, idx, group_seed(seed, g), device=device, **options)
        if w.shape[0]:
            weights[ragged_rows(offsets, idx)[0]] = w
    return weights


def _finish(G, a, weights, n):
    weights[weights < 0] = 0.0
    lam = np.concatenate([(1.0 - weights.sum(axis=1))[:, None], weights], axis=1)
    scores = score_of(G, a, lam)
    return dict(weights=weights, scores=scores, bound=None, margin=None, n_tight=0, degenerate=np.zeros(n, dtype=bool))

