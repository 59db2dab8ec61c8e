"""The reduction of a cache to its sufficient statistics, chunk by chunk (:func:`reduce_cache`)."""

from __future__ import annotations

import pathlib
import time
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from qmsr_oracle.cache import open_cache
from qmsr_oracle.execution import Execution, current, map_chunks
from qmsr_oracle.stats._identity import cache_identity, features_digest
from qmsr_oracle.stats._model import Stats, _split_iv, _Subset, _subset, _subset_index
from solvers import fused_gram
from solvers._jit import use_compiled
from solvers.reduction import BLOCK, slab_statistics
from solvers.ragged import ragged_rows

__all__ = ["read_slab", "reduce_slab", "reduce_images", "SLAB_CANDIDATES", "reduce_cache"]


def _ramped_chunks(offsets: np.ndarray, max_candidates: int, *, first: int = 256, growth: float = 1.25):
    """:func:`solvers.reduction.image_chunks` with slabs growing from ``first`` candidates by ``growth`` up to ``max_candidates``.

    The reader thread reads slab i + 1 while slab i is reduced, but nothing
    hides the first read of a chunk: a small first slab keeps that wait
    short, and since a slab's reduction takes about as long as reading one
    ``growth`` times larger, the reads stay ahead. (Slabs change no number.)
    """
    n = offsets.shape[0] - 1
    i, size = 0, float(min(first, max_candidates))
    while i < n:
        j = int(np.searchsorted(offsets, offsets[i] + int(size), side="right")) - 1
        j = max(j, i + 1)
        yield i, j
        i = j
        size = min(size * growth, float(max_candidates))


def _read_images(cache, images: np.ndarray):
    """Raw and expert features (as stored) of the candidates of ``images`` (sorted), one read per run of images."""
    offs = cache.candidate_offsets
    cuts = np.flatnonzero(np.diff(images) != 1) + 1
    parts = [cache.read_candidates(int(offs[run[0]]), int(offs[run[-1] + 1]), dtype=None)
             for run in np.split(images, cuts) if run.size]
    if not parts:
        return np.zeros((0, cache.D), np.float32), np.zeros((0, cache.K, cache.D), np.float32)
    if len(parts) == 1:
        return parts[0]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


@dataclass(frozen=True, eq=False)
class _Slab:
    """What :func:`read_slab` read: a slab's stored features and the texts of its samples."""

    images: np.ndarray
    samples: np.ndarray
    raw: np.ndarray
    experts: np.ndarray
    queries: np.ndarray
    text: np.ndarray | None


def _slab_iv(cache, images, samples):
    images = np.asarray(images, dtype=np.int64)
    samples = np.asarray(samples, dtype=np.int64)
    if images.ndim != 1 or np.any(np.diff(images) <= 0) or np.any((images < 0) | (images >= cache.n_images)):
        raise ValueError(f"`images` must be sorted unique image rows of {cache.path}")
    if samples.ndim != 1 or np.any((samples < 0) | (samples >= cache.n_samples)):
        raise ValueError(f"`samples` must be sample rows of {cache.path}")
    img = cache.sample_image[samples]
    pos = np.searchsorted(images, img)
    if np.any(pos >= images.size) or not np.array_equal(images[pos], img):
        raise ValueError("`samples`: every sample's image must be among `images`")
    return images, samples


def read_slab(cache, images, samples) -> _Slab:
    """Read (and validate) the features of ``images``' candidates and the texts of ``samples``' queries."""
    images, samples = _slab_iv(cache, images, samples)
    raw, experts = _read_images(cache, images)
    queries = np.unique(cache.sample_query[samples])
    text = cache.read_text(queries) if samples.size else None
    return _Slab(images, samples, raw, experts, queries, text)


