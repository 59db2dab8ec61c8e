"""Sufficient statistics of slabs of stored features: each candidate's Gram and its text cosines.

For candidate ``c`` with stored feature rows :math:`v_{c,0..K}` (Raw, then the
K experts) and a text row :math:`t_q`,

.. math::

    G_{c,ij} = \\frac{\\sum_d v_{c,i,d}\\, v_{c,j,d}}{\\|v_{c,i}\\|\\, \\|v_{c,j}\\|}, \\qquad
    a_{c,i,q} = \\frac{\\sum_d v_{c,i,d}\\, t_{q,d}}{\\|v_{c,i}\\|\\, \\|t_q\\|},

every sum with the bits of the fixed-order sum of :mod:`solvers.rowsum`
(exact products by BLAS where :mod:`solvers.exact_dots` certifies them,
``docs/theory/exact-dots.md``). :func:`slab_statistics` is the kernel of a slab of
images: the batched-BLAS reference (``compiled=False``) or the fused compiled
pass of :mod:`solvers.fused_gram` with the same certificate deciding entry by
entry (``compiled=True``); the same numbers, bit for bit. Nothing here knows
about files: the caller (``qmsr_oracle.stats``) reads the slab and hands over
its arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solvers.exact_dots import certify_rows, certify_vectors, dtype_granule, exact_dots, exact_gram, upper_gram
from solvers.ragged import ragged_rows
from solvers.rowsum import row_dots

__all__ = ["CandidateRows", "TextRows", "candidate_gram", "stacked_gram", "text_rows", "image_dots", "granule_hint",
           "image_chunks", "slab_statistics", "BLOCK"]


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
    proof in ``docs/theory/exact-dots.md``): the same bits either way, so a
    candidate's Gram depends on its own features only (bitwise-identical
    candidates get bitwise-identical Grams, wherever they sit in the
    cache). Then it is normalised, ``G_ij / (|v_i| |v_j|)`` with
    ``|v_i| = sqrt(G_ii)``.
    Returns ``(gram [n, K+1, K+1], rows)`` (:class:`CandidateRows`, for
    :func:`image_dots`).
    """
    return stacked_gram(_stack_features(raw, experts), granule_hint(raw, experts))


def granule_hint(raw, experts) -> float:
    """A granule of every stored feature value (that of the coarser-grained dtype's finest)."""
    return min(dtype_granule(raw.dtype), dtype_granule(experts.dtype))


def stacked_gram(stacked: np.ndarray, hint: float) -> tuple[np.ndarray, CandidateRows]:
    """:func:`candidate_gram` of features already stacked in float64 [n, K+1, D], every value a multiple of ``hint``.

    The batched-BLAS path of :func:`slab_statistics` calls it (by this name, at
    call time) for every block of candidates.
    """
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


def image_chunks(offsets: np.ndarray, max_candidates: int):
    """Consecutive image ranges ``(j0, j1)`` of at most ``max_candidates`` candidates (an image larger is alone)."""
    n = offsets.shape[0] - 1
    i = 0
    while i < n:
        j = int(np.searchsorted(offsets, offsets[i] + max_candidates, side="right")) - 1
        j = max(j, i + 1)
        yield i, j
        i = j


#: Candidates converted to float64 and reduced at a time inside a slab: a buffer that stays in the
#: CPU's last-level cache for the Gram and the text dots (an image larger than this is alone).
BLOCK = 128


