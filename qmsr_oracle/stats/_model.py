"""The statistics of a cache in memory: :class:`Stats` (per-candidate Gram, per-pair text dots, the index) and its splits."""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

import numpy as np

from solvers.ragged import ragged_rows

__all__ = ["SPLITS", "held_rows", "Stats"]


#: The ``split`` arguments: one split, or ``"all"`` (every sample).
SPLITS = ("test", "train", "val", "all")


def _split_iv(split, *, allow_none=False):
    if split is None and allow_none:
        return None
    if split not in SPLITS:
        raise ValueError(f"`--split` must be one of {', '.join(SPLITS)}; found `{split}`")
    return split


def held_rows(sample_index, n_samples: int, cache_samples) -> np.ndarray:
    """Rows holding the cache's samples ``cache_samples`` in statistics of ``sample_index`` (-1 where not held).

    ``sample_index``: the sorted cache row of each of the statistics' ``n_samples``
    samples, or None when they are every cache sample in order.
    """
    cache_samples = np.asarray(cache_samples, dtype=np.int64)
    if sample_index is None:
        return np.where((cache_samples >= 0) & (cache_samples < n_samples), cache_samples, -1)
    pos = np.searchsorted(sample_index, cache_samples)
    held = pos < sample_index.shape[0]
    held[held] = sample_index[pos[held]] == cache_samples[held]
    return np.where(held, pos, -1).astype(np.int64)


@dataclass(frozen=True)
class _Subset:
    """Rows of a set of samples and of the images they use, and their renumbered index.

    ``samples`` and ``images`` are sorted rows of the source; the subset's
    image j is ``images[j]``, its candidates are ``cand_rows`` (offsets
    ``cand_offsets``), its sample i is ``samples[i]`` with pairs
    ``pair_rows`` (offsets ``iou_offsets``) and image ``sample_image[i]``.
    """

    samples: np.ndarray
    images: np.ndarray
    cand_rows: np.ndarray
    cand_offsets: np.ndarray
    pair_rows: np.ndarray
    iou_offsets: np.ndarray
    sample_image: np.ndarray


def _subset(candidate_offsets, sample_image, iou_offsets, samples, images=None) -> _Subset:
    """The subset of ``samples`` (sorted unique rows) and ``images`` (default: the images they use)."""
    samples = np.asarray(samples, dtype=np.int64)
    images = np.unique(sample_image[samples]) if images is None else np.asarray(images, dtype=np.int64)
    cand_rows, cand_offsets = ragged_rows(candidate_offsets, images)
    pair_rows, pair_offsets = ragged_rows(iou_offsets, samples)
    local = np.searchsorted(images, sample_image[samples]).astype(np.int64)
    return _Subset(samples, images, cand_rows, cand_offsets, pair_rows, pair_offsets, local)


