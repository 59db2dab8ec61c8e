"""The validating reader of a v1 feature cache: `open_cache` and `CacheReader`.

`open_cache` checks the structure of a file on open (attributes, datasets,
dtypes, shapes, offsets, indices, IoU, splits, links) without scanning the
features; the features are checked as they are read, or all at once by
`CacheReader.validate_features`. Every problem is a `CacheError` with a
one-line message naming the file, the dataset (or attribute) and the row.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import time

import h5py
import numpy as np

from qmsr_oracle._util.progress import progress_bar
from qmsr_oracle.cache.errors import _READ_ERRORS, _invalid, _reading
from qmsr_oracle.cache.rules import (
    _FEATURE_DTYPES, FORMAT, VERSION, _first_bad_iou, _first_bad_length, _first_bad_offset,
    _first_bad_split, _first_bad_vector, _first_out_of_range,
)
from solvers._validate import check_int

__all__ = ["CacheReader", "open_cache"]

_MAX_GAP = 64  # read_text: sorted rows at most this far apart are read as one slice


def _describe_dtype(dt) -> str:
    if h5py.check_string_dtype(dt) is not None:
        return "strings"
    base = h5py.check_vlen_dtype(dt)
    return f"variable-length {base}" if base is not None else str(dt)


_KINDS = {  # dtype rule per role: (test, what is required)
    "feature": (lambda dt: dt in _FEATURE_DTYPES, "float16 or float32"),
    "index": (lambda dt: dt.kind in "iu" and np.can_cast(dt, np.int64),
              "an integer type that fits int64"),
    "float": (lambda dt: dt.kind == "f", "a floating-point type"),
    "string": (lambda dt: h5py.check_string_dtype(dt) is not None, "strings"),
}


def _dataset(path, f, name, kind, layout, expect=None, *, required=True):
    """The dataset `name` after checking its dtype and shape; None if optional and absent.

    `layout` names the axes (``("n_candidates", "D")``); `expect` maps an axis to
    ``(length, source)`` where `source` says where the length comes from.
    """
    with _reading(path, name):
        obj = f.get(name)
        if obj is None:
            if required:
                raise _invalid(path, "required dataset is missing", dataset=name)
            return None
        if not isinstance(obj, h5py.Dataset):
            raise _invalid(path, "expected a dataset, found a group", dataset=name)
        test, want = _KINDS[kind]
        if not test(obj.dtype):
            raise _invalid(path, f"expected {want}, found {_describe_dtype(obj.dtype)}",
                             dataset=name)
        shape = obj.shape
        if shape is None or len(shape) != len(layout):
            found = "a null dataspace" if shape is None else f"shape {shape}"
            raise _invalid(path, f"expected a {len(layout)}-D array [{', '.join(layout)}], "
                                   f"found {found}", dataset=name)
        for axis, (length, source) in (expect or {}).items():
            if shape[axis] != length:
                label = layout[axis]
                raise _invalid(path, f"axis {axis} ({label}) has length {shape[axis]}, but "
                                       f"{source} gives {label} = {length}", dataset=name)
        return obj


def _read_array(path, name, ds, dtype):
    with _reading(path, name):
        out = np.asarray(ds[()], dtype=dtype)
    out.flags.writeable = False
    return out


def _read_strings(path, name, ds):
    with _reading(path, name):
        data = ds[()]
    try:
        values = [v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in data]
    except UnicodeDecodeError:
        row = next(i for i, v in enumerate(data) if isinstance(v, bytes) and not _is_utf8(v))
        raise _invalid(path, "string is not valid UTF-8", dataset=name, row=row) from None
    out = np.array(values, dtype=str) if values else np.array([], dtype=str)
    out.flags.writeable = False
    return out


def _is_utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _as_str(v):
    if isinstance(v, (bytes, np.bytes_)):
        with contextlib.suppress(UnicodeDecodeError):
            return bytes(v).decode("utf-8")
        return None
    if isinstance(v, str):
        # h5py decodes invalid UTF-8 with surrogateescape: such a name is not UTF-8
        try:
            v.encode("utf-8")
        except UnicodeEncodeError:
            return None
        return v
    return None


def _show(v) -> str:
    if isinstance(v, np.ndarray):
        return f"an array of shape {v.shape}"
    s = _as_str(v)
    if s is not None:
        return repr(s)
    return repr(v.item() if isinstance(v, np.generic) else v)


def _root_attrs(path, f):
    """The expert names, after checking ``format``, ``version`` and ``experts``."""
    values = {}
    for name in ("format", "version", "experts"):
        with _reading(path):
            if name not in f.attrs:
                raise _invalid(path, "required root attribute is missing", attribute=name)
            try:
                values[name] = f.attrs[name]
            except _READ_ERRORS as exc:
                raise _invalid(path, f"cannot read ({type(exc).__name__}: {exc})",
                                 attribute=name) from exc
    fmt, version, experts = values["format"], values["version"], values["experts"]
    if _as_str(fmt) != FORMAT:
        raise _invalid(path, f"expected {FORMAT!r}, found {_show(fmt)}", attribute="format")
    if not (isinstance(version, (int, np.integer)) and not isinstance(version, (bool, np.bool_))
            and version == VERSION):
        raise _invalid(path, f"expected {VERSION}, found {_show(version)} (this reader reads "
                               f"version {VERSION})", attribute="version")
    names = [_as_str(v) for v in np.ravel(experts)] if isinstance(experts, np.ndarray) else None
    if names is None or experts.ndim != 1 or None in names:
        raise _invalid(path, f"expected a 1-D array of strings, found {_show(experts)}",
                         attribute="experts")
    if not names:
        raise _invalid(path, "expected at least one expert name, found none", attribute="experts")
    return tuple(names)


def _check_objects(path, f):
    """Refuse anything that makes the file depend on other files or points nowhere.

    External links, soft links to no object, virtual datasets, datasets with
    external raw storage and datasets compressed with an unavailable filter.
    """
    links = []
    with _reading(path):
        f.visititems_links(lambda name, link: links.append((name, link)))
    # External links first, so that resolving a soft link never leaves the file.
    order = {h5py.ExternalLink: 0, h5py.HardLink: 1, h5py.SoftLink: 2}
    for name, link in sorted(links, key=lambda nl: (order.get(type(nl[1]), 3), nl[0])):
        with _reading(path, name):
            if isinstance(link, h5py.ExternalLink):
                raise _invalid(path, f"external link to `{link.filename}:{link.path}` is not "
                                       "allowed (a cache must be self-contained)", dataset=name)
            if isinstance(link, h5py.SoftLink):
                if f.get(name) is None:
                    raise _invalid(path, f"soft link to `{link.path}` points to no object in "
                                           "the file", dataset=name)
                continue
            if not isinstance(link, h5py.HardLink):
                raise _invalid(path, f"unsupported link type {type(link).__name__}", dataset=name)
            obj = f[name]
            if not isinstance(obj, h5py.Dataset):
                continue
            if obj.is_virtual:
                raise _invalid(path, "virtual datasets are not allowed (a cache must be "
                                       "self-contained)", dataset=name)
            if obj.external:
                raise _invalid(path, f"raw data stored in external file `{obj.external[0][0]}` "
                                       "is not allowed (a cache must be self-contained)",
                                 dataset=name)
            plist = obj.id.get_create_plist()
            for i in range(plist.get_nfilters()):
                code, _, _, filter_name = plist.get_filter(i)
                if not h5py.h5z.filter_avail(code):
                    raise _invalid(path, f"compressed with HDF5 filter {code} "
                                           f"({_as_str(filter_name)}), which is not available",
                                     dataset=name)


def _open_h5(path):
    if not path.exists():
        raise _invalid(path, "no such file")
    if not path.is_file():
        raise _invalid(path, "not a regular file")
    try:
        return h5py.File(path, "r")
    except _READ_ERRORS as exc:
        try:
            is_hdf5 = h5py.is_hdf5(path)
        except _READ_ERRORS:
            is_hdf5 = True
        if not is_hdf5:
            raise _invalid(path, "not an HDF5 file (no HDF5 signature)") from exc
        raise _invalid(path, f"truncated or corrupt HDF5 file ({exc})") from exc


def _gather_rows(ds, rows):
    """``ds[rows]`` for sorted unique `rows`, read as few contiguous slices."""
    out = np.empty((len(rows),) + ds.shape[1:], dtype=ds.dtype)
    if not len(rows):
        return out
    cuts = np.flatnonzero(np.diff(rows) > _MAX_GAP) + 1
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(rows)]):
        lo, hi = int(rows[a]), int(rows[b - 1]) + 1
        block = ds[lo:hi]
        out[a:b] = block if hi - lo == b - a else block[rows[a:b] - lo]
    return out


#: What :meth:`CacheReader._load` reads and validates (besides the feature datasets' handles); all read-only.
_INDEX_FIELDS = ("experts", "K", "n_candidates", "D", "n_queries", "feature_dtype", "n_images", "n_samples",
                 "n_pairs", "candidate_offsets", "sample_image", "sample_query", "iou_offsets", "iou",
                 "query_labels", "image_ids", "has_split", "split", "source")

#: The validated index of the files this process opened last (a worker opens its cache once per chunk task),
#: keyed by the file's identity: path, device, inode, size, modification and change times. A file replaced
#: or rewritten since (``cp -p`` makes a new inode; any write sets the change time, which no user can set,
#: to the current time) is read and validated again. Only a file whose change time lies at least
#: :data:`_SETTLED_NS` before its validation is remembered: a later write then carries a later change time
#: whatever the file system's timestamp granularity.
_VALIDATED: dict = {}
_VALIDATED_MAX = 4
_SETTLED_NS = 2_000_000_000


def _file_key(path: pathlib.Path):
    """The file's identity, or None when it changed too recently to be told apart from a later change."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    if time.time_ns() - st.st_ctime_ns < _SETTLED_NS:
        return None
    return (str(path.resolve()), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _remember(key, fields: dict) -> None:
    _VALIDATED.pop(key, None)
    _VALIDATED[key] = fields
    while len(_VALIDATED) > _VALIDATED_MAX:
        _VALIDATED.pop(next(iter(_VALIDATED)))


class CacheReader:
    """A v1 feature cache opened read-only, structure validated (see `open_cache`).

    The index datasets, labels, splits and IoU are held in memory (read-only
    arrays); the features stay on disk and are read by `read_candidates` and
    `read_text`, validated as they are read.

    Attributes
    ----------
    path : pathlib.Path
    experts : tuple of str
        The K expert names; expert index e = 0..K-1.
    K, D : int
        Number of experts and feature dimension.
    feature_dtype : numpy.dtype
        Widest stored feature dtype (float16 or float32); reads return float32.
    n_images, n_candidates, n_queries, n_samples, n_pairs : int
    candidate_offsets : ndarray of int64, shape (n_images + 1,)
        Image i owns candidate rows ``candidate_offsets[i]:candidate_offsets[i+1]``.
    image_ids : ndarray of str, shape (n_images,), or None
    query_labels : ndarray of str, shape (n_queries,)
    sample_image, sample_query : ndarray of int64, shape (n_samples,)
    iou_offsets : ndarray of int64, shape (n_samples + 1,)
        Sample s owns ``iou[iou_offsets[s]:iou_offsets[s+1]]``, one IoU per
        candidate of its image, in the image's candidate order.
    iou : ndarray of float32, shape (n_pairs,)
        Finite and in [0, 1].
    split : ndarray of str, shape (n_samples,)
        ``train``, ``val`` or ``test``; all ``test`` when ``samples/split`` is absent.
    has_split : bool
        Whether the file has ``samples/split``.
    source : ndarray of str, shape (n_samples,)
        Source data set name; ``""`` where ``samples/source`` is absent.
    """

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self._file = None
        self._file = _open_h5(self.path)
        try:
            key = _file_key(self.path)
            known = _VALIDATED.get(key) if key is not None else None
            if known is None:
                self._load()
                if key is not None:
                    _remember(key, {name: getattr(self, name) for name in _INDEX_FIELDS})
            else:  # this very file was opened and validated in this process: its index as read then
                self.__dict__.update(known)
                f = self._file
                self._raw, self._experts, self._text = f["candidates/raw"], f["candidates/experts"], f["queries/text"]
        except BaseException:
            self.close()
            raise

    def _load(self):
        f, p = self._file, self.path
        _check_objects(p, f)
        self.experts = _root_attrs(p, f)
        self.K = K = len(self.experts)
        raw_src = "`candidates/raw`"
        self._raw = _dataset(p, f, "candidates/raw", "feature", ("n_candidates", "D"))
        self.n_candidates, self.D = n_cand, D = self._raw.shape
        if D == 0:
            raise _invalid(p, "feature dimension D is 0", dataset="candidates/raw")
        self._experts = _dataset(p, f, "candidates/experts", "feature", ("n_candidates", "K", "D"),
                                 {0: (n_cand, raw_src), 1: (K, "attribute `experts`"),
                                  2: (D, raw_src)})
        self._text = _dataset(p, f, "queries/text", "feature", ("n_queries", "D"),
                              {1: (D, raw_src)})
        self.n_queries = n_queries = self._text.shape[0]
        self.feature_dtype = np.result_type(self._raw.dtype, self._experts.dtype, self._text.dtype)

        offs = _dataset(p, f, "images/candidate_offsets", "index", ("n_images + 1",))
        if offs.shape[0] == 0:
            raise _invalid(p, "has no elements; it needs n_images + 1 (a single 0 when there "
                                "are no images)", dataset="images/candidate_offsets")
        self.n_images = n_images = offs.shape[0] - 1
        labels = _dataset(p, f, "queries/label", "string", ("n_queries",),
                          {0: (n_queries, "`queries/text`")})
        image = _dataset(p, f, "samples/image", "index", ("n_samples",))
        self.n_samples = n_samples = image.shape[0]
        by_samples = {0: (n_samples, "`samples/image`")}
        query = _dataset(p, f, "samples/query", "index", ("n_samples",), by_samples)
        iou_offs = _dataset(p, f, "samples/iou_offsets", "index", ("n_samples + 1",),
                            {0: (n_samples + 1, "`samples/image`")})
        iou = _dataset(p, f, "samples/iou", "float", ("n_pairs",))
        self.n_pairs = iou.shape[0]
        ids = _dataset(p, f, "images/id", "string", ("n_images",),
                       {0: (n_images, "`images/candidate_offsets`")}, required=False)
        split = _dataset(p, f, "samples/split", "string", ("n_samples",), by_samples,
                         required=False)
        source = _dataset(p, f, "samples/source", "string", ("n_samples",), by_samples,
                          required=False)

        def check(name, problem):
            if problem is not None:
                raise _invalid(p, problem[1], dataset=name, row=problem[0])

        self.candidate_offsets = _read_array(p, "images/candidate_offsets", offs, np.int64)
        check("images/candidate_offsets", _first_bad_offset(
            self.candidate_offsets, n_cand, "the number of rows of `candidates/raw`"))
        self.sample_image = _read_array(p, "samples/image", image, np.int64)
        check("samples/image", _first_out_of_range(self.sample_image, n_images, "image"))
        self.sample_query = _read_array(p, "samples/query", query, np.int64)
        check("samples/query", _first_out_of_range(self.sample_query, n_queries, "query"))
        self.iou_offsets = _read_array(p, "samples/iou_offsets", iou_offs, np.int64)
        check("samples/iou_offsets", _first_bad_offset(
            self.iou_offsets, self.n_pairs, "the length of `samples/iou`"))
        check("samples/iou_offsets", _first_bad_length(
            np.diff(self.iou_offsets), self.candidate_counts, self.sample_image))
        # the range is checked on the stored values: a float64 1 + 2**-30 must not
        # round into [0, 1] by the cast to float32
        stored = _read_array(p, "samples/iou", iou, None)
        check("samples/iou", _first_bad_iou(stored))
        self.iou = stored if stored.dtype == np.float32 else _read_array(p, "samples/iou", iou, np.float32)
        self.query_labels = _read_strings(p, "queries/label", labels)
        self.image_ids = None if ids is None else _read_strings(p, "images/id", ids)
        self.has_split = split is not None
        if split is None:
            self.split = np.full(n_samples, "test")
        else:
            self.split = _read_strings(p, "samples/split", split)
            check("samples/split", _first_bad_split(self.split))
        self.source = (np.full(n_samples, "") if source is None
                       else _read_strings(p, "samples/source", source))
        for a in (self.split, self.source):
            a.flags.writeable = False

    # -- optional synthetic ground truth

    @property
    def generator_version(self) -> int | None:
        """The root attribute ``generator_version`` of a synthetic cache (None where absent)."""
        self._require_open()
        with _reading(self.path):
            value = self._file.attrs.get("generator_version")
        if value is None:
            return None
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
            raise _invalid(self.path, f"expected a positive integer, found {_show(value)}",
                           attribute="generator_version")
        return int(value)

    def visible_ground_truth(self):
        """``samples/visible_expert`` (int64) and ``samples/visible_gain`` (float32), [n_pairs] each; None if absent.

        A synthetic cache of generator version 2 (``docs/formats/cache.md``): per pair, the expert whose
        visible effect on the sample's label is the largest, and that effect at full strength.
        """
        self._require_open()
        f, p = self._file, self.path
        names = ("samples/visible_expert", "samples/visible_gain")
        with _reading(p):
            present = [name in f for name in names]
        if not any(present):
            return None
        if not all(present):
            missing = names[present.index(False)]
            raise _invalid(p, "missing: the visible ground truth needs both datasets", dataset=missing)
        by_pairs = {0: (self.n_pairs, "`samples/iou`")}
        expert = _read_array(p, names[0], _dataset(p, f, names[0], "index", ("n_pairs",), by_pairs), np.int64)
        bad = _first_out_of_range(expert, self.K, "expert")
        if bad is not None:
            raise _invalid(p, bad[1], dataset=names[0], row=bad[0])
        gain = _read_array(p, names[1], _dataset(p, f, names[1], "float", ("n_pairs",), by_pairs), np.float32)
        if not np.isfinite(gain).all():
            raise _invalid(p, "not finite", dataset=names[1], row=int(np.argmax(~np.isfinite(gain))))
        return expert, gain

    # -- features

    @property
    def candidate_counts(self) -> np.ndarray:
        """Number of candidates of each image, int64 [n_images]."""
        return np.diff(self.candidate_offsets)

    def _require_open(self):
        if self._file is None:
            raise ValueError(f"the cache reader of `{self.path}` is closed")

    def _features(self, name, ds, start, stop, dtype=np.float32):
        """Rows ``start:stop`` of a feature dataset, validated, as ``dtype`` (None: as stored).

        Validation runs on the stored values (float16 has a fast bit test);
        the conversion uses torch, several times faster than numpy's
        float16 -> float32 cast.
        """
        with _reading(self.path, name):
            x = ds[start:stop]
        x = np.asarray(x)
        if x.dtype not in (np.float16, np.float32):
            x = x.astype(np.float32)
        bad = _first_bad_vector(x)
        if bad is not None:
            index, reason = bad
            raise _invalid(self.path, reason, dataset=name, row=start + int(index[0]),
                             expert=int(index[1]) if x.ndim == 3 else None)
        if dtype is None or x.dtype == np.dtype(dtype):
            return x
        import torch

        return torch.from_numpy(np.ascontiguousarray(x)).to(getattr(torch, np.dtype(dtype).name)).numpy()

    def read_candidates(self, start: int, stop: int, *, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
        """Raw and expert features of candidate rows ``start:stop``, as float32.

        ``dtype=None`` returns them as stored (float16 or float32), validated.

        Parameters
        ----------
        start, stop : int
            ``0 <= start <= stop <= n_candidates``; image i is rows
            ``candidate_offsets[i]:candidate_offsets[i+1]``.

        Returns
        -------
        raw : ndarray of float32, shape (stop - start, D)
            :math:`R_c` (not normalised).
        experts : ndarray of float32, shape (stop - start, K, D)
            :math:`E_{c,e}` (not normalised).

        Raises
        ------
        CacheError
            A non-finite or all-zero vector; the message names the dataset and
            the absolute row (for experts ``row i (expert e)``).
        """
        self._require_open()
        start, stop = self._range_iv(start, stop)
        raw = self._features("candidates/raw", self._raw, start, stop, dtype)
        experts = self._features("candidates/experts", self._experts, start, stop, dtype)
        return raw, experts

    def _range_iv(self, start, stop):
        for name, v in (("start", start), ("stop", stop)):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"`{name}` must be an integer, found {type(v).__name__}")
        if not 0 <= start <= stop <= self.n_candidates:
            raise ValueError(f"`start`, `stop` must satisfy 0 <= start <= stop <= n_candidates = "
                             f"{self.n_candidates}, found {start}, {stop}")
        return int(start), int(stop)

    def read_text(self, rows) -> np.ndarray:
        """Text features of query `rows`, as float32 [len(rows), D] in the given order.

        `rows` may be in any order and repeat; each distinct row is read once,
        nearby rows as one contiguous slice.

        Raises
        ------
        CacheError
            A non-finite or all-zero text vector (``queries/text`` row r).
        """
        self._require_open()
        rows = self._rows_iv(rows)
        unique, inverse = np.unique(rows, return_inverse=True)
        with _reading(self.path, "queries/text"):
            x = np.asarray(_gather_rows(self._text, unique), dtype=np.float32)
        bad = _first_bad_vector(x)
        if bad is not None:
            raise _invalid(self.path, bad[1], dataset="queries/text", row=unique[bad[0][0]])
        return x if np.array_equal(unique, rows) else x[inverse]

    def _rows_iv(self, rows):
        rows = np.asarray(rows)
        if rows.size == 0:
            rows = rows.astype(np.int64)
        if rows.ndim != 1 or rows.dtype.kind not in "iu":
            raise TypeError(f"`rows` must be a 1-D array of integers, found {rows.dtype} array of "
                            f"shape {rows.shape}")
        bad = _first_out_of_range(rows, self.n_queries, "query")
        if bad is not None:
            raise ValueError(f"`rows` row {bad[0]}: {bad[1]}")
        return rows.astype(np.int64, copy=False)

    def iter_image_chunks(self, *, max_candidates: int = 16384):
        """Consecutive image ranges ``(image_start, image_stop)`` covering every image once.

        Greedy: each chunk takes as many further images as fit in
        `max_candidates` candidates in total; an image with more candidates is
        a chunk on its own. Reading ``read_candidates(candidate_offsets[i0],
        candidate_offsets[i1])`` per chunk bounds the memory of a loop.
        """
        step = check_int(max_candidates, "max_candidates", low=1)
        offsets = self.candidate_offsets

        def chunks():
            i = 0
            while i < self.n_images:
                j = int(np.searchsorted(offsets, offsets[i] + step, side="right")) - 1
                j = max(j, i + 1)
                yield i, j
                i = j

        return chunks()

    def validate_features(self, *, max_candidates: int = 16384, progress: bool = False) -> None:
        """Read every feature vector once (in chunks) and check it is finite and non-zero.

        Raises
        ------
        CacheError
            The first bad vector, by dataset and row.
        """
        self._require_open()
        step = check_int(max_candidates, "max_candidates", low=1)
        text_step = step * (self.K + 1)  # a text row is K + 1 times smaller than a candidate
        with progress_bar(total=self.n_queries + self.n_candidates, desc="validate", unit="row",
                          enable=progress) as bar:
            for start in range(0, self.n_queries, text_step):
                stop = min(start + text_step, self.n_queries)
                self._features("queries/text", self._text, start, stop)
                bar.update(stop - start)
            for start in range(0, self.n_candidates, step):
                stop = min(start + step, self.n_candidates)
                self.read_candidates(start, stop)
                bar.update(stop - start)

    # -- lifetime

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._file is not None:
            with contextlib.suppress(*_READ_ERRORS):
                self._file.close()
            self._file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __reduce__(self):  # a worker process reopens (and re-checks) the file by path
        return open_cache, (self.path,)

    def __repr__(self):
        return (f"CacheReader('{self.path}', experts={self.K}, D={self.D}, "
                f"images={self.n_images}, candidates={self.n_candidates}, "
                f"queries={self.n_queries}, samples={self.n_samples})")


def open_cache(path) -> CacheReader:
    """Open a v1 feature cache read-only and validate its structure.

    Cheap checks only (no feature scan): root attributes ``format``,
    ``version``, ``experts``; presence, dtype and shape of every dataset; that
    the offsets tile their arrays,

    .. math::

        0 = o_0 \\le o_1 \\le \\dots \\le o_{n} = N,

    that sample indices are in range, that each sample has one IoU per
    candidate of its image, that IoU is in [0, 1] and that splits are
    ``train``/``val``/``test``. External links, dangling soft links, virtual
    datasets and external raw storage are refused. Features are checked as
    they are read (`CacheReader.read_candidates`, `CacheReader.read_text`) or
    all at once (`CacheReader.validate_features`).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    CacheReader
        Also a context manager that closes the file.

    Raises
    ------
    CacheError
        With a one-line message naming the file, dataset or attribute, and row.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> import numpy as np
    >>> from qmsr_oracle.cache import write_cache
    >>> rng = np.random.default_rng(0)
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = write_cache(pathlib.Path(tmp) / "tiny.h5", experts=["a", "b"],
    ...         candidate_offsets=[0, 2, 5], raw=rng.normal(size=(5, 4)),
    ...         expert_features=rng.normal(size=(5, 2, 4)), text=rng.normal(size=(1, 4)),
    ...         labels=["fish"], sample_image=[1], sample_query=[0],
    ...         iou=[0.0, 0.5, 0.9])
    ...     with open_cache(path) as cache:
    ...         raw, experts = cache.read_candidates(2, 5)
    ...         print(cache.n_images, cache.n_candidates, experts.shape, cache.split)
    2 5 (3, 2, 4) ['test']
    """
    return CacheReader(path)
