"""The generator: plan, images and queries of a synthetic cache, in memory or to a file.

:func:`iter_synth_chunks` is the pure generator; :func:`synth_stats` reduces
its chunks to sufficient statistics without a file and :func:`generate`
streams them to a v1 cache.

Determinism and streaming
-------------------------
Every random draw comes from a numpy ``Generator`` seeded by a child of
``SeedSequence(seed)`` with a fixed spawn key: ``(0, split, source)`` for the
plan of a (split, source) cell (how many objects each image has, which
labels), ``(1, split, source, j)`` for image ``j`` of that cell and ``(2,)``
for the world (directions of labels, experts and text). So the output does
not depend on how the stream is chunked, a cell's images do not depend on
the other cells (the ``paper-test`` preset is exactly the test split of
``paper``), and memory is bounded by one chunk of images.
"""

from __future__ import annotations

import pathlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from qmsr_oracle.synth.labels import _HELD_OUT_MASK, _LABEL_INDEX, _LABEL_WEIGHT, LABELS, SOURCE_LABELS, SOURCES, SPLITS
from qmsr_oracle.synth.model import (
    EXPERTS, GENERATOR_VERSION, GENERATOR_VERSIONS, _image, _make_world, _Model, _seed_rng, base_model,
)
from qmsr_oracle.synth.presets import Cell, _preset_iv, _split_mode_iv
from solvers._validate import check_int

__all__ = ["GENERATOR_VERSION", "GENERATOR_VERSIONS", "SynthChunk", "SynthQueries", "count_images", "generate",
           "iter_synth_chunks", "synth_queries", "synth_stats"]



# ----------------------------------------------------------------------------
# plan: objects and labels of every image (cheap, computed up front)
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _CellPlan:
    split_index: int
    source_index: int
    labels: list          # per image: int64 array of its objects' label indices


def _distinct_labels(rng, candidates: np.ndarray, counts: np.ndarray) -> list:
    """For each row, `counts[i]` distinct labels of `candidates`, weighted (Gumbel top-k)."""
    if candidates.size == 0:
        return [np.zeros(0, np.int64) for _ in counts]
    keys = np.log(_LABEL_WEIGHT[candidates])[None, :] + rng.gumbel(size=(len(counts), candidates.size))
    order = np.argsort(-keys, axis=1, kind="stable")
    return [candidates[order[i, :counts[i]]] for i in range(len(counts))]


def _plan_cell(cell: Cell, seed: int, model: _Model) -> _CellPlan:
    si, ci = SPLITS.index(cell.split), SOURCES.index(cell.source)
    if cell.n_samples == 0:
        return _CellPlan(si, ci, [])
    rng = _seed_rng(seed, 0, si, ci)
    src = np.array([_LABEL_INDEX[n] for n in SOURCE_LABELS[cell.source]], dtype=np.int64)
    held, seen = src[_HELD_OUT_MASK[src]], src[~_HELD_OUT_MASK[src]]
    p = np.asarray(model.objects_p, dtype=np.float64)
    k_max = min(len(p), src.size)
    p = p[:k_max] / p[:k_max].sum()
    draws = rng.choice(np.arange(1, k_max + 1), size=cell.n_samples, p=p)
    total = np.cumsum(draws)
    n_img = int(np.searchsorted(total, cell.n_samples) + 1)
    k = draws[:n_img].copy()
    k[-1] -= int(total[n_img - 1] - cell.n_samples)
    # which samples carry a held-out label: n_held_out of the slots that can
    caps = np.minimum(k, held.size)
    if caps.sum() < cell.n_held_out:
        raise ValueError(f"preset cell ({cell.split}, {cell.source}): {cell.n_held_out} held-out "
                         f"samples do not fit in {caps.sum()} held-out slots")
    pick = rng.choice(int(caps.sum()), size=cell.n_held_out, replace=False)
    h = np.bincount(np.searchsorted(np.cumsum(caps), pick, side="right"), minlength=n_img)
    if np.any(k - h > seen.size):
        raise ValueError(f"preset cell ({cell.split}, {cell.source}): an image needs more than "
                         f"{seen.size} distinct seen labels")
    lab_h = _distinct_labels(rng, held, h)
    lab_s = _distinct_labels(rng, seen, k - h)
    order = rng.random((n_img, k_max)).argsort(axis=1)
    labels = []
    for i in range(n_img):
        both = np.concatenate([lab_h[i], lab_s[i]])
        labels.append(both[order[i][order[i] < both.size]])
    return _CellPlan(si, ci, labels)



