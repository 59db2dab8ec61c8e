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
needs: no D-dimensional work after this reduction.

Statistics file (HDF5, written by :func:`write_stats`): root attributes
``format = "qmsr-stats"``, ``version = 1``, ``experts``, ``cache`` (absolute
path of the cache it was reduced from, where the unit Raw and text features
for the router stay reachable); datasets ``stats/gram`` float64
[n_candidates, K+1, K+1], ``stats/a`` float64 [n_pairs, K+1], and copies of
the cache's index datasets (``images/candidate_offsets``, ``samples/image``,
``samples/query``, ``samples/iou_offsets``, ``samples/iou``,
``samples/split``, ``samples/source``, ``queries/label``).
"""

from __future__ import annotations

import pathlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import h5py
import numpy as np

from qmsr_oracle.cache import CacheError, open_cache
from qmsr_oracle._progress import progress_bar
from solvers.rowsum import row_dots

__all__ = ["ragged_rows", "Stats", "reduce_cache", "write_stats", "read_stats", "load_stats", "unit_rows", "candidate_gram", "image_dots"]

STATS_FORMAT = "qmsr-stats"
STATS_VERSION = 1


def unit_rows(x: np.ndarray) -> np.ndarray:
    """l2-normalise the last axis in float64 (rows are known to be non-zero)."""
    x = np.asarray(x, dtype=np.float64)
    return x / np.sqrt(row_dots(x, x))[..., None]


def ragged_rows(offsets: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the ragged groups ``index`` (group i owns ``offsets[i]:offsets[i+1]``).

    Returns ``(rows, sub)``: the groups' rows concatenated in the order of
    ``index``, and their offsets in that concatenation (``sub[0] = 0``).

    >>> rows, sub = ragged_rows(np.array([0, 2, 2, 5]), np.array([2, 0]))
    >>> rows.tolist(), sub.tolist()
    ([2, 3, 4, 0, 1], [0, 3, 5])
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    index = np.asarray(index, dtype=np.int64)
    counts = offsets[index + 1] - offsets[index]
    sub = np.zeros(index.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=sub[1:])
    rows = np.arange(sub[-1], dtype=np.int64) + np.repeat(offsets[index] - sub[:-1], counts)
    return rows, sub


@dataclass(frozen=True, eq=False)
class Stats:
    """Sufficient statistics of every sample of a cache (float64).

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
        The cache's index datasets (see ``docs/cache-format.md``).
    cache_path : pathlib.Path or None
        The cache the statistics were reduced from (for features).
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

    def select(self, split: str) -> np.ndarray:
        """Sample rows of ``split`` (``"all"`` for every sample)."""
        if split == "all":
            return np.arange(self.n_samples, dtype=np.int64)
        return np.flatnonzero(self.split == split).astype(np.int64)

    def pairs_of(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pair rows of ``samples`` (concatenated in sample order) and their offsets."""
        return ragged_rows(self.iou_offsets, samples)


def candidate_gram(raw: np.ndarray, experts: np.ndarray):
    """Gram of each candidate's unit features, from its stored features.

    Computed in float64 from the stored values: the Gram of the raw vectors,
    then normalised, ``G_ij / (|v_i| |v_j|)`` (no pass over the D-vectors to
    normalise them). Every dot product is summed in one fixed order
    (:func:`solvers.rowsum.row_dots`; products of float16/float32 values are
    exact in float64), so a candidate's Gram depends on its own features
    only: bitwise-identical candidates get bitwise-identical Grams, wherever
    they sit in the cache.
    Returns ``(gram ndarray [n, K+1, K+1], v, norm)`` with ``v`` the float64
    features [n, K+1, D] and ``norm`` [n, K+1] for :func:`image_dots`.
    """
    n, D = raw.shape
    k1 = experts.shape[1] + 1
    vn = np.empty((n, k1, D), dtype=np.float64)
    vn[:, 0] = raw
    vn[:, 1:] = experts
    g = _upper_gram(vn)
    norm = np.sqrt(np.diagonal(g, axis1=1, axis2=2))
    g /= norm[:, :, None] * norm[:, None, :]
    return g, vn, norm


def _upper_gram(v: np.ndarray, *, block: int = 1 << 18) -> np.ndarray:
    """Gram ``v v^T`` [n, k, k] of float64 rows [n, k, D], row-deterministic and exactly symmetric.

    The ``k (k + 1) / 2`` products of the upper triangle of a block of
    candidates go into one reused buffer, then every entry is summed over D
    in :func:`solvers.rowsum.fold_sum`'s fixed order (the fold is written
    over the last axis here) and mirrored: the same numbers as
    ``row_dots(v[:, :, None], v[:, None])`` at half the products.
    """
    n, k1, D = v.shape
    iu, ju = np.triu_indices(k1)
    g = np.empty((n, k1, k1))
    if n == 0:
        return g
    if D == 0:
        g[...] = 0.0
        return g
    starts = np.concatenate([[0], np.cumsum(np.arange(k1, 0, -1))])
    step = max(1, block // (iu.size * D))
    buf = np.empty((min(step, n), iu.size, D))
    upper = np.empty((n, iu.size))
    for r in range(0, n, step):
        m = min(step, n - r)
        p, vb = buf[:m], v[r:r + m]
        for i in range(k1):  # row i of the upper triangle: pairs (i, i..k-1)
            np.multiply(vb[:, i:i + 1], vb[:, i:], out=p[:, starts[i]:starts[i + 1]])
        k = D
        while k > 1:
            h = (k + 1) // 2
            p[..., : k - h] += p[..., h:k]
            k = h
        upper[r:r + m] = p[..., 0]
    g[:, iu, ju] = upper
    g[:, ju, iu] = upper
    return g


def image_dots(v, norm, r0: int, r1: int, text_unit: np.ndarray) -> np.ndarray:
    """Dots [r1 - r0, K+1, m] of candidates ``r0:r1`` of ``v`` with m unit texts [m, D] (float64).

    Each dot is summed in one fixed order (:func:`solvers.rowsum.row_dots`):
    a candidate's value depends only on its features and the text, not on
    its position among the image's candidates.
    """
    vi = np.asarray(v[r0:r1])
    text_unit = np.asarray(text_unit, dtype=np.float64)
    if vi.shape[0] == 0:  # an image without candidates
        return np.zeros((0, vi.shape[1], text_unit.shape[0]))
    dots = row_dots(vi[:, :, None, :], text_unit[None, None, :, :])
    return dots / np.asarray(norm[r0:r1])[:, :, None]


def reduce_cache(path, *, max_candidates: int = 4096, n_jobs: int = 1, progress: bool = False) -> Stats:
    """Reduce a v1 cache to its sufficient statistics, streaming over images.

    Memory is bounded by ``max_candidates`` feature rows (in float64) at a
    time. An image shared by several queries is reduced once (its Gram), and
    its dot products with all its queries' texts come from one product.
    ``n_jobs`` threads reduce chunks in parallel (reads are serialised); each
    chunk fills its own rows, so the result does not depend on ``n_jobs``.
    """
    with open_cache(path) as cache:
        K, n_pairs = cache.K, cache.n_pairs
        gram = np.empty((cache.n_candidates, K + 1, K + 1), dtype=np.float64)
        a = np.empty((n_pairs, K + 1), dtype=np.float64)
        by_image = np.argsort(cache.sample_image, kind="stable")
        image_sorted = cache.sample_image[by_image]
        chunks = list(cache.iter_image_chunks(max_candidates=max_candidates))
        bar = progress_bar(total=cache.n_candidates, desc="reduce", unit="cand", enable=progress)
        t_start = time.perf_counter()
        read_lock = threading.Lock()

        def reduce_chunk(bounds):
            i0, i1 = bounds
            c0, c1 = int(cache.candidate_offsets[i0]), int(cache.candidate_offsets[i1])
            t0 = time.perf_counter()
            lo, hi = np.searchsorted(image_sorted, [i0, i1])
            samples = by_image[lo:hi]
            queries = np.unique(cache.sample_query[samples])
            with read_lock:  # HDF5 reads are serialised; the arithmetic below runs in parallel
                raw, experts = cache.read_candidates(c0, c1, dtype=None)
                text = cache.read_text(queries) if samples.size else None
            t_read = time.perf_counter() - t0
            gram[c0:c1], v, norm = candidate_gram(raw, experts)
            del raw, experts
            if samples.size:
                text = unit_rows(text)
                qpos = np.searchsorted(queries, cache.sample_query[samples])
                images = cache.sample_image[samples]
                # samples are sorted by image: one product per image with all its queries
                cuts = np.flatnonzero(np.diff(images)) + 1
                for grp in np.split(np.arange(samples.size), cuts):
                    img = images[grp[0]]
                    r0 = cache.candidate_offsets[img] - c0
                    r1 = cache.candidate_offsets[img + 1] - c0
                    dots = image_dots(v, norm, r0, r1, text[qpos[grp]])
                    for j, s in enumerate(samples[grp]):
                        a[cache.iou_offsets[s]:cache.iou_offsets[s + 1]] = dots[:, :, j]
            return c1 - c0, t_read

        t_read = 0.0
        with ThreadPoolExecutor(max_workers=max(1, int(n_jobs))) as pool:
            # each chunk fills its own rows: the numbers do not depend on n_jobs
            for n_done, t in pool.map(reduce_chunk, chunks):
                t_read += t
                bar.update(n_done)
        bar.close()
        # every text row must be valid, also those no sample uses (the format's rule)
        unused = np.setdiff1d(np.arange(cache.n_queries), cache.sample_query)
        for r in range(0, unused.size, 4096):
            cache.read_text(unused[r:r + 4096])
        return Stats(
            experts=tuple(cache.experts),
            gram=gram,
            a=a,
            candidate_offsets=cache.candidate_offsets.copy(),
            sample_image=cache.sample_image.copy(),
            sample_query=cache.sample_query.copy(),
            iou_offsets=cache.iou_offsets.copy(),
            iou=cache.iou.copy(),
            split=cache.split.copy(),
            source=cache.source.copy(),
            query_labels=cache.query_labels.copy(),
            cache_path=pathlib.Path(path).resolve(),
            timings={"read": t_read, "reduce": time.perf_counter() - t_start - t_read},
        )


_INDEX = {
    "images/candidate_offsets": "candidate_offsets",
    "samples/image": "sample_image",
    "samples/query": "sample_query",
    "samples/iou_offsets": "iou_offsets",
    "samples/iou": "iou",
}
_STRINGS = {"samples/split": "split", "samples/source": "source", "queries/label": "query_labels"}


def write_stats(stats: Stats, out) -> pathlib.Path:
    """Write ``stats`` to ``out`` atomically (temporary file, then rename)."""
    from qmsr_oracle._atomic import atomic_output

    out = pathlib.Path(out)
    with atomic_output(out) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = STATS_FORMAT
            f.attrs["version"] = STATS_VERSION
            f.attrs["experts"] = np.array(stats.experts, dtype=h5py.string_dtype())
            f.attrs["cache"] = str(stats.cache_path) if stats.cache_path else ""
            f.create_dataset("stats/gram", data=stats.gram, chunks=True, compression="gzip", compression_opts=1)
            f.create_dataset("stats/a", data=stats.a, chunks=True, compression="gzip", compression_opts=1)
            for name, attr in _INDEX.items():
                f.create_dataset(name, data=getattr(stats, attr))
            for name, attr in _STRINGS.items():
                f.create_dataset(name, data=np.asarray(getattr(stats, attr), dtype=object), dtype=h5py.string_dtype())
    return out


def read_stats(path) -> Stats:
    """Read a statistics file written by :func:`write_stats`."""
    path = pathlib.Path(path)
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != STATS_FORMAT:
                raise CacheError("not a qmsr-stats file", path=path, dataset="format")
            if int(f.attrs.get("version", -1)) != STATS_VERSION:
                raise CacheError(f"unsupported version {f.attrs.get('version')!r} (expected 1)", path=path, dataset="version")
            experts = tuple(str(e) for e in f.attrs["experts"])
            kw = {attr: f[name][()] for name, attr in _INDEX.items()}
            for name, attr in _STRINGS.items():
                kw[attr] = np.array([s.decode() if isinstance(s, bytes) else str(s) for s in f[name][()]], dtype=object)
            gram, a = f["stats/gram"][()], f["stats/a"][()]
            cache = str(f.attrs.get("cache", ""))
    except CacheError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise CacheError(f"unreadable statistics file ({type(exc).__name__}: {exc})".replace("\n", " "), path=path) from None
    expected = (kw["candidate_offsets"][-1], len(experts) + 1, len(experts) + 1)
    if gram.shape != expected:
        raise CacheError(f"shape {gram.shape} does not match the index datasets {expected}", path=path, dataset="stats/gram")
    if a.shape != (kw["iou"].shape[0], len(experts) + 1):
        raise CacheError(f"shape {a.shape} does not match `samples/iou`", path=path, dataset="stats/a")
    return Stats(experts=experts, gram=gram, a=a, cache_path=pathlib.Path(cache) if cache else None, **kw)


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


def load_stats(path, *, progress: bool = False) -> Stats:
    """Statistics of ``path``: read a statistics file, or reduce a cache."""
    if file_format(path) == STATS_FORMAT:
        return read_stats(path)
    return reduce_cache(path, progress=progress)
