"""Statistics for a command: a statistics file read, a sibling reused while fresh, or a cache reduced (:func:`load_stats`)."""

from __future__ import annotations

import os
import pathlib
import sys
import time

import numpy as np

from qmsr_oracle.cache import CacheError, open_cache
from qmsr_oracle.execution import current
from qmsr_oracle.stats._file import STATS_FORMAT, _header, file_format, read_rows, read_stats, stale_reason, write_stats
from qmsr_oracle.stats._identity import _identity_diff, cache_identity, sibling_stats
from qmsr_oracle.stats._model import Stats, _scope_refusal, _ScopeError, _split_iv, _subset
from qmsr_oracle.stats._reduce import _reduce_part, reduce_cache
from solvers.ragged import ragged_rows

__all__ = ["load_stats", "Source", "resolve_source", "read_source"]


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
    ex = current()
    return reduce_cache(path, split=want, progress=progress,
                        execution=ex.replace(journal=ex.journal.next_part() if ex.journal is not None else None))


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
    from qmsr_oracle._util.atomic import OutputError, check_out_file, replacing_silently

    try:
        check_out_file(sib, what="the statistics file")
        writable = None
    except OutputError as exc:
        writable = str(exc)
    _notice(f"{sib} is stale: {reason}; "
            + ("rebuilding it" if writable is None else f"reducing the cache instead ({writable})"))
    stats = reduce_cache(cache, split=scope, progress=progress, execution=current().replace(journal=None))
    if writable is None:
        try:
            with replacing_silently():  # the notice above says it is rebuilt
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



class Source:
    """What a ``solve`` reads: ``kind`` ("stats" or "cache"), ``path``, the split's ``rows`` and the index."""

    def __init__(self, kind, path, rows, experts, iou, iou_offsets, cache_rows, cache_path, identity):
        self.kind, self.path, self.rows, self.experts = kind, pathlib.Path(path), rows, tuple(experts)
        self.iou, self.iou_offsets, self.cache_rows = iou, iou_offsets, cache_rows
        self.cache_path, self.identity = cache_path, identity

    @property
    def task_source(self):
        return (self.kind, str(self.path.resolve()))  # absolute: a Dask worker may run in another folder

    def manifest(self) -> dict:
        return {"input": str(self.path.resolve()), "input_kind": self.kind, "input_identity": self.identity}


def resolve_source(src, split: str, *, progress=False) -> Source:
    """The file ``solve`` reads ``split`` from: a statistics file, the valid ``X.stats.h5`` beside a cache, or the cache.

    The same choices as :func:`qmsr_oracle.stats.load_stats` (a stale
    statistics file beside the cache is rebuilt first, with its notice).
    """

    src = pathlib.Path(src)
    path = None
    if file_format(src) == STATS_FORMAT:
        _refuse_stale(src)
        path, cache_path = src, None
    else:
        sib = sibling_stats(src)
        if sib.is_file():
            scope = _scope_of(sib) or "all"
            if scope == "all" or scope == split:
                if stale_reason(sib, src) is not None:
                    load_stats(src, split=split, progress=progress)  # rebuilds it, with its notice
                if stale_reason(sib, src) is None:
                    path, cache_path = sib, src.resolve()
    if path is not None:
        head = _header(path)
        if not (head["split"] == "all" or head["split"] == split):
            raise _ScopeError(_scope_refusal(head["split"], split, f"statistics file {path}"))
        st = read_rows(path, None, index_only=True)
        splits = st["split"]
        rows = np.arange(splits.size, dtype=np.int64) if split == "all" else np.flatnonzero(splits == split)
        rows = rows.astype(np.int64)
        cache_rows = rows.copy() if st["sample_index"] is None else st["sample_index"][rows]
        if cache_path is None:
            cache_path = pathlib.Path(head["cache"]) if head["cache"] else None
        return Source("stats", path, rows, st["experts"], st["iou"], st["iou_offsets"], cache_rows, cache_path,
                      cache_identity(path))
    with open_cache(src) as cache:
        rows = (np.arange(cache.n_samples) if split == "all" else np.flatnonzero(cache.split == split)).astype(np.int64)
        if split == "all":
            # every text row must be valid, also those no sample uses (the format's rule, as reduce_cache checks);
            # the workers read only their samples' rows
            unused = np.setdiff1d(np.arange(cache.n_queries), cache.sample_query)
            for r in range(0, unused.size, 4096):
                cache.read_text(unused[r:r + 4096])
        return Source("cache", src.resolve(), rows, cache.experts, cache.iou.copy(), cache.iou_offsets.copy(),
                      rows.copy(), src.resolve(), cache_identity(src))


def read_source(source, rows, timings):
    """``(G [pairs, K+1, K+1], a, iou, offsets)`` of the samples ``rows`` of ``source`` (seconds into ``timings``)."""
    kind, what = source
    if kind == "arrays":
        return what["G"], what["a"], what["iou"], what["offsets"]
    t0 = time.perf_counter()
    if kind == "stats-file":  # statistics the parent read from this file: the chunk's rows of it, if unchanged
        st = os.stat(what["path"])
        if (st.st_size, st.st_mtime_ns) != (what["size"], what["mtime_ns"]):
            raise CacheError("changed since this run read it (size or modification time); rerun the command",
                             path=what["path"])
        # read_rows takes sorted distinct rows: read those, then give the chunk's order (repeats included)
        rows, back = np.unique(np.asarray(what["rows"], dtype=np.int64), return_inverse=True)
        G, a, iou, offsets = read_rows(what["path"], rows)
        if not np.array_equal(back.ravel(), np.arange(rows.size)):  # out of order, or repeated
            pairs, offsets = ragged_rows(offsets, back.ravel())
            G, a, iou = G[pairs], a[pairs], iou[pairs]
        timings["read"] = time.perf_counter() - t0
        return G, a, iou, offsets
    if kind == "stats":
        out = read_rows(what, rows)
        timings["read"] = time.perf_counter() - t0
        return out

    with open_cache(what) as cache:
        sub = _subset(cache.candidate_offsets, cache.sample_image, cache.iou_offsets, rows)
        gram, a, t_read, t_reduce = _reduce_part(cache, sub.images, rows)
        timings["read"] = t_read
        timings["reduce"] = t_reduce
        pair_rows = sub.pair_rows
        offsets = sub.iou_offsets
        counts = np.diff(offsets)
        cand = np.repeat(sub.cand_offsets[sub.sample_image] - offsets[:-1], counts) + np.arange(offsets[-1])
        return gram[cand], a, cache.iou[pair_rows], offsets