# ----------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SynthQueries:
    """The queries of a synthetic cache: one per label.

    Attributes
    ----------
    text : ndarray [n_queries, D]
        Text features in the preset's dtype (not unit length).
    labels : tuple of str
        :data:`LABELS`, the query of index q has label ``labels[q]``.
    """

    text: np.ndarray
    labels: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class SynthChunk:
    """A chunk of consecutive images of a synthetic cache, with their samples.

    Attributes
    ----------
    image_start : int
        Index (in the written cache) of the chunk's first image.
    image_ids : tuple of str
        ``"<split>/<source>/<index in cell>"`` per image.
    counts : ndarray of int64 [n_images]
        Candidates per image.
    raw : ndarray [n_candidates, D]
        Raw features of the candidates, image after image (preset dtype).
    experts : ndarray [n_candidates, K, D]
        Expert features, experts in :data:`EXPERTS` order.
    sample_image, sample_query : ndarray of int64 [n_samples]
        Image (cache index) and query of each sample.
    iou : ndarray of float32 [n_pairs]
        IoU lists of the samples, concatenated in sample order.
    iou_offsets : ndarray of int64 [n_samples + 1]
        Sample s owns ``iou[iou_offsets[s]:iou_offsets[s+1]]`` (chunk-local).
    split, source : ndarray of str [n_samples]
    queries : SynthQueries
        The (same) queries of the whole cache.
    visible_expert, visible_gain : ndarray [n_pairs] or None
        Generator version 2: per pair, the expert whose visible effect on the
        sample's label is the largest (int64) and that effect at full strength
        (float32, the change of the label's evidence; 0 where the mask shows
        none of it). None for version 1.
    """

    image_start: int
    image_ids: tuple[str, ...]
    counts: np.ndarray
    raw: np.ndarray
    experts: np.ndarray
    sample_image: np.ndarray
    sample_query: np.ndarray
    iou: np.ndarray
    iou_offsets: np.ndarray
    split: np.ndarray
    source: np.ndarray
    queries: SynthQueries = field(repr=False)
    visible_expert: np.ndarray | None = field(default=None, repr=False)
    visible_gain: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_images(self) -> int:
        return int(self.counts.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.sample_image.shape[0])


def synth_queries(preset, *, seed: int = 0, generator_version: int | None = None) -> SynthQueries:
    """The text features of the 59 queries of `preset` for `seed`."""
    preset, seed = _preset_iv(preset), _seed_iv(seed)
    world = _make_world(preset.dim, seed, preset.latent_model(generator_version))
    return SynthQueries(world.text.astype(preset.dtype), LABELS)


