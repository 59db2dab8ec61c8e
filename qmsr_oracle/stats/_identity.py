"""The identity of a cache (size, modification time, content fingerprint) that a statistics file records."""

from __future__ import annotations

import hashlib
import os
import pathlib

import h5py
import numpy as np

__all__ = ["cache_identity", "sibling_stats"]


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

