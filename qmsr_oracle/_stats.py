"""Sufficient statistics of a feature cache.

Every routing action of a candidate is a convex combination
``lam = (1 - sum W, W)`` of its K+1 unit features (index 0 = Raw). Its
retrieval score (paper Eq. 7-10) is

.. math::

    \\cos(F_c, T) = \\frac{a_c^\\top \\lambda}{\\sqrt{\\lambda^\\top G_c \\lambda}},
    \\qquad G_c = V_c V_c^\\top,\\quad a_c = V_c \\hat T,

with :math:`V_c` the (K+1) x D matrix of unit features. So the
(K+1) x (K+1) Gram ``G`` per candidate (it depends only on the image) and
the K+1 dot products ``a`` per (sample, candidate) pair are all the oracle
needs: no D-dimensional work after this reduction. Both are computed from
the stored values, ``G_ij = <v_i, v_j> / (|v_i| |v_j|)`` and ``a_i = <v_i,
t> / (|v_i| |t|)``, every dot product with the bits of the fixed-order sum
(:mod:`solvers.rowsum`), by batched BLAS where that sum is provably exact
(:mod:`solvers.exact_dots`, ``docs/exact-dots.md``).

The kernel per slab of images is :func:`reduce_images` (``cache``, sorted
image rows, sample rows of those images). :func:`reduce_cache` cuts the
images into fixed chunks (``--chunk-size``) run by worker processes
(:mod:`qmsr_oracle._chunks`); each chunk is reduced slab by slab, the next
slab read in a thread while the current one is reduced (:func:`_reduce_part`).

Statistics of a split (``reduce_cache(path, split="test")``, ``reduce
--split test``) hold only that split's samples and the images they use,
renumbered in the cache's order: every array below covers the subset, and
``sample_index`` / ``image_index`` / ``candidate_index`` map its rows back to
the cache's (a targets file records the cache's sample rows). Nothing else
of the cache is read: a test-split reduction reads only the candidates of
the test images.

Statistics file (HDF5, written by :func:`write_stats`): root attributes
``format = "qmsr-stats"``, ``version = 1``, ``experts``, ``cache`` (absolute
path of the cache it was reduced from, where the unit Raw and text features
for the router stay reachable), ``split`` (``"all"``: every sample; a split
name: that split only, refused for any other), and the cache's identity
``cache_size``, ``cache_mtime_ns`` and ``cache_fingerprint``
(:func:`cache_identity`); datasets ``stats/gram`` float64
[n_candidates, K+1, K+1], ``stats/a`` float64 [n_pairs, K+1], copies of the
cache's index datasets (``images/candidate_offsets``, ``samples/image``,
``samples/query``, ``samples/iou_offsets``, ``samples/iou``,
``samples/split``, ``samples/source``, ``queries/label``), restricted and
renumbered for a split, and then ``samples/cache_index``,
``images/cache_index``, ``candidates/cache_index`` (the cache's rows). Files
written before the split and identity attributes hold every sample.

A statistics file ``X.stats.h5`` beside a cache ``X.h5`` is used in place
of a reduction when it was made from that very cache (same size,
modification time and fingerprint); a stale one is rebuilt, with a one-line
notice (:func:`load_stats`).
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import sys
import time
from dataclasses import dataclass, field

import h5py
import numpy as np
from threadpoolctl import threadpool_limits

from solvers.ragged import ragged_rows
from qmsr_oracle.cache import CacheError, open_cache
from solvers.exact_dots import _certify, certify_vectors, dtype_granule, exact_dots, exact_gram, upper_gram
from solvers.rowsum import row_dots

__all__ = ["ragged_rows", "Stats", "reduce_cache", "write_stats", "read_stats", "load_stats",
           "candidate_gram", "image_dots", "text_rows", "CandidateRows", "TextRows", "read_slab", "reduce_slab",
           "reduce_images", "reduce_to_file", "cache_identity", "sibling_stats", "stale_reason", "SPLITS"]

STATS_FORMAT = "qmsr-stats"
STATS_VERSION = 1
#: How the statistics were computed. A sibling statistics file made by another reduction is rebuilt
#: (one-line notice): the exact-dot reduction (``docs/exact-dots.md``) computes the text cosines as
#: ``dot(v, t) / (|v| |t|)`` from the stored vectors, which differs in the last bit from the earlier
#: fixed-order sum over unit vectors, so an old file would not give a fresh reduction's bits.
REDUCTION = "exact-dots-1"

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
        The cache's index datasets (see ``docs/cache-format.md``); for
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


@dataclass(frozen=True, eq=False)
class CandidateRows:
    """The float64 features of a slab of candidates and what :func:`image_dots` needs of them.

    ``v`` [n, K+1, D] (stored values, exactly), ``norm`` [n, K+1] their
    norms, ``granule`` [n, K+1] the certified granule of each row
    (:mod:`solvers.exact_dots`; 0: none).
    """

    v: np.ndarray
    norm: np.ndarray
    granule: np.ndarray


@dataclass(frozen=True, eq=False)
class TextRows:
    """Text features as float64 ``t`` [m, D], their norms ``norm`` [m] and certified granules ``granule`` [m]."""

    t: np.ndarray
    norm: np.ndarray
    granule: np.ndarray


def _stack_features(raw, experts) -> np.ndarray:
    """Raw and expert features (as stored) stacked into one float64 [n, K+1, D] array (exact)."""
    n, D = raw.shape
    out = np.empty((n, experts.shape[1] + 1, D), dtype=np.float64)
    out[:, 0] = raw
    out[:, 1:] = experts
    return out


def candidate_gram(raw: np.ndarray, experts: np.ndarray) -> tuple[np.ndarray, CandidateRows]:
    """Gram of each candidate's unit features, from its stored features.

    .. math::  G_{c,ij} = \\frac{\\sum_d v_{c,i,d}\\, v_{c,j,d}}{\\|v_{c,i}\\|\\, \\|v_{c,j}\\|}

    The Gram of the stored (float16/float32) vectors is summed in float64
    by batched BLAS where that sum is provably exact, in the fixed order of
    :mod:`solvers.rowsum` elsewhere (:func:`solvers.exact_dots.exact_gram`;
    proof in ``docs/exact-dots.md``): the same bits either way, so a
    candidate's Gram depends on its own features only (bitwise-identical
    candidates get bitwise-identical Grams, wherever they sit in the
    cache). Then it is normalised, ``G_ij / (|v_i| |v_j|)`` with
    ``|v_i| = sqrt(G_ii)``.
    Returns ``(gram [n, K+1, K+1], rows)`` (:class:`CandidateRows`, for
    :func:`image_dots`).
    """
    return _gram_of(_stack_features(raw, experts), _granule_hint(raw, experts))


def _granule_hint(raw, experts) -> float:
    """A granule of every stored feature value (that of the coarser-grained dtype's finest)."""
    return min(dtype_granule(raw.dtype), dtype_granule(experts.dtype))


def _gram_of(stacked: np.ndarray, hint: float) -> tuple[np.ndarray, CandidateRows]:
    """:func:`candidate_gram` of features already stacked in float64, every value a multiple of ``hint``."""
    res = exact_gram(stacked, granule_hint=hint)
    g = res.gram
    norm = np.sqrt(np.diagonal(g, axis1=1, axis2=2))
    g /= norm[:, :, None] * norm[:, None, :]
    return g, CandidateRows(res.x, norm, res.granule)


def text_rows(text: np.ndarray) -> TextRows:
    """Stored text features [m, D] as :class:`TextRows` (norms summed in the fixed order)."""
    t, gran = certify_vectors(text)
    return TextRows(t, np.sqrt(row_dots(t, t)), gran)


def image_dots(rows: CandidateRows, r0: int, r1: int, text: TextRows) -> np.ndarray:
    """Cosines [r1 - r0, K+1, m] of candidates ``r0:r1``'s features with m texts.

    .. math::  a_{c,i,q} = \\frac{\\sum_d v_{c,i,d}\\, t_{q,d}}{\\|v_{c,i}\\|\\, \\|t_q\\|}

    The dot products of the stored values are exact matrix products where
    provably exact, fixed-order sums elsewhere
    (:func:`solvers.exact_dots.exact_dots`): a candidate's value depends
    only on its features and the text, not on its position among the
    image's candidates.
    """
    if r1 <= r0:  # an image without candidates
        return np.zeros((0, rows.v.shape[1], text.t.shape[0]))
    e = exact_dots(rows.v[r0:r1], text.t, x_granule=rows.granule[r0:r1], t_granule=text.granule)
    return e / (rows.norm[r0:r1, :, None] * text.norm[None, None, :])


def _image_chunks(offsets: np.ndarray, max_candidates: int):
    """Consecutive image ranges ``(j0, j1)`` of at most ``max_candidates`` candidates (an image larger is alone)."""
    n = offsets.shape[0] - 1
    i = 0
    while i < n:
        j = int(np.searchsorted(offsets, offsets[i] + max_candidates, side="right")) - 1
        j = max(j, i + 1)
        yield i, j
        i = j


def _ramped_chunks(offsets: np.ndarray, max_candidates: int, *, first: int = 256, growth: float = 1.25):
    """:func:`_image_chunks` with slabs growing from ``first`` candidates by ``growth`` up to ``max_candidates``.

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


#: Candidates converted to float64 and reduced at a time inside a slab: a buffer that stays in the
#: CPU's last-level cache for the Gram and the text dots (an image larger than this is alone).
_BLOCK = 128


def reduce_slab(cache, slab: _Slab, *, block: int = _BLOCK, compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The statistics of a slab read by :func:`read_slab` (pure arithmetic: no file access).

    Returns ``(gram, a)``: ``gram`` [candidates of ``slab.images`` in the
    cache's order, K+1, K+1] and ``a`` [pairs of ``slab.samples``
    concatenated in the given sample order, K+1].

    ``compiled`` (default): one compiled pass per candidate
    (:func:`solvers.fused_gram.fused_gram_dots`: its K+1 rows converted to
    float64 once, its Gram and its dots with the distinct queries of its
    image's samples from that buffer), with the certificate of
    :mod:`solvers.exact_dots` deciding entry by entry: every entry not
    certified exact (an uncertified row, an exact zero) is recomputed in the
    fixed order. Otherwise the batched-BLAS path (:func:`_reduce_slab_blas`,
    ``block`` candidates at a time). Both give the same numbers, bit for bit
    (``tests/test_fused_gram.py``); every value depends on its own candidate
    and text only.
    """
    raw, experts = slab.raw, slab.experts
    if not compiled or raw.dtype != experts.dtype or raw.dtype not in (np.float16, np.float32) or raw.shape[1] == 0:
        return _reduce_slab_blas(cache, slab, block=block)
    from solvers.fused_gram import fused_gram_dots, pair_rows

    n, D = raw.shape
    samples = slab.samples
    offs = cache.candidate_offsets
    image_start = np.concatenate([[0], np.cumsum(offs[slab.images + 1] - offs[slab.images])]).astype(np.int64)
    pair_counts = cache.iou_offsets[samples + 1] - cache.iou_offsets[samples]
    img = np.searchsorted(slab.images, cache.sample_image[samples])
    if not np.array_equal(pair_counts, np.diff(image_start)[img]):
        return _reduce_slab_blas(cache, slab, block=block)  # a guard only: open_cache refuses such a cache
    # the distinct (image, query) pairs, by image then query
    n_q = max(int(slab.queries.size), 1)
    key = img.astype(np.int64) * n_q + np.searchsorted(slab.queries, cache.sample_query[samples])
    ukey, inv = np.unique(key, return_inverse=True)
    pair_image, pair_query = ukey // n_q, ukey % n_q
    text = text_rows(slab.text) if samples.size else TextRows(np.zeros((0, D)), np.zeros(0), np.zeros(0))
    g, e = fused_gram_dots(raw, experts, image_start, pair_image, pair_query, text.t)
    stacked = _LazyRows(raw, experts)
    # the certificate: the same rule as exact_gram / exact_dots
    gran = _certify(np.diagonal(g, axis1=1, axis2=2), stacked, _granule_hint(raw, experts))
    bad = ~(gran > 0).all(axis=1) | (g == 0).any(axis=(1, 2)) | ~np.isfinite(g).all(axis=(1, 2))
    if bad.any():
        g[bad] = upper_gram(stacked.candidates(np.flatnonzero(bad)))
    norm = np.sqrt(np.diagonal(g, axis1=1, axis2=2))
    g /= norm[:, :, None] * norm[:, None, :]
    rows = pair_rows(image_start, pair_image)
    cand, pair = ragged_rows(image_start, pair_image)[0], np.repeat(np.arange(pair_image.size), np.diff(rows))
    q = pair_query[pair]
    ok = (gran[cand] > 0) & (text.granule[q] > 0)[:, None] & (e != 0)
    if not ok.all():
        r, i = np.nonzero(~ok)
        for b in range(0, r.size, 1 << 14):
            sl = slice(b, b + (1 << 14))
            e[r[sl], i[sl]] = row_dots(stacked.rows(cand[r[sl]], i[sl]), text.t[q[r[sl]]])
    e /= norm[cand] * text.norm[q][:, None]
    return g, e[ragged_rows(rows, inv)[0]]


class _LazyRows:
    """Stored feature rows of a slab as float64, converted only where asked (the fallbacks)."""

    def __init__(self, raw, experts):
        self.raw, self.experts = raw, experts

    def rows(self, c, i) -> np.ndarray:
        """Rows ``(c[r], i[r])`` (``i`` 0 = Raw, ``e`` = expert ``e``) as float64 [len(c), D]."""
        out = np.empty((c.size, self.raw.shape[1]))
        at_raw = i == 0
        out[at_raw] = self.raw[c[at_raw]]
        out[~at_raw] = self.experts[c[~at_raw], i[~at_raw] - 1]
        return out

    def candidates(self, c) -> np.ndarray:
        """Candidates ``c``' K+1 rows as float64 [len(c), K+1, D]."""
        return _stack_features(self.raw[c], self.experts[c])

    def __getitem__(self, mask) -> np.ndarray:
        """The rows of a bool mask [n, K+1] (what :func:`solvers.exact_dots._certify` asks for)."""
        c, i = np.nonzero(mask)
        return self.rows(c, i)


def _reduce_slab_blas(cache, slab: _Slab, *, block: int = _BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reduce_slab` by batched BLAS products (the reference of the compiled pass; the same numbers).

    Returns ``(gram, a)``: ``gram`` [candidates of ``slab.images`` in the
    cache's order, K+1, K+1] and ``a`` [pairs of ``slab.samples``
    concatenated in the given sample order, K+1]. Images are taken in
    groups of at most ``block`` candidates, converted to float64 in one
    reused buffer; one product per image with all its samples' (distinct)
    queries. Every value depends on its own candidate and text only, so
    ``block`` does not change a bit.
    """
    raw, experts = slab.raw, slab.experts
    n, D = raw.shape
    k1 = experts.shape[1] + 1
    hint = _granule_hint(raw, experts)
    samples = slab.samples
    offs = cache.candidate_offsets
    local = np.concatenate([[0], np.cumsum(offs[slab.images + 1] - offs[slab.images])])
    pair_counts = cache.iou_offsets[samples + 1] - cache.iou_offsets[samples]
    starts = np.concatenate([[0], np.cumsum(pair_counts)])
    gram = np.empty((n, k1, k1), dtype=np.float64)
    a = np.empty((int(starts[-1]), k1), dtype=np.float64)
    text = text_rows(slab.text) if samples.size else None
    img = np.searchsorted(slab.images, cache.sample_image[samples])
    qpos = np.searchsorted(slab.queries, cache.sample_query[samples])
    order = np.argsort(img, kind="stable")
    # the samples of image j are order[first[j]:first[j + 1]]
    first = np.searchsorted(img[order], np.arange(slab.images.size + 1))
    groups = list(_image_chunks(local, block))
    buf = np.empty((max([int(local[j1] - local[j0]) for j0, j1 in groups], default=0), k1, D))
    for j0, j1 in groups:
        r0, r1 = int(local[j0]), int(local[j1])
        x = buf[:r1 - r0]
        x[:, 0] = raw[r0:r1]
        x[:, 1:] = experts[r0:r1]
        gram[r0:r1], rows = _gram_of(x, hint)
        for j in range(j0, j1):
            grp = order[first[j]:first[j + 1]]
            if not grp.size:
                continue
            qs, inv = np.unique(qpos[grp], return_inverse=True)
            dots = image_dots(rows, int(local[j]) - r0, int(local[j + 1]) - r0,
                              TextRows(text.t[qs], text.norm[qs], text.granule[qs]))
            for s, col in zip(grp, inv):
                a[starts[s]:starts[s + 1]] = dots[:, :, col]
    return gram, a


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

#: Reductions of caches of at least this many candidates use the compiled pass (:func:`reduce_slab`); smaller ones
#: the batched-BLAS path, whose start-up is free (importing numba and loading its cached machine code
#: takes about 0.6 s, what the compiled pass saves on some 25,000 candidates). The same numbers either way.
COMPILED_MIN_CANDIDATES = 32768


def _compiled_for(cache) -> bool:
    """Whether reductions of ``cache`` take the compiled pass (a speed choice: the same numbers)."""
    return bool(cache.n_candidates >= COMPILED_MIN_CANDIDATES)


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
    candidate and text only).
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

    t_read = t_reduce = 0.0
    with ThreadPoolExecutor(max_workers=1) as reader, threadpool_limits(limits=1, user_api="blas"):
        ahead = reader.submit(read, slabs[0]) if slabs else None
        for i in range(len(slabs)):
            (j0, j1), pos, slab, t = ahead.result()
            t_read += t
            ahead = reader.submit(read, slabs[i + 1]) if i + 1 < len(slabs) else None
            t0 = time.perf_counter()
            gram[int(cand_off[j0]):int(cand_off[j1])], a_rows = reduce_slab(cache, slab, compiled=compiled)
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
    from qmsr_oracle._chunks import plan_chunks

    identity = cache_identity(path)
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


def _run_reduction(rp: _ReducePlan, put_gram, put_a, *, n_jobs, backend, scheduler, journal, progress) -> dict:
    """Run the chunks of ``rp``, handing each chunk's rows to ``put_gram(c0, c1, gram)`` and ``put_a(pair_rows, a)``.

    Each result is dropped once handed over (:func:`qmsr_oracle._chunks.map_chunks`'s
    ``sink``): the caller's process holds one chunk's statistics at a time.
    Returns the summed ``read`` and ``reduce`` seconds of the chunks and the wall time.
    """
    from qmsr_oracle._chunks import map_chunks

    seconds = {"read": 0.0, "reduce": 0.0}
    sub = rp.sub

    def sink(i, res):
        j0, j1 = rp.plan[i]
        put_gram(int(sub.cand_offsets[j0]), int(sub.cand_offsets[j1]), res["gram"])
        put_a(ragged_rows(sub.iou_offsets, rp.chunk_rows[i])[0], res["a"])
        seconds["read"] += float(res["read"])
        seconds["reduce"] += float(res["reduce"])

    t_start = time.perf_counter()
    map_chunks(_reduce_task, rp.tasks, jobs=n_jobs, backend=backend, scheduler=scheduler, journal=journal,
               progress=progress, label="reduce", sink=sink)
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


def reduce_cache(path, *, split: str = "all", max_candidates: int = 4096, n_jobs: int | None = None,
                 chunk_size: int | None = None, backend: str | None = None, scheduler=None, journal=None,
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
    n_jobs, chunk_size, backend, scheduler, journal
        The chunks (:func:`qmsr_oracle._chunks.plan_chunks`: ``chunk_size``
        images each, default ``DEFAULT_CHUNK_SIZE``) and how they run
        (:func:`qmsr_oracle._chunks.map_chunks`: ``n_jobs`` loky workers or
        Dask; each worker reads its images from the file itself); None:
        the command's settings (:func:`qmsr_oracle._chunks.settings`). The
        numbers depend on none of them. ``journal``: a
        :class:`qmsr_oracle._journal.Journal`, opened here with the run's
        manifest (cache identity, split, chunk plan).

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
    from qmsr_oracle._chunks import current

    chunk_size = current()["chunk_size"] if chunk_size is None else int(chunk_size)
    path = pathlib.Path(path)
    with open_cache(path) as cache:
        K = cache.K
        rp = _plan_reduction(cache, path, split, chunk_size, max_candidates, journal)
        gram = np.empty((int(rp.sub.cand_offsets[-1]), K + 1, K + 1), dtype=np.float64)
        a = np.empty((int(rp.sub.iou_offsets[-1]), K + 1), dtype=np.float64)

        def put_gram(c0, c1, values):
            gram[c0:c1] = values

        def put_a(rows, values):
            a[rows] = values

        timings = _run_reduction(rp, put_gram, put_a, n_jobs=n_jobs, backend=backend, scheduler=scheduler,
                                 journal=journal, progress=progress)
        index = _index_of(cache, rp)
        return Stats(experts=tuple(cache.experts), gram=gram, a=a, cache_path=path.resolve(), timings=timings,
                     cache_identity=rp.identity, **index)


def reduce_to_file(path, out, *, split: str = "all", max_candidates: int = 4096, n_jobs: int | None = None,
                   chunk_size: int | None = None, backend: str | None = None, scheduler=None, journal=None,
                   progress: bool = False) -> dict:
    """``write_stats(reduce_cache(path, ...), out)``, streamed: the statistics are never held in memory (issue 12 §4).

    The temporary output (:func:`qmsr_oracle._util.atomic.atomic_output`; inside
    ``journal``'s folder when there is one, :meth:`~qmsr_oracle._journal.Journal.partial`)
    gets the attributes, the index datasets, and ``stats/gram`` and
    ``stats/a`` created at their final shapes; each chunk's Gram rows (a
    contiguous block: a chunk is a range of images) and dot rows (its
    samples' pairs, wherever they lie: :func:`qmsr_oracle._util.h5rows.write_rows`)
    are written as the chunk arrives, in any order, and the result dropped.
    The file is renamed to ``out`` once every chunk is written. Every
    dataset and attribute equals, bit for bit, what
    ``write_stats(reduce_cache(path, ...), out)`` writes (the same chunk
    results, the same rows). The peak memory is that of one chunk (and the
    cache's index), whatever the number of samples.

    Returns ``{"n_samples", "timings"}``.
    """
    from qmsr_oracle._util.atomic import atomic_output
    from qmsr_oracle._chunks import current
    from qmsr_oracle._util.h5rows import write_rows
    from qmsr_oracle._journal import partial_path

    split = _split_iv(split)
    chunk_size = current()["chunk_size"] if chunk_size is None else int(chunk_size)
    path, out = pathlib.Path(path), pathlib.Path(out)
    with open_cache(path) as cache:
        K1 = cache.K + 1
        rp = _plan_reduction(cache, path, split, chunk_size, max_candidates, journal)
        index = _index_of(cache, rp, copy=False)
        head = Stats(experts=tuple(cache.experts), gram=None, a=None, cache_path=path.resolve(),
                     cache_identity=rp.identity, **index)
        with atomic_output(out, tmp=partial_path(journal, out)) as tmp_path:
            with h5py.File(tmp_path, "w") as f:
                _write_stats_attrs(f, head)
                ds_gram = f.create_dataset("stats/gram", shape=(int(rp.sub.cand_offsets[-1]), K1, K1), dtype=np.float64)
                ds_a = f.create_dataset("stats/a", shape=(int(rp.sub.iou_offsets[-1]), K1), dtype=np.float64)
                _write_stats_index(f, head)

                def put_gram(c0, c1, values):
                    if c1 > c0:
                        ds_gram[c0:c1] = values

                def put_a(rows, values):
                    write_rows(ds_a, rows, values)

                timings = _run_reduction(rp, put_gram, put_a, n_jobs=n_jobs, backend=backend, scheduler=scheduler,
                                         journal=journal, progress=progress)
        return {"n_samples": head.n_samples, "timings": timings}


# -- the cache's identity

#: Datasets whose contents enter the fingerprint (the index, labels and splits the statistics copy).
_FINGERPRINT_DATA = ("images/candidate_offsets", "samples/image", "samples/query", "samples/iou_offsets",
                     "samples/iou", "samples/split", "samples/source", "queries/label")
#: Datasets whose shape and dtype enter the fingerprint (the features: too large to hash).
_FINGERPRINT_SHAPE = ("candidates/raw", "candidates/experts", "queries/text", "images/id")


def _canonical(value) -> bytes:
    """Bytes of an attribute or dataset value, the same for the same content however h5py returns strings."""
    arr = np.asarray(value)
    if arr.dtype.kind in "OSU":
        items = [v.decode("utf-8", "surrogateescape") if isinstance(v, bytes) else str(v) for v in arr.ravel().tolist()]
        return f"str{arr.shape}:".encode() + "\x1f".join(items).encode("utf-8", "surrogateescape")
    arr = np.ascontiguousarray(arr)
    return f"{arr.dtype.str}{arr.shape}:".encode() + arr.tobytes()


def _hash_data(h, ds, *, slab: int = 1 << 20) -> None:
    """``h.update(_canonical(ds[()]))`` reading numeric datasets slab by slab (the same bytes, so the same digest).

    A whole read and its ``tobytes`` copies held three copies of an index as
    long as the pairs (``samples/iou``) at once: memory that grew with the
    file hashed (a statistics file's samples, issue 12 §4).
    """
    if ds.ndim == 0 or ds.dtype.kind in "OSU" or h5py.check_string_dtype(ds.dtype) is not None:
        h.update(_canonical(ds[()]))
        return
    h.update(f"{ds.dtype.str}{ds.shape}:".encode())
    for start in range(0, ds.shape[0], slab):
        h.update(np.ascontiguousarray(ds[start:start + slab]).data)


def cache_identity(path) -> dict:
    """``{"size", "mtime_ns", "fingerprint"}`` of the file ``path``, to tell whether statistics were made from it.

    The fingerprint is a SHA-256 of the root attributes, the index datasets
    (offsets, sample images and queries, IoU, splits, sources, labels) and
    the features' shapes and dtypes: cheap (the features are not read) and
    independent of where the file lies. It is ``""`` when the file cannot
    be read as HDF5 (never equal to a recorded one).
    """
    path = pathlib.Path(path)
    st = os.stat(path)
    h = hashlib.sha256()
    try:
        with h5py.File(path, "r") as f:
            for name in sorted(f.attrs):
                h.update(name.encode() + b"=" + _canonical(f.attrs[name]) + b"\n")
            for name in _FINGERPRINT_DATA + _FINGERPRINT_SHAPE:
                obj = f.get(name)
                if not isinstance(obj, h5py.Dataset):
                    h.update(f"{name}: none\n".encode())
                    continue
                h.update(f"{name}: {obj.shape} {obj.dtype.str}\n".encode())
                if name in _FINGERPRINT_DATA:
                    _hash_data(h, obj)
                    h.update(b"\n")
        fingerprint = h.hexdigest()
    except (OSError, KeyError, ValueError, TypeError, RuntimeError):
        fingerprint = ""
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "fingerprint": fingerprint}


_IDENTITY_ATTRS = {"size": "cache_size", "mtime_ns": "cache_mtime_ns", "fingerprint": "cache_fingerprint"}
_IDENTITY_WORDS = {"fingerprint": "content", "size": "size", "mtime_ns": "modification time"}


def _identity_diff(recorded: dict | None, cache) -> str | None:
    """What differs between a recorded identity and the cache's now, as a phrase (None: nothing)."""
    if recorded is None:
        return f"it records no identity of its cache {cache} (an older version wrote it)"
    now = cache_identity(cache)
    diffs = [word for key, word in _IDENTITY_WORDS.items() if recorded.get(key) != now[key]]
    return f"{cache} changed since it was reduced ({', '.join(diffs)})" if diffs else None


def sibling_stats(cache) -> pathlib.Path:
    """The statistics file beside a cache: ``X.stats.h5`` for ``X.h5``."""
    cache = pathlib.Path(cache)
    return cache.with_name(cache.stem + ".stats.h5")


def _header(path) -> dict:
    """The root attributes of a statistics file that say what it holds and where it came from."""
    with h5py.File(path, "r") as f:
        return _header_of(f)


def _header_of(f) -> dict:
    attrs = {k: f.attrs[k] for k in ("format", "split", "cache", "reduction", *_IDENTITY_ATTRS.values())
             if k in f.attrs}
    out = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in attrs.items()}
    out["split"] = str(out.get("split", "all"))
    out["cache"] = str(out.get("cache", ""))
    if all(a in out for a in _IDENTITY_ATTRS.values()):
        out["identity"] = {"size": int(out["cache_size"]), "mtime_ns": int(out["cache_mtime_ns"]),
                           "fingerprint": str(out["cache_fingerprint"])}
    else:
        out["identity"] = None
    return out


def stale_reason(stats_path, cache) -> str | None:
    """Why the statistics file ``stats_path`` was not made from ``cache`` as it is now (None: it was)."""
    try:
        head = _header(stats_path)
    except (OSError, KeyError, ValueError, TypeError):
        return "it is not a readable statistics file"
    if head.get("format") != STATS_FORMAT:
        return "it is not a statistics file"
    if head.get("reduction") != REDUCTION:
        return (f"it was made by an earlier reduction ({head.get('reduction') or 'fixed-order text cosines'}; "
                f"now {REDUCTION})")
    return _identity_diff(head["identity"], cache)


# -- statistics files

_INDEX = {
    "images/candidate_offsets": "candidate_offsets",
    "samples/image": "sample_image",
    "samples/query": "sample_query",
    "samples/iou_offsets": "iou_offsets",
    "samples/iou": "iou",
}
_STRINGS = {"samples/split": "split", "samples/source": "source", "queries/label": "query_labels"}
_CACHE_INDEX = {"samples/cache_index": "sample_index", "images/cache_index": "image_index",
                "candidates/cache_index": "candidate_index"}


def write_stats(stats: Stats, out) -> pathlib.Path:
    """Write ``stats`` to ``out`` atomically (temporary file, then rename)."""
    from qmsr_oracle._util.atomic import atomic_output

    out = pathlib.Path(out)
    with atomic_output(out) as tmp:
        with h5py.File(tmp, "w") as f:
            _write_stats_attrs(f, stats)
            # uncompressed: float64 statistics gzip to only ~84 % of their size, and on paper-test's
            # (183 MB, load average 15) gzip level 1 took 20.6 s against 0.22 s to write, 4.7 s against
            # 0.16 s to read back (every `solve --cache X.stats.h5` reads them); readers see no difference
            f.create_dataset("stats/gram", data=stats.gram)
            f.create_dataset("stats/a", data=stats.a)
            _write_stats_index(f, stats)
    return out


def _write_stats_attrs(f, stats: Stats) -> None:
    """The root attributes of a statistics file (:func:`write_stats`, :func:`reduce_to_file`)."""
    f.attrs["format"] = STATS_FORMAT
    f.attrs["version"] = STATS_VERSION
    f.attrs["reduction"] = REDUCTION
    f.attrs["experts"] = np.array(stats.experts, dtype=h5py.string_dtype())
    f.attrs["cache"] = str(stats.cache_path) if stats.cache_path else ""
    f.attrs["split"] = stats.scope
    if stats.cache_identity is not None:
        for key, attr in _IDENTITY_ATTRS.items():
            f.attrs[attr] = stats.cache_identity[key]


def _write_stats_index(f, stats: Stats) -> None:
    """The index datasets of a statistics file (everything but ``stats/gram`` and ``stats/a``)."""
    for name, attr in _INDEX.items():
        f.create_dataset(name, data=getattr(stats, attr))
    for name, attr in _STRINGS.items():
        f.create_dataset(name, data=np.asarray(getattr(stats, attr), dtype=object), dtype=h5py.string_dtype())
    for name, attr in _CACHE_INDEX.items():
        if getattr(stats, attr) is not None:
            f.create_dataset(name, data=np.asarray(getattr(stats, attr), dtype=np.int64))


def _take_rows(ds, rows: np.ndarray, *, slab: int = 1 << 16) -> np.ndarray:
    """``ds[rows]`` for sorted ``rows``, reading only slabs of at most ``slab`` rows that hold some of them."""
    out = np.empty((rows.shape[0],) + ds.shape[1:], dtype=ds.dtype)
    i = 0
    while i < rows.shape[0]:
        lo = int(rows[i])
        j = int(np.searchsorted(rows, lo + slab, side="left"))
        hi = int(rows[j - 1]) + 1
        out[i:j] = ds[lo:hi][rows[i:j] - lo]
        i = j
    return out


def read_rows(path, rows, *, index_only: bool = False):
    """The pairs of the sample rows ``rows`` of a statistics file: ``(G [pairs, K+1, K+1], a, iou, offsets)``.

    Reads only the Gram and dot rows of those samples (a chunk's worker,
    :mod:`qmsr_oracle._solve_chunks`); the values are those of
    :func:`read_stats`, bit for bit. ``index_only``: a dict of the file's
    ``experts``, ``split``, ``iou``, ``iou_offsets`` and ``sample_index``
    (None when the file holds every sample in the cache's order).
    """
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != STATS_FORMAT:
                raise CacheError("not a qmsr-stats file", path=path, dataset="format")
            iou_offsets = f["samples/iou_offsets"][()]
            if index_only:
                iou = f["samples/iou"][()]
                split = np.array([s.decode() if isinstance(s, bytes) else str(s) for s in f["samples/split"][()]],
                                 dtype=object)
                return {"experts": tuple(str(e) for e in f.attrs["experts"]), "split": split, "iou": iou,
                        "iou_offsets": iou_offsets,
                        "sample_index": f["samples/cache_index"][()] if "samples/cache_index" in f else None}
            rows = np.asarray(rows, dtype=np.int64)
            sub = _subset(f["images/candidate_offsets"][()], f["samples/image"][()], iou_offsets, rows)
            gram, a = _take_rows(f["stats/gram"], sub.cand_rows), _take_rows(f["stats/a"], sub.pair_rows)
            iou = _take_rows(f["samples/iou"], sub.pair_rows)  # the chunk's rows only (not the whole run's)
    except CacheError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise CacheError(f"unreadable statistics file ({type(exc).__name__}: {exc})".replace("\n", " "), path=path) from None
    counts = np.diff(sub.iou_offsets)
    cand = np.repeat(sub.cand_offsets[sub.sample_image] - sub.iou_offsets[:-1], counts) + np.arange(sub.iou_offsets[-1])
    return gram[cand], a, iou, sub.iou_offsets


def read_stats(path, *, split: str | None = None) -> Stats:
    """Read a statistics file written by :func:`write_stats`.

    ``split`` (default: whatever the file holds) reads only that split's
    rows of a file of every sample; a file of one split refuses any other
    (``ValueError``, one line).
    """
    path = pathlib.Path(path)
    split = _split_iv(split, allow_none=True)
    try:
        st = os.stat(path)
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != STATS_FORMAT:
                raise CacheError("not a qmsr-stats file", path=path, dataset="format")
            if int(f.attrs.get("version", -1)) != STATS_VERSION:
                raise CacheError(f"unsupported version {f.attrs.get('version')!r} (expected 1)", path=path, dataset="version")
            head = _header_of(f)
            scope = head["split"]
            if scope not in SPLITS:
                raise CacheError(f"expected one of {', '.join(SPLITS)}, found {scope!r}", path=path, attribute="split")
            if split is not None and not (scope == "all" or split == scope):
                raise _ScopeError(_scope_refusal(scope, split, f"statistics file {path}"))
            experts = tuple(str(e) for e in f.attrs["experts"])
            kw = {attr: f[name][()] for name, attr in _INDEX.items()}
            for name, attr in _STRINGS.items():
                kw[attr] = np.array([s.decode() if isinstance(s, bytes) else str(s) for s in f[name][()]], dtype=object)
            for name, attr in _CACHE_INDEX.items():
                kw[attr] = f[name][()] if name in f else None
            backing = {"path": str(path.resolve()), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns),
                       "sample_index": kw["sample_index"], "n_samples": int(kw["sample_image"].shape[0])}
            expected = (kw["candidate_offsets"][-1], len(experts) + 1, len(experts) + 1)
            if f["stats/gram"].shape != expected:
                raise CacheError(f"shape {f['stats/gram'].shape} does not match the index datasets {expected}",
                                 path=path, dataset="stats/gram")
            if f["stats/a"].shape != (kw["iou"].shape[0], len(experts) + 1):
                raise CacheError(f"shape {f['stats/a'].shape} does not match `samples/iou`", path=path, dataset="stats/a")
            if split is None or split == "all" or scope == split:
                gram, a = f["stats/gram"][()], f["stats/a"][()]
            else:  # a split of a file of every sample: read only its rows
                rows = np.flatnonzero(kw["split"] == split).astype(np.int64)
                sub = _subset(kw["candidate_offsets"], kw["sample_image"], kw["iou_offsets"], rows)
                gram, a = _take_rows(f["stats/gram"], sub.cand_rows), _take_rows(f["stats/a"], sub.pair_rows)
                kw = _subset_index(sub, split, kw["sample_query"], kw["iou"], kw["split"], kw["source"],
                                   kw["query_labels"], _compose(kw["sample_index"], sub.samples),
                                   _compose(kw["image_index"], sub.images), _compose(kw["candidate_index"], sub.cand_rows))
                scope = split
            kw["scope"] = scope
    except (CacheError, _ScopeError):
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise CacheError(f"unreadable statistics file ({type(exc).__name__}: {exc})".replace("\n", " "), path=path) from None
    cache = head["cache"]
    return Stats(experts=experts, gram=gram, a=a, cache_path=pathlib.Path(cache) if cache else None,
                 cache_identity=head["identity"], backing=backing, **kw)


def file_format(path) -> str:
    """The ``format`` attribute of an HDF5 file (``""`` if absent)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CacheError("no such file", path=path)
    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format", "")
    except OSError:
        raise CacheError("not an HDF5 file or truncated", path=path) from None
    if isinstance(fmt, (bytes, np.bytes_)):
        try:
            return bytes(fmt).decode("utf-8")
        except UnicodeDecodeError:
            raise CacheError("attribute is not valid UTF-8", path=path, dataset="format", attribute="format") from None
    return str(fmt)


def _notice(text: str) -> None:
    print(f"qmsr-oracle: {text}", file=sys.stderr)


def load_stats(path, *, split: str | None = None, progress: bool = False) -> Stats:
    """Statistics of ``path`` for ``split``: read a statistics file, or reduce a cache.

    Parameters
    ----------
    path : path-like
        A v1 feature cache or a statistics file.
    split : {"test", "train", "val", "all"} or None
        The samples asked for; None: every sample (``"all"``). The result
        may hold only these (``Stats.scope``): a cache is reduced for them
        alone, and only their rows of a statistics file are read.

    A statistics file is refused (``ValueError``, one line) when it holds
    one split and another is asked, or when the cache it records is there
    but changed since (size, modification time or fingerprint,
    :func:`cache_identity`). For a cache ``X.h5``, the statistics file
    ``X.stats.h5`` beside it is read instead of reducing when it was made
    from that very cache and holds the split; a stale one is rebuilt
    (same scope, rewritten in place) with a one-line notice on stderr.
    """
    split = _split_iv(split, allow_none=True)
    want = split or "all"
    path = pathlib.Path(path)
    if file_format(path) == STATS_FORMAT:
        _refuse_stale(path)
        return read_stats(path, split=split)
    sib = sibling_stats(path)
    if sib.is_file():
        reason = stale_reason(sib, path)
        scope = _scope_of(sib) or "all"  # an unreadable one is rebuilt whole
        covers = scope == "all" or scope == want
        if reason is None and covers:
            st = read_stats(sib, split=split)
            return _with_cache(st, path)
        if reason is not None and covers:
            return _rebuild(sib, path, scope, reason, split=split, progress=progress)
    # reduced for this run alone: a journalled analysis (``analyze --out``) keeps it as its first step
    from qmsr_oracle._chunks import current

    journal = current()["journal"]
    return reduce_cache(path, split=want, progress=progress,
                        journal=journal.next_part() if journal is not None else None)


def _scope_of(stats_path) -> str | None:
    try:
        return _header(stats_path)["split"]
    except (OSError, KeyError, ValueError, TypeError):
        return None


def _with_cache(stats: Stats, cache) -> Stats:
    """``stats`` recording ``cache`` (where it lies now) as its cache."""
    import dataclasses

    return dataclasses.replace(stats, cache_path=pathlib.Path(cache).resolve(), _pair_candidate=[])


def _rebuild(sib, cache, scope, reason, *, split, progress) -> Stats:
    """Reduce ``cache`` for ``scope`` again and rewrite its stale statistics file ``sib`` (notice on stderr)."""
    from qmsr_oracle._util.atomic import OutputError, check_out_file

    try:
        check_out_file(sib, what="the statistics file")
        writable = None
    except OutputError as exc:
        writable = str(exc)
    _notice(f"{sib} is stale: {reason}; "
            + ("rebuilding it" if writable is None else f"reducing the cache instead ({writable})"))
    stats = reduce_cache(cache, split=scope, progress=progress)
    if writable is None:
        try:
            write_stats(stats, sib)
        except OutputError as exc:  # e.g. the disk filled up: the statistics in memory still answer
            _notice(f"could not rewrite {sib} ({exc}); continuing with the statistics reduced now")
    return stats.restrict(split) if split is not None else stats


def _refuse_stale(path) -> None:
    """Refuse a statistics file whose recorded cache is there but changed since."""
    try:
        head = _header(path)
    except (OSError, KeyError, ValueError, TypeError):
        return  # read_stats says what is wrong with it
    cache = head["cache"]
    if head["identity"] is None or not cache or not pathlib.Path(cache).is_file():
        return
    reason = _identity_diff(head["identity"], cache)
    if reason is not None:
        raise ValueError(f"`--cache` {path} is stale: {reason}; pass the cache itself, "
                         f"or rerun `qmsr-oracle reduce --cache {cache} --out {path}`")
