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
(:mod:`solvers.exact_dots`, ``docs/theory/exact-dots.md``).

The kernel per slab of images is :func:`reduce_images` (``cache``, sorted
image rows, sample rows of those images). :func:`reduce_cache` cuts the
images into fixed chunks (``--chunk-size``) run by worker processes
(:mod:`qmsr_oracle.execution`); each chunk is reduced slab by slab, the next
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

Modules: :mod:`._model` (:class:`Stats`, the statistics in memory and their
splits), :mod:`._reduce` (the reduction, :func:`reduce_cache`),
:mod:`._identity` (the identity of a cache a statistics file records),
:mod:`._file` (the statistics file, :func:`write_stats`, :func:`read_stats`)
and :mod:`._load` (statistics for a command: :func:`load_stats`, and
:func:`resolve_source`, where a solve reads its samples from).
"""

from qmsr_oracle.stats._file import (
    REDUCTION,
    STATS_FORMAT,
    STATS_VERSION,
    file_format,
    read_rows,
    read_stats,
    reduce_to_file,
    stale_reason,
    write_stats,
)
from qmsr_oracle.stats._identity import cache_identity, features_digest, sibling_stats
from qmsr_oracle.stats._load import Source, load_stats, read_source, resolve_source
from qmsr_oracle.stats._model import SPLITS, Stats, held_rows
from qmsr_oracle.stats._reduce import (
    SLAB_CANDIDATES,
    read_slab,
    reduce_cache,
    reduce_images,
    reduce_slab,
)

__all__ = ["STATS_FORMAT", "STATS_VERSION", "REDUCTION", "reduce_to_file", "stale_reason", "write_stats", "read_rows",
           "read_stats", "file_format", "cache_identity", "features_digest", "sibling_stats", "load_stats", "Source", "resolve_source",
           "read_source", "SPLITS", "held_rows", "Stats",
           "read_slab", "reduce_slab", "reduce_images", "SLAB_CANDIDATES",
           "reduce_cache"]