def iter_synth_chunks(preset, *, seed: int = 0, split_mode: str = "random", splits=None,
                      images_per_chunk: int = 64, model: _Model | None = None,
                      generator_version: int | None = None) -> Iterator[SynthChunk]:
    """Generate a synthetic cache in memory, chunk by chunk (the pure generator).

    Parameters
    ----------
    preset : str or Preset
        A name of :data:`PRESETS` or a :class:`Preset`.
    seed : int
        Root seed; the same seed gives the same arrays whatever the chunking.
    split_mode : {"random", "category-disjoint"}
        ``category-disjoint`` leaves out the train and val samples whose label
        is in :data:`HELD_OUT` (and images left without samples).
    splits : sequence of str, optional
        Generate only these splits (default: all). Images are indexed as if
        only these splits were written.
    images_per_chunk : int
        Generated images per chunk (memory: about ``84 * (K+1) * D * 4``
        bytes per image in flight). The arrays do not depend on it.
    model : optional
        Private: the latent model's parameters, for calibration studies
        (default: the calibrated ones).
    generator_version : int, optional
        One of :data:`GENERATOR_VERSIONS` (default :data:`GENERATOR_VERSION`):
        1 is the first calibration, every per-mask expert error invisible to a
        router; 2 makes part of it visible (:mod:`qmsr_oracle.synth.model`).

    Yields
    ------
    SynthChunk
        Consecutive images with their samples, in cache order: splits in
        :data:`SPLITS` order, then sources in :data:`SOURCES` order.
    """
    preset, seed, split_mode, splits, images_per_chunk = _iter_synth_chunks_iv(
        preset, seed, split_mode, splits, images_per_chunk)
    model = preset.latent_model(generator_version) if model is None else model
    world = _make_world(preset.dim, seed, model)
    queries = SynthQueries(world.text.astype(preset.dtype), LABELS)
    jobs = []  # (cell, cell plan, image index in cell, kept sample positions)
    for cell in preset.cells:
        if cell.split not in splits:
            continue
        plan = _plan_cell(cell, seed, model)
        drop = split_mode == "category-disjoint" and cell.split != "test"
        for j, labs in enumerate(plan.labels):
            keep = ~_HELD_OUT_MASK[labs] if drop else np.ones(labs.size, dtype=bool)
            if keep.any():
                jobs.append((cell, plan, j, keep))
    next_image = 0
    for start in range(0, len(jobs), images_per_chunk):
        batch = jobs[start:start + images_per_chunk]
        raws, experts, counts, ids = [], [], [], []
        s_img, s_q, ious, s_split, s_src, vis_e, vis_g = [], [], [], [], [], [], []
        side = model.version >= 2
        for b, (cell, plan, j, keep) in enumerate(batch):
            labs = plan.labels[j]
            rng = _seed_rng(seed, 1, plan.split_index, plan.source_index, j)
            if side:
                raw, exp, iou, (best, gain) = _image(world, labs, plan.source_index, rng, model, side=True)
            else:
                raw, exp, iou = _image(world, labs, plan.source_index, rng, model)
            raws.append(raw.astype(preset.dtype))
            experts.append(exp.astype(preset.dtype))
            counts.append(raw.shape[0])
            ids.append(f"{cell.split}/{cell.source}/{j:06d}")
            for o in np.flatnonzero(keep):
                s_img.append(next_image + b)
                s_q.append(int(labs[o]))
                ious.append(iou[o])
                if side:
                    vis_e.append(best[o])
                    vis_g.append(gain[o])
                s_split.append(cell.split)
                s_src.append(cell.source)
        counts = np.asarray(counts, dtype=np.int64)
        lengths = counts[np.asarray(s_img, dtype=np.int64) - next_image]
        iou_offsets = np.zeros(len(s_img) + 1, dtype=np.int64)
        np.cumsum(lengths, out=iou_offsets[1:])
        yield SynthChunk(
            image_start=next_image, image_ids=tuple(ids), counts=counts,
            raw=np.concatenate(raws), experts=np.concatenate(experts),
            sample_image=np.asarray(s_img, dtype=np.int64), sample_query=np.asarray(s_q, dtype=np.int64),
            iou=np.concatenate(ious).astype(np.float32), iou_offsets=iou_offsets,
            split=np.asarray(s_split, dtype=str), source=np.asarray(s_src, dtype=str), queries=queries,
            visible_expert=np.concatenate(vis_e).astype(np.int64) if side else None,
            visible_gain=np.concatenate(vis_g).astype(np.float32) if side else None)
        next_image += len(batch)


def count_images(preset, *, seed: int = 0, split_mode: str = "random", splits=None,
                 generator_version: int | None = None) -> int:
    """Number of images :func:`iter_synth_chunks` yields (from the plan, no generation)."""
    preset, seed, split_mode, splits, _ = _iter_synth_chunks_iv(preset, seed, split_mode, splits, 1)
    model = preset.latent_model(generator_version)
    n = 0
    for cell in preset.cells:
        if cell.split in splits:
            for labs in _plan_cell(cell, seed, model).labels:
                drop = split_mode == "category-disjoint" and cell.split != "test"
                n += bool((~_HELD_OUT_MASK[labs]).any() if drop else labs.size)
    return n