def slab_statistics(raw, experts, text, image_start, pair_counts, sample_image, sample_query, *, block: int = BLOCK,
                    compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The Grams and text cosines of a slab of images.

    Parameters
    ----------
    raw : ndarray [n, D]
        Stored Raw features of the slab's candidates (float16/float32/float64), image by image.
    experts : ndarray [n, K, D]
        Their stored expert features.
    text : ndarray [m, D] or None
        Stored text features of the slab's distinct queries (None: no sample).
    image_start : int array [n_images + 1]
        Candidate offsets of the slab's images.
    pair_counts : int array [n_samples]
        Each sample's candidate pairs (its image's candidates).
    sample_image, sample_query : int arrays [n_samples]
        Each sample's image (row of ``image_start``) and query (row of ``text``).
    block : int
        Candidates converted at a time by the reference path.
    compiled : bool
        The fused compiled pass (:func:`solvers.fused_gram.fused_gram_dots`,
        with the certificate of :mod:`solvers.exact_dots` deciding entry by
        entry and every uncertified entry recomputed in the fixed order);
        False: the batched-BLAS reference. The same numbers either way.

    Returns
    -------
    gram : ndarray [n, K+1, K+1]
    a : ndarray [sum(pair_counts), K+1]
        The samples' pairs, concatenated in sample order.
    """
    image_start = np.asarray(image_start, dtype=np.int64)
    pair_counts = np.asarray(pair_counts, dtype=np.int64)
    sample_image = np.asarray(sample_image, dtype=np.int64)
    sample_query = np.asarray(sample_query, dtype=np.int64)
    use_fused = (compiled and raw.dtype == experts.dtype and raw.dtype in (np.float16, np.float32)
                 and raw.shape[1] > 0
                 # a guard only: a valid cache's samples have their image's candidates as pairs
                 and np.array_equal(pair_counts, np.diff(image_start)[sample_image]))
    if not use_fused:
        return _blas(raw, experts, text, image_start, pair_counts, sample_image, sample_query, block=block)
    return _fused(raw, experts, text, image_start, sample_image, sample_query)


def _fused(raw, experts, text, image_start, img, qpos):
    from solvers.fused_gram import fused_gram_dots, pair_rows

    D = raw.shape[1]
    samples = img.size
    # the distinct (image, query) pairs, by image then query
    n_q = max(int(text.shape[0]) if text is not None else 0, 1)
    key = img * n_q + qpos
    ukey, inv = np.unique(key, return_inverse=True)
    pair_image, pair_query = ukey // n_q, ukey % n_q
    tr = text_rows(text) if samples else TextRows(np.zeros((0, D)), np.zeros(0), np.zeros(0))
    g, e = fused_gram_dots(raw, experts, image_start, pair_image, pair_query, tr.t)
    stacked = _LazyRows(raw, experts)
    # the certificate: the same rule as exact_gram / exact_dots
    gran = certify_rows(np.diagonal(g, axis1=1, axis2=2), stacked, granule_hint(raw, experts))
    bad = ~(gran > 0).all(axis=1) | (g == 0).any(axis=(1, 2)) | ~np.isfinite(g).all(axis=(1, 2))
    if bad.any():
        g[bad] = upper_gram(stacked.candidates(np.flatnonzero(bad)))
    norm = np.sqrt(np.diagonal(g, axis1=1, axis2=2))
    g /= norm[:, :, None] * norm[:, None, :]
    rows = pair_rows(image_start, pair_image)
    cand, pair = ragged_rows(image_start, pair_image)[0], np.repeat(np.arange(pair_image.size), np.diff(rows))
    q = pair_query[pair]
    ok = (gran[cand] > 0) & (tr.granule[q] > 0)[:, None] & (e != 0)
    if not ok.all():
        r, i = np.nonzero(~ok)
        for b in range(0, r.size, 1 << 14):
            sl = slice(b, b + (1 << 14))
            e[r[sl], i[sl]] = row_dots(stacked.rows(cand[r[sl]], i[sl]), tr.t[q[r[sl]]])
    e /= norm[cand] * tr.norm[q][:, None]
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
        """The rows of a bool mask [n, K+1] (what :func:`solvers.exact_dots.certify_rows` asks for)."""
        c, i = np.nonzero(mask)
        return self.rows(c, i)


def _blas(raw, experts, text, local, pair_counts, img, qpos, *, block: int = BLOCK):
    """:func:`slab_statistics` by batched BLAS products (the reference of the compiled pass; the same numbers).

    Images are taken in groups of at most ``block`` candidates, converted to
    float64 in one reused buffer; one product per image with all its
    samples' (distinct) queries. Every value depends on its own candidate
    and text only, so ``block`` does not change a bit.
    """
    n, D = raw.shape
    k1 = experts.shape[1] + 1
    hint = granule_hint(raw, experts)
    n_images = local.size - 1
    starts = np.concatenate([[0], np.cumsum(pair_counts)])
    gram = np.empty((n, k1, k1), dtype=np.float64)
    a = np.empty((int(starts[-1]), k1), dtype=np.float64)
    tr = text_rows(text) if img.size else None
    order = np.argsort(img, kind="stable")
    # the samples of image j are order[first[j]:first[j + 1]]
    first = np.searchsorted(img[order], np.arange(n_images + 1))
    groups = list(image_chunks(local, block))
    buf = np.empty((max([int(local[j1] - local[j0]) for j0, j1 in groups], default=0), k1, D))
    for j0, j1 in groups:
        r0, r1 = int(local[j0]), int(local[j1])
        x = buf[:r1 - r0]
        x[:, 0] = raw[r0:r1]
        x[:, 1:] = experts[r0:r1]
        gram[r0:r1], rows = stacked_gram(x, hint)
        for j in range(j0, j1):
            grp = order[first[j]:first[j + 1]]
            if not grp.size:
                continue
            qs, inv = np.unique(qpos[grp], return_inverse=True)
            dots = image_dots(rows, int(local[j]) - r0, int(local[j + 1]) - r0,
                              TextRows(tr.t[qs], tr.norm[qs], tr.granule[qs]))
            for s, col in zip(grp, inv):
                a[starts[s]:starts[s + 1]] = dots[:, :, col]
    return gram, a