@dataclass(frozen=True, eq=False)
class Stats:
    """Sufficient statistics of the samples of a cache (float64).

    Attributes
    ----------
    experts : tuple of str
        The cache's K expert names, in its order.
    gram : ndarray [n_candidates, K+1, K+1]
        Gram matrix of each candidate's unit (Raw, expert...) features.
    a : ndarray [n_pairs, K+1]
        Dots of each pair's unit features with its sample's unit text feature.
    candidate_offsets, sample_image, sample_query, iou_offsets, iou, split,
    source, query_labels
        The cache's index datasets (see ``docs/formats/cache.md``); for
        statistics of a split, restricted to its samples and the images they
        use, renumbered (``sample_query`` and ``query_labels`` keep the
        cache's query rows).
    cache_path : pathlib.Path or None
        The cache the statistics were reduced from (for features).
    scope : str
        ``"all"`` (every sample of the cache) or the one split they hold;
        :meth:`select` refuses any other split.
    sample_index, image_index, candidate_index : ndarray of int64 or None
        The cache's row of each sample, image and candidate (None: the
        statistics hold every row, in the cache's order).
    cache_identity : dict or None
        The cache's ``size``, ``mtime_ns`` and ``fingerprint`` at reduction
        (:func:`cache_identity`; None in files written before it).
    backing : dict or None
        The statistics file these were read from (:func:`read_stats`):
        its absolute ``path``, ``size`` and ``mtime_ns`` when read, its
        ``n_samples`` and ``sample_index`` (the cache's row of each of its
        samples; None: all, in order). Chunked solves of these statistics then let each worker
        read its own rows from that file (:func:`read_rows`) instead of
        receiving them from the parent. None: computed in memory.
    """

    experts: tuple[str, ...]
    gram: np.ndarray
    a: np.ndarray
    candidate_offsets: np.ndarray
    sample_image: np.ndarray
    sample_query: np.ndarray
    iou_offsets: np.ndarray
    iou: np.ndarray
    split: np.ndarray
    source: np.ndarray
    query_labels: np.ndarray
    cache_path: pathlib.Path | None = None
    timings: dict = field(default_factory=dict, repr=False)
    _pair_candidate: list = field(default_factory=list, repr=False)
    scope: str = "all"
    sample_index: np.ndarray | None = None
    image_index: np.ndarray | None = None
    candidate_index: np.ndarray | None = None
    cache_identity: dict | None = None
    backing: dict | None = field(default=None, repr=False)

    @property
    def K(self) -> int:
        return len(self.experts)

    @property
    def n_samples(self) -> int:
        return int(self.sample_image.shape[0])

    @property
    def pair_candidate(self) -> np.ndarray:
        """Candidate row (into ``gram``) of every pair, int64 [n_pairs]."""
        if not self._pair_candidate:
            counts = np.diff(self.iou_offsets)
            start = self.candidate_offsets[self.sample_image]
            shift = np.repeat(start - self.iou_offsets[:-1], counts)
            self._pair_candidate.append(np.arange(self.iou.shape[0], dtype=np.int64) + shift)
        return self._pair_candidate[0]

    def covers(self, split: str) -> bool:
        """Whether these statistics hold every sample of ``split``."""
        return self.scope == "all" or split == self.scope

    def select(self, split: str) -> np.ndarray:
        """Sample rows of ``split`` (``"all"`` for every sample).

        Statistics of one split (``scope``) refuse every other split.
        """
        _split_iv(split)
        if not self.covers(split):
            raise _ScopeError(_scope_refusal(self.scope, split, self.cache_path and f"this Stats object (of {self.cache_path})"))
        if split == "all":
            return np.arange(self.n_samples, dtype=np.int64)
        return np.flatnonzero(self.split == split).astype(np.int64)

    def pairs_of(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pair rows of ``samples`` (concatenated in sample order) and their offsets."""
        return ragged_rows(self.iou_offsets, samples)

    def cache_samples(self, samples) -> np.ndarray:
        """The cache's sample rows of ``samples`` (rows of these statistics)."""
        samples = np.asarray(samples, dtype=np.int64)
        return samples.copy() if self.sample_index is None else self.sample_index[samples]

    def rows_of(self, cache_samples) -> np.ndarray:
        """Rows of these statistics holding the cache's samples ``cache_samples`` (-1 where not held).

        The inverse of :meth:`cache_samples` (a targets file records the
        cache's rows; statistics of one split hold them renumbered).
        """
        return held_rows(self.sample_index, self.n_samples, cache_samples)

    def restrict(self, split: str) -> "Stats":
        """These statistics restricted to ``split``: the same numbers, bit for bit, for fewer rows."""
        _split_iv(split)
        if not self.covers(split):
            raise _ScopeError(_scope_refusal(self.scope, split))
        if split == self.scope:
            return self
        sub = _subset(self.candidate_offsets, self.sample_image, self.iou_offsets, self.select(split))
        return Stats(experts=self.experts, gram=self.gram[sub.cand_rows], a=self.a[sub.pair_rows],
                     cache_path=self.cache_path, timings=dict(self.timings), cache_identity=self.cache_identity,
                     backing=self.backing,
                     **_subset_index(sub, split, self.sample_query, self.iou, self.split, self.source,
                                     self.query_labels, _compose(self.sample_index, sub.samples),
                                     _compose(self.image_index, sub.images),
                                     _compose(self.candidate_index, sub.cand_rows)))


def _compose(index, rows):
    return rows.copy() if index is None else index[rows]


def _subset_index(sub: _Subset, scope, sample_query, iou, split, source, query_labels,
                  sample_index, image_index, candidate_index) -> dict:
    """The index fields of :class:`Stats` for the subset ``sub`` of the given source arrays."""
    return dict(candidate_offsets=sub.cand_offsets, sample_image=sub.sample_image,
                sample_query=np.asarray(sample_query)[sub.samples], iou_offsets=sub.iou_offsets,
                iou=np.asarray(iou)[sub.pair_rows], split=np.asarray(split)[sub.samples],
                source=np.asarray(source)[sub.samples], query_labels=np.array(query_labels),
                scope=scope, sample_index=sample_index, image_index=image_index, candidate_index=candidate_index)


class _ScopeError(ValueError):
    """Statistics of one split asked for another (one line)."""


def _scope_refusal(scope, split, what=None) -> str:
    what = what or "this Stats object"
    return (f"`--split`: {what} holds split '{scope}' only (reduced with `--split {scope}`) and cannot "
            f"answer split '{split}'; pass the feature cache, or statistics of every sample")