def _chunk_stats(chunk: SynthChunk):
    """Gram [n_cand, K+1, K+1] and per-pair dots [n_pairs, K+1] of a chunk, as `reduce_cache` computes them."""
    from solvers.reduction import TextRows, candidate_gram, image_dots, text_rows

    K = chunk.experts.shape[1]
    # the stored dtype first, exactly as the cache holds the features
    dtype = np.float16 if chunk.raw.dtype == np.float16 else np.float32
    gram, rows = candidate_gram(chunk.raw.astype(dtype, copy=False), chunk.experts.astype(dtype, copy=False))
    text = text_rows(chunk.queries.text.astype(dtype, copy=False))
    starts = np.concatenate([[0], np.cumsum(chunk.counts)])
    a = np.empty((chunk.iou.shape[0], K + 1), dtype=np.float64)
    # as reduce_cache does: one product per image with its samples' queries, in sample order
    by_image = np.argsort(chunk.sample_image, kind="stable")
    images = chunk.sample_image[by_image]
    for grp in np.split(by_image, np.flatnonzero(np.diff(images)) + 1):
        if grp.size == 0:
            continue
        i = chunk.sample_image[grp[0]] - chunk.image_start
        q = chunk.sample_query[grp]
        dots = image_dots(rows, starts[i], starts[i + 1], TextRows(text.t[q], text.norm[q], text.granule[q]))
        for j, s in enumerate(grp):
            a[chunk.iou_offsets[s]:chunk.iou_offsets[s + 1]] = dots[:, :, j]
    return gram, a


def synth_stats(preset, *, seed: int = 0, split_mode: str = "random", splits=None,
                images_per_chunk: int = 64, progress: bool = False, generator_version: int | None = None):
    """Sufficient statistics of a synthetic cache, computed in memory (no file).

    The same numbers as ``reduce_cache(generate(...))``: features are
    rounded to the preset's dtype, then reduced in float64 chunk by chunk, so
    memory holds only the statistics (``(K+1)^2`` floats per candidate and
    ``K+1`` per pair) and one chunk of features.

    Parameters
    ----------
    preset, seed, split_mode, splits, images_per_chunk, generator_version
        As in :func:`iter_synth_chunks`.
    progress : bool
        A tqdm bar (images) on stderr.

    Returns
    -------
    qmsr_oracle.Stats
        With ``cache_path=None``.
    """
    from qmsr_oracle._util.progress import progress_bar
    from qmsr_oracle.stats import Stats

    preset, seed, split_mode, splits, images_per_chunk = _iter_synth_chunks_iv(
        preset, seed, split_mode, splits, images_per_chunk)
    bar = progress_bar(total=count_images(preset, seed=seed, split_mode=split_mode, splits=splits,
                                          generator_version=generator_version),
                       desc=f"synth {preset.name}", unit="img", enable=progress)
    parts = {k: [] for k in ("gram", "a", "counts", "image", "query", "iou", "lengths", "split", "source")}
    try:
        for chunk in iter_synth_chunks(preset, seed=seed, split_mode=split_mode, splits=splits,
                                       images_per_chunk=images_per_chunk, generator_version=generator_version):
            gram, a = _chunk_stats(chunk)
            for key, value in [("gram", gram), ("a", a), ("counts", chunk.counts),
                               ("image", chunk.sample_image), ("query", chunk.sample_query),
                               ("iou", chunk.iou), ("lengths", np.diff(chunk.iou_offsets)),
                               ("split", chunk.split), ("source", chunk.source)]:
                parts[key].append(value)
            bar.update(chunk.n_images)
    finally:
        bar.close()
    K = len(EXPERTS)
    cat = lambda key, empty: np.concatenate(parts[key]) if parts[key] else empty  # noqa: E731
    offsets = lambda n: np.concatenate([[0], np.cumsum(n)]).astype(np.int64)  # noqa: E731
    return Stats(
        experts=EXPERTS,
        gram=cat("gram", np.zeros((0, K + 1, K + 1))),
        a=cat("a", np.zeros((0, K + 1))),
        candidate_offsets=offsets(cat("counts", np.zeros(0, np.int64))),
        sample_image=cat("image", np.zeros(0, np.int64)),
        sample_query=cat("query", np.zeros(0, np.int64)),
        iou_offsets=offsets(cat("lengths", np.zeros(0, np.int64))),
        iou=cat("iou", np.zeros(0, np.float32)),
        split=cat("split", np.zeros(0, dtype=str)),
        source=cat("source", np.zeros(0, dtype=str)),
        query_labels=np.array(LABELS, dtype=str),
        cache_path=None,
    )


