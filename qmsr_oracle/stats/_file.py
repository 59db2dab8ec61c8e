"""The statistics file (HDF5): :func:`write_stats`, :func:`read_stats`, row reads and the header."""

from __future__ import annotations

import os
import pathlib

import h5py
import numpy as np

from qmsr_oracle._util.atomic import atomic_output
from qmsr_oracle._util.h5rows import write_rows
from qmsr_oracle.cache import CacheError, open_cache
from qmsr_oracle.execution import Execution, current
from qmsr_oracle.execution.journal import partial_path
from qmsr_oracle.stats._identity import _IDENTITY_ATTRS, FEATURES_ATTR, _identity_diff
from qmsr_oracle.stats._model import (
    SPLITS,
    Stats,
    _compose,
    _scope_refusal,
    _ScopeError,
    _split_iv,
    _subset,
    _subset_index,
)
from qmsr_oracle.stats._reduce import _index_of, _plan_reduction, _run_reduction

__all__ = ["STATS_FORMAT", "STATS_VERSION", "REDUCTION", "reduce_to_file", "stale_reason", "write_stats", "read_rows",
           "read_stats", "file_format"]


STATS_FORMAT = "qmsr-stats"


STATS_VERSION = 1


#: How the statistics were computed. A sibling statistics file made by another reduction is rebuilt
#: (one-line notice): the exact-dot reduction (``docs/theory/exact-dots.md``) computes the text cosines as
#: ``dot(v, t) / (|v| |t|)`` from the stored vectors, which differs in the last bit from the earlier
#: fixed-order sum over unit vectors, so an old file would not give a fresh reduction's bits.
REDUCTION = "exact-dots-1"


def reduce_to_file(path, out, *, split: str = "all", max_candidates: int = 4096, execution: Execution | None = None,
                   progress: bool = False) -> dict:
    """``write_stats(reduce_cache(path, ...), out)``, streamed: the statistics are never held in memory (issue 12 §4).

    The temporary output (:func:`qmsr_oracle._util.atomic.atomic_output`; inside
    the execution's journal's folder when there is one, :meth:`~qmsr_oracle.execution.journal.Journal.partial`)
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
    split = _split_iv(split)
    ex = current() if execution is None else execution
    journal = ex.journal
    path, out = pathlib.Path(path), pathlib.Path(out)
    with open_cache(path) as cache:
        K1 = cache.K + 1
        rp = _plan_reduction(cache, path, split, ex.chunk_size, max_candidates, journal)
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

                timings = _run_reduction(rp, put_gram, put_a, execution=ex, progress=progress)
        return {"n_samples": head.n_samples, "timings": timings}


def _header(path) -> dict:
    """The root attributes of a statistics file that say what it holds and where it came from."""
    with h5py.File(path, "r") as f:
        return _header_of(f)


def _header_of(f) -> dict:
    attrs = {k: f.attrs[k] for k in ("format", "split", "cache", "reduction", *_IDENTITY_ATTRS.values(), FEATURES_ATTR)
             if k in f.attrs}
    out = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in attrs.items()}
    out["split"] = str(out.get("split", "all"))
    out["cache"] = str(out.get("cache", ""))
    if all(a in out for a in _IDENTITY_ATTRS.values()):
        out["identity"] = {"size": int(out["cache_size"]), "mtime_ns": int(out["cache_mtime_ns"]),
                           "fingerprint": str(out["cache_fingerprint"])}
        if FEATURES_ATTR in out:
            out["identity"]["features"] = str(out[FEATURES_ATTR])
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
    return _identity_diff(head["identity"], cache, require_features=True)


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
        if stats.cache_identity.get("features") is not None:
            f.attrs[FEATURES_ATTR] = stats.cache_identity["features"]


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
    :mod:`qmsr_oracle.oracle._chunked`); the values are those of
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

