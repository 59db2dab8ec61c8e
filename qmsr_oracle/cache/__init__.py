"""Feature cache, version 1: a validating reader and two atomic writers.

The format (``docs/formats/cache.md``) stores, for every image, the features of
its C candidate masks under the raw image (:math:`R_c`) and under each of the K
enhancement experts (:math:`E_{c,e}`), the text feature :math:`T` of every
query, and for every image--query sample the IoU :math:`Y_c` of each candidate
with the query's ground-truth object (the graded relevance of the paper's
Problem Formulation; the oracle fuses and scores these features, Eqs. (9)--(10)).

Modules: ``errors`` (`CacheError`), ``rules`` (the format's constants and
checks, pure functions of arrays), ``reader`` (`open_cache`, `CacheReader`)
and ``writer`` (`CacheWriter`, `write_cache`).
"""

from qmsr_oracle.cache.errors import CacheError
from qmsr_oracle.cache.reader import CacheReader, open_cache
from qmsr_oracle.cache.rules import FORMAT, SPLITS, VERSION
from qmsr_oracle.cache.writer import CacheWriter, write_cache

__all__ = ["CacheError", "CacheReader", "CacheWriter", "open_cache", "write_cache",
           "FORMAT", "VERSION", "SPLITS"]