def generate(preset, *, seed: int = 0, split_mode: str = "random", out, progress: bool = False,
             images_per_chunk: int = 64, generator_version: int | None = None,
             ground_truth: bool = True) -> pathlib.Path:
    """Generate a synthetic cache and stream it to an HDF5 file (v1 format).

    Parameters
    ----------
    preset : str or Preset
        A name of :data:`PRESETS` (``tiny``, ``small``, ``medium``,
        ``paper-test``, ``paper``) or a :class:`Preset`.
    seed : int
    split_mode : {"random", "category-disjoint"}
    out : str or os.PathLike
        Output file; written to a temporary file and renamed when complete.
    progress : bool
        Show a tqdm progress bar (images) on stderr.
    images_per_chunk : int
        Images generated and written at a time (bounds memory).
    generator_version : int, optional
        As in :func:`iter_synth_chunks`; the cache records it (root attribute
        ``generator_version``, with ``visible_share``).
    ground_truth : bool
        Version 2: also write the optional ``samples/visible_expert`` and
        ``samples/visible_gain`` (the visible part's best expert and its gain
        per pair; ``docs/formats/cache.md``).

    Returns
    -------
    pathlib.Path
        The written cache.
    """
    from qmsr_oracle.cache import CacheWriter
    from qmsr_oracle._util.progress import progress_bar

    preset, seed, split_mode, _, images_per_chunk = _iter_synth_chunks_iv(
        preset, seed, split_mode, None, images_per_chunk)
    out = _out_iv(out)
    model = preset.latent_model(generator_version)
    total = count_images(preset, seed=seed, split_mode=split_mode, generator_version=generator_version)
    bar = progress_bar(total=total, desc=f"synth {preset.name}", unit="img", enable=progress)
    try:
        with CacheWriter(out, experts=EXPERTS, dim=preset.dim, dtype=preset.dtype) as writer:
            writer.set_attributes(generator_version=int(model.version),
                                  visible_share=float(model.visible_share))
            queries = synth_queries(preset, seed=seed, generator_version=generator_version)
            writer.add_queries(queries.text, queries.labels)
            for chunk in iter_synth_chunks(preset, seed=seed, split_mode=split_mode,
                                           images_per_chunk=images_per_chunk, model=model):
                writer.add_images(chunk.raw, chunk.experts, chunk.counts, image_ids=chunk.image_ids)
                side = ground_truth and chunk.visible_expert is not None
                writer.add_samples(chunk.sample_image, chunk.sample_query, chunk.iou,
                                   split=chunk.split, source=chunk.source,
                                   visible_expert=chunk.visible_expert if side else None,
                                   visible_gain=chunk.visible_gain if side else None)
                bar.update(chunk.n_images)
            path = writer.close()
    finally:
        bar.close()
    return path



# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------


def _seed_iv(seed) -> int:
    return check_int(seed, "seed", low=0)


def _iter_synth_chunks_iv(preset, seed, split_mode, splits, images_per_chunk):
    preset = _preset_iv(preset)
    seed = _seed_iv(seed)
    split_mode = _split_mode_iv(split_mode)
    if splits is None:
        splits = SPLITS
    else:
        if isinstance(splits, str):
            splits = (splits,)
        splits = tuple(splits)
        for s in splits:
            if s not in SPLITS:
                raise ValueError(f"`splits`: unknown split {s!r}; choose from {', '.join(SPLITS)}")
    images_per_chunk = check_int(images_per_chunk, "images_per_chunk", low=1)
    return preset, seed, split_mode, splits, images_per_chunk


def _out_iv(out) -> pathlib.Path:
    if out is None:
        raise TypeError("`out` is required: the path of the cache to write")
    path = pathlib.Path(out)
    if path.is_dir():
        raise ValueError(f"`out` must be a file path, found the folder `{path}`")
    return path
