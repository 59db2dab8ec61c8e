"""The identity of a cache (size, modification time, content fingerprint) that a statistics file records."""

from __future__ import annotations

import hashlib
import os
import pathlib

import h5py
import numpy as np

__all__ = ["cache_identity", "features_digest", "FEATURES_DIGEST", "sibling_stats"]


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


#: The feature datasets the features digest samples (:func:`features_digest`).
_FEATURE_DATA = ("candidates/raw", "candidates/experts", "queries/text")


#: Rows of each feature dataset the features digest reads: this many, evenly spaced, first and last included.
_FEATURE_ROWS = 32


#: What the features digest is (recorded beside it: a file with another scheme is not compared bit for bit).
FEATURES_DIGEST = f"sha256-rows{_FEATURE_ROWS}-layout-1"


def _layout(ds) -> bytes:
    """A dataset's storage layout: shape, dtype, chunks, filters, fill value and the bytes it occupies in the file.

    The storage size of a compressed dataset changes with almost any change
    of its values; that of an uncompressed one only with its shape.
    """
    fill = ds.fillvalue
    fields = (ds.shape, ds.dtype.str, ds.chunks, ds.compression, ds.compression_opts, ds.shuffle, ds.fletcher32,
              ds.scaleoffset, None if fill is None else np.asarray(fill).tobytes().hex(), ds.id.get_storage_size())
    return repr(fields).encode()


def features_digest(path) -> str:
    """A SHA-256 of a fixed sample of the feature rows and of the feature datasets' storage layouts.

    For each of ``candidates/raw``, ``candidates/experts`` and
    ``queries/text``: its layout (:func:`_layout`) and the bytes of
    ``_FEATURE_ROWS`` rows, evenly spaced over the dataset (first and last
    included), as stored. Cheap (a few hundred rows read, whatever the size
    of the cache), and it tells a re-extracted cache copied with ``cp -p``
    or ``rsync -t`` (same size, modification time and index) from the one
    reduced, unless the features changed only in rows it does not read and
    the datasets are stored uncompressed (``docs/formats/statistics.md``).
    ``""`` when the file cannot be read as HDF5.
    """
    h = hashlib.sha256(FEATURES_DIGEST.encode())
    try:
        with h5py.File(path, "r") as f:
            for name in _FEATURE_DATA:
                ds = f.get(name)
                if not isinstance(ds, h5py.Dataset) or ds.ndim == 0:
                    h.update(f"{name}: none\n".encode())
                    continue
                h.update(name.encode() + b": " + _layout(ds) + b"\n")
                n = ds.shape[0]
                rows = np.unique(np.linspace(0, n - 1, min(n, _FEATURE_ROWS)).round().astype(np.int64)) if n else []
                for r in rows:
                    h.update(np.ascontiguousarray(ds[int(r)]).data)
                h.update(b"\n")
        return h.hexdigest()
    except (OSError, KeyError, ValueError, TypeError, RuntimeError):
        return ""


_IDENTITY_ATTRS = {"size": "cache_size", "mtime_ns": "cache_mtime_ns", "fingerprint": "cache_fingerprint"}


#: The optional attribute holding the features digest (files written before it lack it).
FEATURES_ATTR = "cache_features_digest"


_IDENTITY_WORDS = {"fingerprint": "content", "size": "size", "mtime_ns": "modification time"}


def _identity_diff(recorded: dict | None, cache, *, require_features: bool = False) -> str | None:
    """What differs between a recorded identity and the cache's now, as a phrase (None: nothing).

    The features digest (:func:`features_digest`) is compared when the
    identity records one; ``require_features``: an identity without one is
    not enough (a statistics file beside its cache, rebuilt then).
    """
    if recorded is None:
        return f"it records no identity of its cache {cache} (an older version wrote it)"
    now = cache_identity(cache)
    diffs = [word for key, word in _IDENTITY_WORDS.items() if recorded.get(key) != now[key]]
    if diffs:
        return f"{cache} changed since it was reduced ({', '.join(diffs)})"
    if recorded.get("features") is None:
        if require_features:
            return f"it records no digest of the features of {cache} (an older version wrote it)"
        return None
    if recorded["features"] != features_digest(cache):
        return f"the features of {cache} changed since it was reduced (its features digest differs)"
    return None


def sibling_stats(cache) -> pathlib.Path:
    """The statistics file beside a cache: ``X.stats.h5`` for ``X.h5``."""
    cache = pathlib.Path(cache)
    return cache.with_name(cache.stem + ".stats.h5")

