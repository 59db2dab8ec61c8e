"""Sufficient statistics of a feature cache: the model, the reduction, the statistics file, the cache identity, loading.

Every routing action of a candidate is a convex combination ``lam = (1 - sum W, W)`` of its K+1 unit features
(index 0 = Raw); its retrieval score (paper Eqs. 7-10) needs only the (K+1) x (K+1) Gram ``G`` of the
candidate and the K+1 dots ``a`` of its features with the unit text feature. This package computes and stores them:

- :mod:`._model`: :class:`Stats`, the statistics in memory and their splits;
- :mod:`._reduce`: the reduction of a cache, chunk by chunk (:func:`reduce_cache`);
- :mod:`._identity`: the identity of a cache a statistics file records;
- :mod:`._file`: the statistics file (:func:`write_stats`, :func:`read_stats`);
- :mod:`._load`: statistics for a command (:func:`load_stats`: a file, a fresh sibling, or a reduction).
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
from qmsr_oracle.stats._identity import cache_identity, sibling_stats
from qmsr_oracle.stats._load import Source, load_stats, read_source, resolve_source
from qmsr_oracle.stats._model import SPLITS, Stats, held_rows
from qmsr_oracle.stats._reduce import (
    COMPILED_MIN_CANDIDATES,
    SLAB_CANDIDATES,
    CandidateRows,
    TextRows,
    candidate_gram,
    image_dots,
    read_slab,
    reduce_cache,
    reduce_images,
    reduce_slab,
    text_rows,
)

__all__ = ['STATS_FORMAT', 'STATS_VERSION', 'REDUCTION', 'reduce_to_file', 'stale_reason', 'write_stats', 'read_rows', 'read_stats', 'file_format', 'cache_identity', 'sibling_stats', 'load_stats', 'Source', 'resolve_source', 'read_source', 'SPLITS', 'held_rows', 'Stats', 'CandidateRows', 'TextRows', 'candidate_gram', 'text_rows', 'image_dots', 'read_slab', 'reduce_slab', 'reduce_images', 'SLAB_CANDIDATES', 'COMPILED_MIN_CANDIDATES', 'reduce_cache']