def reduce_slab(cache, slab: _Slab, *, block: int = BLOCK, compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The statistics of a slab read by :func:`read_slab` (pure arithmetic: no file access).

    Returns ``(gram, a)``: ``gram`` [candidates of ``slab.images`` in the
    cache's order, K+1, K+1] and ``a`` [pairs of ``slab.samples``
    concatenated in the given sample order, K+1]: the kernel
    :func:`solvers.reduction.slab_statistics` on the slab's arrays
    (``compiled``: its fused compiled pass; False: its batched-BLAS
    reference, ``block`` candidates at a time; the same numbers, bit for bit,
    ``tests/test_fused_gram.py``). Every value depends on its own candidate
    and text only.
    """
    offs = cache.candidate_offsets
    samples = slab.samples
    image_start = np.concatenate([[0], np.cumsum(offs[slab.images + 1] - offs[slab.images])]).astype(np.int64)
    pair_counts = cache.iou_offsets[samples + 1] - cache.iou_offsets[samples]
    img = np.searchsorted(slab.images, cache.sample_image[samples])
    qpos = np.searchsorted(slab.queries, cache.sample_query[samples])
    return slab_statistics(slab.raw, slab.experts, slab.text, image_start, pair_counts, img, qpos, block=block,
                           compiled=compiled)


def reduce_images(cache, images, samples) -> tuple[np.ndarray, np.ndarray]:
    """Sufficient statistics of one slab of a cache: the kernel :func:`reduce_cache` runs per chunk.

    Parameters
    ----------
    cache : CacheReader
        An open v1 cache (:func:`qmsr_oracle.cache.open_cache`).
    images : array of int
        Sorted, unique image rows of the cache.
    samples : array of int
        Sample rows of the cache whose images are among ``images`` (any
        order; none is allowed).

    Returns
    -------
    gram : ndarray [n, K+1, K+1]
        The candidates of ``images``, in the cache's order (rows
        ``candidate_offsets[images[0]]...`` when ``images`` is a range).
    a : ndarray [n_pairs, K+1]
        The pairs of ``samples``, concatenated in the given order (sample
        s's rows are its ``iou_offsets[s+1] - iou_offsets[s]`` pairs).

    Every value depends only on its own candidate's (and text's) stored
    features, so any partition of the images into slabs gives the same
    numbers, bit for bit.
    """
    return reduce_slab(cache, read_slab(cache, images, samples))


#: Candidates per slab read ahead by :func:`_reduce_part`'s reader thread (the default of ``max_candidates``):
#: small enough that the first slab of a chunk, read before any reduction can overlap it, is a small part
#: of the chunk; the numbers do not depend on it.
SLAB_CANDIDATES = 4096


def _compiled_for(cache) -> bool:
    """Whether reductions of ``cache`` take the compiled pass (a speed choice: the same numbers)."""
    return use_compiled(None, "reduce", int(cache.n_candidates))  # the table of solvers/_jit.py


def _reduce_part(cache, images: np.ndarray, samples: np.ndarray, max_candidates: int | None = None, *,
                 compiled: bool | None = None):
    """The statistics of one chunk: :func:`reduce_images` slab by slab, the next slab read in a thread.

    ``images`` are sorted cache rows, ``samples`` cache sample rows whose
    images are among them (any order). Returns ``(gram, a, read_seconds,
    reduce_seconds)`` as :func:`reduce_images`. Slabs of at most
    ``max_candidates`` candidates (the memory bound; an image larger is
    alone) are read by one reader thread, one slab ahead of the reduction,
    which runs with one BLAS thread: the same threads whatever ``--jobs``,
    and the same numbers whatever the slabs (every value depends on its own
    candidate and text only). In a process whose compiled kernel is not
    loaded yet, slabs take the BLAS path until it is
    (:func:`solvers.fused_gram.load_kernel`): the same numbers again.
    """
    from concurrent.futures import ThreadPoolExecutor

    if compiled is None:
        compiled = _compiled_for(cache)
    if max_candidates is None:
        max_candidates = SLAB_CANDIDATES
    images = np.asarray(images, dtype=np.int64)
    samples = np.asarray(samples, dtype=np.int64)
    K1 = cache.K + 1
    _, cand_off = ragged_rows(cache.candidate_offsets, images)
    pair_count = cache.iou_offsets[samples + 1] - cache.iou_offsets[samples]
    pair_off = np.zeros(samples.size + 1, dtype=np.int64)
    np.cumsum(pair_count, out=pair_off[1:])
    gram = np.empty((int(cand_off[-1]), K1, K1), dtype=np.float64)
    a = np.empty((int(pair_off[-1]), K1), dtype=np.float64)
    local = np.searchsorted(images, cache.sample_image[samples]).astype(np.int64)
    by_image = np.argsort(local, kind="stable")
    local_sorted = local[by_image]
    slabs = list(_ramped_chunks(cand_off, max_candidates))

    def read(bounds):
        j0, j1 = bounds
        t0 = time.perf_counter()
        lo, hi = np.searchsorted(local_sorted, [j0, j1])
        pos = by_image[lo:hi]  # positions in `samples` of this slab's samples, sorted by image
        return bounds, pos, read_slab(cache, images[j0:j1], samples[pos]), time.perf_counter() - t0

    # a process's first compiled reduction: the kernel loads in a thread while the first slabs take the
    # batched-BLAS reference (the same numbers, bit for bit), so no slab waits for numba's start-up
    loaded = fused_gram.load_kernel() if compiled and slabs and not fused_gram.kernel_ready() else None
    t_read = t_reduce = 0.0
    with ThreadPoolExecutor(max_workers=1) as reader, threadpool_limits(limits=1, user_api="blas"):
        ahead = reader.submit(read, slabs[0]) if slabs else None
        for i in range(len(slabs)):
            (j0, j1), pos, slab, t = ahead.result()
            t_read += t
            ahead = reader.submit(read, slabs[i + 1]) if i + 1 < len(slabs) else None
            t0 = time.perf_counter()
            path = compiled and (loaded is None or loaded.is_set())
            gram[int(cand_off[j0]):int(cand_off[j1])], a_rows = reduce_slab(cache, slab, compiled=path)
            a[ragged_rows(pair_off, pos)[0]] = a_rows
            del slab
            t_reduce += time.perf_counter() - t0
    return gram, a, t_read, t_reduce


def _reduce_task(task: dict) -> dict:
    """One chunk of :func:`reduce_cache` in a worker: reads its own images from the cache file."""
    with open_cache(task["path"]) as cache:  # opened per task: no file is held open between tasks
        gram, a, t_read, t_reduce = _reduce_part(cache, task["images"], task["samples"], task["max_candidates"],
                                                 compiled=task.get("compiled"))
    return {"gram": gram, "a": a, "read": t_read, "reduce": t_reduce}


@dataclass(frozen=True, eq=False)
class _ReducePlan:
    """What a reduction runs: its subset, chunk plan and tasks (the same for :func:`reduce_cache` and :func:`reduce_to_file`)."""

    split: str
    identity: dict
    sub: _Subset
    plan: list
    chunk_rows: list
    tasks: list


def _plan_reduction(cache, path: pathlib.Path, split: str, chunk_size: int, max_candidates: int, journal) -> _ReducePlan:
    """The chunks of a reduction of ``cache`` for ``split``; ``journal`` (if any) is opened with its manifest."""
    from qmsr_oracle.execution import plan_chunks

    # the features digest (sampled rows and storage layouts) is recorded beside the identity: a statistics
    # file is reused only for the feature values it was reduced from (``docs/formats/statistics.md``)
    identity = dict(cache_identity(path), features=features_digest(path))
    if split == "all":
        # every row, in the cache's order: the subset's index is the cache's own (no row maps are built:
        # they would be as long as the candidates and the pairs, and the file records none for "all")
        sub = _Subset(np.arange(cache.n_samples, dtype=np.int64), np.arange(cache.n_images, dtype=np.int64), None,
                      cache.candidate_offsets, None, cache.iou_offsets, cache.sample_image)
    else:
        samples = np.flatnonzero(cache.split == split).astype(np.int64)
        if samples.size == 0:
            raise ValueError(f"`--split`: split '{split}' has no samples in {path}")
        sub = _subset(cache.candidate_offsets, cache.sample_image, cache.iou_offsets, samples)
    plan = plan_chunks(sub.images.size, chunk_size)
    if journal is not None:
        journal.open({"command": "reduce", "cache": str(path.resolve()), "cache_identity": identity,
                      "split": split, "chunk_size": chunk_size, "max_candidates": int(max_candidates),
                      "n_tasks": len(plan), "plan": plan})
    by_image = np.argsort(sub.sample_image, kind="stable")
    image_sorted = sub.sample_image[by_image]
    compiled = _compiled_for(cache)  # decided here: the workers get it with their task
    tasks, chunk_rows = [], []
    for j0, j1 in plan:
        lo, hi = np.searchsorted(image_sorted, [j0, j1])
        rows = by_image[lo:hi]  # the chunk's samples (rows of the subset), sorted by image
        chunk_rows.append(rows)
        tasks.append({"path": str(path.resolve()), "images": sub.images[j0:j1], "samples": sub.samples[rows],
                      "max_candidates": int(max_candidates), "compiled": compiled})
    return _ReducePlan(split, identity, sub, plan, chunk_rows, tasks)


def _run_reduction(rp: _ReducePlan, put_gram, put_a, *, execution, progress) -> dict:
    """Run the chunks of ``rp``, handing each chunk's rows to ``put_gram(c0, c1, gram)`` and ``put_a(pair_rows, a)``.

    Each result is dropped once handed over (:func:`qmsr_oracle.execution.map_chunks`'s
    ``sink``): the caller's process holds one chunk's statistics at a time.
    Returns the summed ``read`` and ``reduce`` seconds of the chunks and the wall time.
    """
    seconds = {"read": 0.0, "reduce": 0.0}
    sub = rp.sub

    def sink(i, res):
        j0, j1 = rp.plan[i]
        put_gram(int(sub.cand_offsets[j0]), int(sub.cand_offsets[j1]), res["gram"])
        put_a(ragged_rows(sub.iou_offsets, rp.chunk_rows[i])[0], res["a"])
        seconds["read"] += float(res["read"])
        seconds["reduce"] += float(res["reduce"])

    t_start = time.perf_counter()
    map_chunks(_reduce_task, rp.tasks, execution=execution, progress=progress, label="reduce", sink=sink)
    return {"read": seconds["read"], "reduce": seconds["reduce"], "reduce_wall": time.perf_counter() - t_start}


def _index_of(cache, rp: _ReducePlan, *, copy: bool = True) -> dict:
    """The index fields of :class:`Stats` of the reduction ``rp`` (``copy``: not views of the open cache's arrays).

    For ``"all"``, every text row is read first: each must be valid, also
    those no sample uses (the format's rule).
    """
    if rp.split == "all":
        unused = np.setdiff1d(np.arange(cache.n_queries), cache.sample_query)
        for r in range(0, unused.size, 4096):
            cache.read_text(unused[r:r + 4096])
        take = (lambda x: x.copy()) if copy else (lambda x: x)
        return dict(candidate_offsets=take(cache.candidate_offsets), sample_image=take(cache.sample_image),
                    sample_query=take(cache.sample_query), iou_offsets=take(cache.iou_offsets), iou=take(cache.iou),
                    split=take(cache.split), source=take(cache.source), query_labels=take(cache.query_labels))
    sub = rp.sub
    return _subset_index(sub, rp.split, cache.sample_query, cache.iou, cache.split, cache.source,
                         cache.query_labels, sub.samples, sub.images, sub.cand_rows)


def reduce_cache(path, *, split: str = "all", max_candidates: int = 4096, execution: Execution | None = None,
                 progress: bool = False) -> Stats:
    """Reduce a v1 cache to its sufficient statistics, chunk by chunk of images.

    Parameters
    ----------
    path : path-like
        A v1 feature cache.
    split : {"all", "test", "train", "val"}
        ``"all"``: every sample and image. A split: only its samples, and
        only the candidates of the images they use are read (the features
        of other images are neither read nor validated); the result holds
        that subset (``Stats.scope``), with the same numbers, bit for bit,
        as the full reduction's rows of it.
    max_candidates : int
        Memory bound: feature rows reduced at a time in a worker (a slab).
    execution : Execution or None
        The chunks (``execution.chunk_size`` images each) and how they run
        (:func:`qmsr_oracle.execution.map_chunks`: ``jobs`` loky workers or
        Dask; each worker reads its images from the file itself); None: the
        context's (:func:`qmsr_oracle.execution.current`). The numbers
        depend on none of it. Its ``journal`` (a
        :class:`~qmsr_oracle.execution.journal.Journal` or one of its parts)
        is opened here with the run's manifest (cache identity, split,
        chunk plan).

    In each chunk, one thread reads the next slab while the current one is
    reduced (:func:`_reduce_part`: :func:`read_slab`, :func:`reduce_slab`). An
    image shared by several queries is reduced once (its Gram), and its
    dot products with all its queries' texts come from one product. Every
    value depends only on its own candidate's (and text's) features
    (:func:`candidate_gram`, :func:`image_dots`), so a subset's numbers
    equal the full reduction's. Each chunk's rows are copied into the
    statistics as the chunk finishes, and the chunk's result dropped: the
    whole statistics are held once, not twice. :func:`reduce_to_file` writes
    them to a file without holding them at all (``reduce --out``).
    """
    split = _split_iv(split)
    ex = current() if execution is None else execution
    path = pathlib.Path(path)
    with open_cache(path) as cache:
        K = cache.K
        rp = _plan_reduction(cache, path, split, ex.chunk_size, max_candidates, ex.journal)
        gram = np.empty((int(rp.sub.cand_offsets[-1]), K + 1, K + 1), dtype=np.float64)
        a = np.empty((int(rp.sub.iou_offsets[-1]), K + 1), dtype=np.float64)

        def put_gram(c0, c1, values):
            gram[c0:c1] = values

        def put_a(rows, values):
            a[rows] = values

        timings = _run_reduction(rp, put_gram, put_a, execution=ex, progress=progress)
        index = _index_of(cache, rp)
        return Stats(experts=tuple(cache.experts), gram=gram, a=a, cache_path=path.resolve(), timings=timings,
                     cache_identity=rp.identity, **index)

