"""Feature cache, version 1: a validating reader and two atomic writers.

The format (``docs/cache-format.md``) stores, for every image, the features of
its C candidate masks under the raw image (:math:`R_c`) and under each of the K
enhancement experts (:math:`E_{c,e}`), the text feature :math:`T` of every
query, and for every image--query sample the IoU :math:`Y_c` of each candidate
with the query's ground-truth object (the graded relevance of the paper's
Problem Formulation; the oracle fuses and scores these features, Eqs. (9)--(10)).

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
import re
import secrets

import h5py
import numpy as np

from qmsr_oracle._progress import progress_bar

__all__ = ["CacheError", "CacheReader", "CacheWriter", "open_cache", "write_cache",
           "FORMAT", "VERSION", "SPLITS"]

FORMAT = "qmsr-cache"
VERSION = 1
SPLITS = ("train", "val", "test")

_FEATURE_DTYPES = (np.dtype(np.float16), np.dtype(np.float32))
_STR = h5py.string_dtype()  # variable-length UTF-8
# Everything h5py or numpy may raise on a damaged file; converted to CacheError.
_READ_ERRORS = (OSError, RuntimeError, LookupError, TypeError, ValueError, ArithmeticError,
                MemoryError)
_MAX_GAP = 64  # read_text: sorted rows at most this far apart are read as one slice
_TEXT_CHUNK_ROWS = 256  # queries are few: keep the padding of the last text chunk small


def _one_line(text) -> str:
    return re.sub(r"\s*[\r\n]+\s*", " ", str(text)).strip()


class CacheError(ValueError):
    """An invalid feature cache.

    ``str(err)`` is one line, for example
    ``invalid cache `x.h5`: `queries/text` row 17: non-finite value``.

    Parameters
    ----------
    reason : str
        What is wrong (newlines are folded into spaces).
    path : str or os.PathLike
        The file (keyword-only, like the location arguments below).
    dataset, row, expert, attribute : optional
        Where: stored as the attributes of the same names.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    dataset : str or None
        The dataset at fault (HDF5 path without the leading ``/``), or the
        name of the root attribute at fault.
    row : int or None
        The row (index along axis 0) of `dataset` at fault.
    expert : int or None
        The expert index (axis 1 of ``candidates/experts``) at fault.
    attribute : str or None
        The root attribute at fault (``format``, ``version`` or ``experts``);
        None when the fault is in a dataset.
    """

    def __init__(self, reason, *, path, dataset=None, row=None, expert=None, attribute=None):
        self.path = pathlib.Path(path)
        self.dataset = attribute if attribute is not None else dataset
        self.attribute = attribute
        self.row = None if row is None else int(row)
        self.expert = None if expert is None else int(expert)
        where = ""
        if attribute is not None:
            where = f"attribute `{attribute}`: "
        elif dataset is not None:
            at = "" if row is None else f" row {self.row}"
            at += "" if expert is None else f" (expert {self.expert})"
            where = f"`{dataset}`{at}: "
        super().__init__(_one_line(f"invalid cache `{os.fspath(path)}`: {where}{reason}"))

    def __reduce__(self):  # picklable across joblib workers
        return _rebuild_cache_error, (str(self), self.path, self.dataset, self.row, self.expert,
                                      self.attribute)


def _invalid(path, reason, **where) -> CacheError:
    return CacheError(reason, path=path, **where)


def _rebuild_cache_error(message, path, dataset, row, expert, attribute):
    err = CacheError.__new__(CacheError)
    ValueError.__init__(err, message)
    err.path, err.dataset, err.row = path, dataset, row
    err.expert, err.attribute = expert, attribute
    return err


@contextlib.contextmanager
def _reading(path, dataset=None):
    """Turn any h5py/numpy failure inside the block into a `CacheError`."""
    try:
        yield
    except CacheError:
        raise
    except _READ_ERRORS as exc:
        reason = f"cannot read ({type(exc).__name__}: {exc})"
        raise _invalid(path, reason, dataset=dataset) from exc


# ----------------------------------------------------------------------------- checks


def _first_bad_vector(x):
    """``(index, reason)`` of the first non-finite or all-zero vector along the last axis, or None.

    float32 and wider: one pass of max and one of min; NaN propagates through
    both, +-inf shows in one of them, and a vector is zero iff both are zero.
    float16 (whose reductions numpy emulates slowly): the largest magnitude bit
    pattern ``bits & 0x7FFF`` is 0 iff the vector is zero and at least 0x7C00
    (all-ones exponent) iff some entry is inf or NaN.
    """
    if x.dtype == np.float16:
        top = (x.view(np.uint16) & np.uint16(0x7FFF)).max(axis=-1)
        bad = (top == 0) | (top >= 0x7C00)
    else:
        hi, lo = x.max(axis=-1), x.min(axis=-1)
        bad = ~(np.isfinite(hi) & np.isfinite(lo) & ((hi != 0) | (lo != 0)))
    if not bad.any():
        return None
    index = np.unravel_index(int(np.argmax(bad)), bad.shape)
    return index, ("non-finite value" if not np.isfinite(x[index]).all() else "zero vector")


def _first_bad_iou(iou):
    """``(row, reason)`` of the first IoU that is NaN or outside [0, 1], or None."""
    bad = ~((iou >= 0) & (iou <= 1))
    if not bad.any():
        return None
    row = int(np.argmax(bad))
    v = float(iou[row])
    return row, (f"non-finite IoU {v}" if not np.isfinite(v) else f"IoU {v:.6g} is outside [0, 1]")


def _first_bad_offset(offsets, total, total_name):
    """``(row, reason)`` where `offsets` fail to tile ``range(total)``, or None."""
    if offsets[0] != 0:
        return 0, f"first offset is {offsets[0]}, expected 0"
    down = np.flatnonzero(offsets[1:] < offsets[:-1])
    if down.size:
        r = int(down[0]) + 1
        return r, f"offsets decrease ({offsets[r]} after {offsets[r - 1]})"
    if offsets[-1] != total:
        return len(offsets) - 1, f"last offset is {offsets[-1]}, expected {total} ({total_name})"
    return None


def _first_out_of_range(index, n, what):
    bad = (index < 0) | (index >= n)
    if not bad.any():
        return None
    row = int(np.argmax(bad))
    return row, f"{what} index {index[row]} is out of range [0, {n})"


def _first_bad_length(lengths, counts, image):
    """``(sample, reason)`` of the first sample whose IoU count differs from its image's."""
    bad = np.flatnonzero(lengths != counts[image])
    if not bad.size:
        return None
    s = int(bad[0])
    return s, (f"sample {s} has {lengths[s]} IoU values but its image {image[s]} has "
               f"{counts[image[s]]} candidates")


def _first_bad_split(split):
    bad = ~np.isin(split, SPLITS)
    if not bad.any():
        return None
    row = int(np.argmax(bad))
    return row, f"split {str(split[row])!r} is not one of 'train', 'val', 'test'"


# ----------------------------------------------------------------------------- reader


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


def _positive_int_iv(name, value):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"`{name}` must be an integer, found {type(value).__name__}")
    if value < 1:
        raise ValueError(f"`{name}` must be at least 1, found {value}")
    return int(value)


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
            self._load()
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
        step = _positive_int_iv("max_candidates", max_candidates)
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
        step = _positive_int_iv("max_candidates", max_candidates)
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


# ----------------------------------------------------------------------------- writer


def _strings_iv(name, values, n):
    if values is None:
        return None
    if isinstance(values, (str, bytes)):
        raise TypeError(f"`{name}` must be a sequence of strings, found a single string")
    values = list(values)
    if len(values) != n:
        raise ValueError(f"`{name}` must have {n} entries, found {len(values)}")
    for row, v in enumerate(values):
        if not isinstance(v, str):
            raise TypeError(f"`{name}` row {row}: expected a string, found {type(v).__name__}")
    return np.array(values, dtype=object)


def _index_iv(name, values, *, ndim=1):
    a = np.asarray(values)
    if a.size == 0:
        a = a.astype(np.int64)
    if a.ndim != ndim or a.dtype.kind not in "iu" or not np.can_cast(a.dtype, np.int64):
        raise TypeError(f"`{name}` must be a {ndim}-D array of integers, found {a.dtype} array of "
                        f"shape {a.shape}")
    return a.astype(np.int64, copy=False)


def _features_iv(name, values, shape, dtype):
    """`values` as `dtype` with shape `shape` (None = any), every vector finite and non-zero."""
    a = np.asarray(values)
    if a.dtype.kind not in "fiu":
        raise TypeError(f"`{name}` must be real numbers, found {a.dtype}")
    if a.ndim != len(shape) or any(w is not None and w != s for w, s in zip(shape, a.shape)):
        want = ", ".join("n" if w is None else str(w) for w in shape)
        raise ValueError(f"`{name}` must have shape [{want}], found {a.shape}")
    with np.errstate(over="ignore"):
        a = a.astype(dtype, copy=False)
    bad = _first_bad_vector(a)
    if bad is not None:
        index, reason = bad
        at = f"row {index[0]}" + (f" (expert {index[1]})" if a.ndim == 3 else "")
        raise ValueError(f"`{name}` {at}: {reason} (stored as {np.dtype(dtype).name})")
    return a


def _cache_writer_iv(path, experts, dim, dtype, chunk_rows):
    path = pathlib.Path(path)
    if not path.parent.is_dir():
        raise ValueError(f"`path`: folder `{path.parent}` does not exist")
    if path.is_dir():
        raise ValueError(f"`path`: `{path}` is a folder")
    if experts is None or isinstance(experts, (str, bytes)):
        raise TypeError(f"`experts` must be a sequence of strings, found {experts!r}")
    experts = list(experts)
    experts = _strings_iv("experts", experts, len(experts))
    if len(experts) == 0:
        raise ValueError("`experts` must name at least one expert, found none")
    dim = _positive_int_iv("dim", dim)
    try:
        dtype = np.dtype(dtype)
    except TypeError:
        raise TypeError(f"`dtype` must be float16 or float32, found {dtype!r}") from None
    if dtype not in _FEATURE_DTYPES:
        raise ValueError(f"`dtype` must be float16 or float32, found {dtype}")
    return path, tuple(experts), dim, dtype, _positive_int_iv("chunk_rows", chunk_rows)


class CacheWriter:
    """Streaming writer of a v1 cache, for caches larger than memory.

    Images, queries and samples are appended in any interleaving (a sample's
    image and query must already be added) to resizable chunked datasets of a
    temporary file ``.<name>.<random>.tmp`` in the folder of `path`; a
    successful `close` renames it to `path` atomically (replacing any file
    there). Used as a context manager, an exception discards the temporary
    file, so `path` never holds a half-written cache.

    Parameters
    ----------
    path : str or os.PathLike
    experts : sequence of str
        The K expert names, in expert-index order.
    dim : int
        Feature dimension D.
    dtype : {"float16", "float32"}
        Storage dtype of the features; values are checked after conversion
        (a float32 value beyond float16's range is an error, not an inf).
    chunk_rows : int
        HDF5 chunk length (rows) of every dataset, except ``queries/text``
        which uses at most 256 rows per chunk. Chunks are allocated whole, so
        a dataset may carry up to one chunk less one row of padding.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> import numpy as np
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     with CacheWriter(pathlib.Path(tmp) / "c.h5", experts=["a"], dim=3) as w:
    ...         first = w.add_images(np.ones((3, 3)), np.ones((3, 1, 3)), [1, 2])
    ...         first = w.add_queries(np.ones((1, 3)), ["crab"])
    ...         first = w.add_samples([1], [0], [0.25, 1.0], split=["train"])
    ...     with open_cache(w.path) as cache:
    ...         print(cache.candidate_offsets, cache.iou, cache.split)
    [0 1 3] [0.25 1.  ] ['train']
    """

    def __init__(self, path, *, experts, dim, dtype="float16", chunk_rows=4096):
        self.path, self.experts, self.D, self.dtype, self._chunk = _cache_writer_iv(
            path, experts, dim, dtype, chunk_rows)
        self.K = len(self.experts)
        self._counts = []  # candidate count arrays of the images added so far
        self._n_cand = self._n_pairs = 0
        self._optional = {}  # optional dataset -> whether the first call gave it
        self._tmp = self.path.with_name(f".{self.path.name}.{secrets.token_hex(6)}.tmp")
        self._file = h5py.File(self._tmp, "x")
        try:
            f = self._file
            f.attrs["format"] = FORMAT
            f.attrs["version"] = np.int64(VERSION)
            f.attrs["experts"] = np.array(self.experts, dtype=_STR)
            K, D = self.K, self.D
            for name, inner, dt in [("candidates/raw", (D,), self.dtype),
                                    ("candidates/experts", (K, D), self.dtype),
                                    ("queries/text", (D,), self.dtype),
                                    ("queries/label", (), _STR),
                                    ("images/candidate_offsets", (), np.int64),
                                    ("samples/image", (), np.int64),
                                    ("samples/query", (), np.int64),
                                    ("samples/iou_offsets", (), np.int64),
                                    ("samples/iou", (), np.float32)]:
                self._create(name, inner, dt)
            self._append("images/candidate_offsets", np.zeros(1, np.int64))
            self._append("samples/iou_offsets", np.zeros(1, np.int64))
        except BaseException:
            self.abort()
            raise

    def _create(self, name, inner, dtype):
        rows = min(self._chunk, _TEXT_CHUNK_ROWS) if name == "queries/text" else self._chunk
        self._file.create_dataset(name, shape=(0, *inner), maxshape=(None, *inner), dtype=dtype,
                                  chunks=(rows, *inner))

    def _append(self, name, values):
        if len(values):
            ds = self._file[name]
            n = ds.shape[0]
            ds.resize(n + len(values), axis=0)
            ds[n:] = values

    def _append_optional(self, name, values):
        """Append to an optional dataset: given in every call or in none (the first call decides)."""
        if name not in self._optional:
            self._optional[name] = values is not None
            if values is not None:
                self._create(name, (), _STR)
        if self._optional[name] != (values is not None):
            raise ValueError(f"`{name}` was {'given' if self._optional[name] else 'not given'} in "
                             "earlier calls; give it in every call or in none")
        if values is not None:
            self._append(name, values)

    @property
    def n_images(self) -> int:
        return sum(len(c) for c in self._counts)

    @property
    def n_candidates(self) -> int:
        return self._n_cand

    @property
    def n_queries(self) -> int:
        return self._require_open()["queries/text"].shape[0]

    @property
    def n_samples(self) -> int:
        return self._require_open()["samples/image"].shape[0]

    def _require_open(self):
        if self._file is None:
            raise ValueError(f"the cache writer of `{self.path}` is closed")
        return self._file

    def add_images(self, raw, expert_features, counts, image_ids=None) -> int:
        """Append images; returns the index of the first one.

        Parameters
        ----------
        raw : array_like, shape (n, D)
            Raw features of the new candidates, image after image.
        expert_features : array_like, shape (n, K, D)
        counts : array_like of int, shape (n_new_images,)
            Candidates per new image, summing to n (zero is allowed).
        image_ids : sequence of str, optional
            Given in every call or in none.
        """
        self._require_open()
        counts = _index_iv("counts", counts)
        if counts.size and counts.min() < 0:
            row = int(np.argmax(counts < 0))
            raise ValueError(f"`counts` row {row}: negative count {counts[row]}")
        raw = _features_iv("raw", raw, (None, self.D), self.dtype)
        n = raw.shape[0]
        if counts.sum() != n:
            raise ValueError(f"`counts` must sum to the {n} rows of `raw`, found {counts.sum()}")
        experts = _features_iv("expert_features", expert_features, (n, self.K, self.D), self.dtype)
        ids = _strings_iv("image_ids", image_ids, len(counts))
        first = self.n_images
        self._append_optional("images/id", ids)
        self._append("candidates/raw", raw)
        self._append("candidates/experts", experts)
        self._append("images/candidate_offsets", self._n_cand + np.cumsum(counts))
        self._counts.append(counts)
        self._n_cand += n
        return first

    def add_queries(self, text, labels) -> int:
        """Append queries (text features [n, D] and n labels); returns the first query index."""
        self._require_open()
        text = _features_iv("text", text, (None, self.D), self.dtype)
        labels = _strings_iv("labels", labels, text.shape[0])
        first = self.n_queries
        self._append("queries/text", text)
        self._append("queries/label", labels)
        return first

    def add_samples(self, image, query, iou, split=None, source=None) -> int:
        """Append image--query samples; returns the index of the first one.

        Parameters
        ----------
        image, query : array_like of int, shape (n,)
            Indices of images and queries already added.
        iou : array_like of float
            The samples' IoU lists concatenated in sample order; sample s has
            one value per candidate of ``image[s]``, each in [0, 1].
        split : sequence of {"train", "val", "test"}, optional
            Given in every call or in none (none: every sample is ``test``).
        source : sequence of str, optional
            Given in every call or in none.
        """
        f = self._require_open()
        image, query = _index_iv("image", image), _index_iv("query", query)
        if len(query) != len(image):
            raise ValueError(f"`query` must have the {len(image)} entries of `image`, "
                             f"found {len(query)}")
        for name, index, n, what in [("image", image, self.n_images, "image"),
                                     ("query", query, self.n_queries, "query")]:
            bad = _first_out_of_range(index, n, what)
            if bad is not None:
                raise ValueError(f"`{name}` row {bad[0]}: {bad[1]} (add it first)")
        counts = np.concatenate(self._counts) if self._counts else np.zeros(0, np.int64)
        lengths = counts[image]
        iou = np.asarray(iou)
        if iou.dtype.kind not in "fiu" or iou.ndim != 1:
            raise TypeError(f"`iou` must be a 1-D array of floats, found {iou.dtype} array of "
                            f"shape {iou.shape}")
        if len(iou) != lengths.sum():
            raise ValueError(f"`iou` must have {lengths.sum()} values (one per candidate of each "
                             f"sample's image), found {len(iou)}")
        iou = iou.astype(np.float32)
        bad = _first_bad_iou(iou)
        if bad is not None:
            raise ValueError(f"`iou` row {bad[0]}: {bad[1]}")
        split = _strings_iv("split", split, len(image))
        if split is not None:
            bad = _first_bad_split(split.astype(str))
            if bad is not None:
                raise ValueError(f"`split` row {bad[0]}: {bad[1]}")
        source = _strings_iv("source", source, len(image))
        first = f["samples/image"].shape[0]
        self._append_optional("samples/split", split)
        self._append_optional("samples/source", source)
        self._append("samples/image", image)
        self._append("samples/query", query)
        self._append("samples/iou", iou)
        self._append("samples/iou_offsets", self._n_pairs + np.cumsum(lengths))
        self._n_pairs += len(iou)
        return first

    def close(self) -> pathlib.Path:
        """Finish the file and rename it to `path`; returns `path` (idempotent)."""
        if self._file is None:
            if self._tmp is None:
                return self.path
            raise ValueError(f"the cache writer of `{self.path}` was aborted")
        try:
            self._file.close()
            self._file = None
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        self._tmp = None
        return self.path

    def abort(self) -> None:
        """Discard the temporary file; `path` is left untouched."""
        if self._file is not None:
            with contextlib.suppress(*_READ_ERRORS):
                self._file.close()
            self._file = None
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _write_cache_iv(candidate_offsets, raw, sample_image, iou, iou_offsets):
    """``(D, counts)`` after checking `raw`'s shape, the offsets and `iou_offsets` if given."""
    raw_shape = np.shape(raw)
    if len(raw_shape) != 2:
        raise ValueError(f"`raw` must have shape [n_candidates, D], found {raw_shape}")
    offsets = _index_iv("candidate_offsets", candidate_offsets)
    if len(offsets) == 0:
        raise ValueError("`candidate_offsets` must have n_images + 1 entries, found none")
    bad = _first_bad_offset(offsets, raw_shape[0], "the number of rows of `raw`")
    if bad is not None:
        raise ValueError(f"`candidate_offsets` row {bad[0]}: {bad[1]}")
    counts = np.diff(offsets)
    if iou_offsets is not None:
        image = _index_iv("sample_image", sample_image)
        ioff = _index_iv("iou_offsets", iou_offsets)
        if len(ioff) != len(image) + 1:
            raise ValueError(f"`iou_offsets` must have n_samples + 1 = {len(image) + 1} entries, "
                             f"found {len(ioff)}")
        n_pairs = np.shape(iou)[0] if np.ndim(iou) else 0
        bad = _first_bad_offset(ioff, n_pairs, "the length of `iou`")
        if bad is None and _first_out_of_range(image, len(counts), "image") is None:
            bad = _first_bad_length(np.diff(ioff), counts, image)  # else add_samples reports
        if bad is not None:
            raise ValueError(f"`iou_offsets` row {bad[0]}: {bad[1]}")
    return raw_shape[1], counts


def write_cache(path, *, experts, candidate_offsets, raw, expert_features, text, labels,
                sample_image, sample_query, iou, iou_offsets=None, split=None, source=None,
                image_ids=None, dtype="float32") -> pathlib.Path:
    """Write a whole v1 cache from in-memory arrays, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Replaced atomically on success; untouched on error.
    experts : sequence of str, length K
    candidate_offsets : array_like of int, shape (n_images + 1,)
        Image i owns rows ``candidate_offsets[i]:candidate_offsets[i+1]``;
        starts at 0, non-decreasing, ends at n_candidates.
    raw : array_like, shape (n_candidates, D)
    expert_features : array_like, shape (n_candidates, K, D)
    text : array_like, shape (n_queries, D)
    labels : sequence of str, length n_queries
    sample_image, sample_query : array_like of int, shape (n_samples,)
    iou : array_like of float, shape (n_pairs,)
        Each sample's IoU list (one per candidate of its image), concatenated.
    iou_offsets : array_like of int, shape (n_samples + 1,), optional
        Computed from the image candidate counts when None; checked when given.
    split, source : sequence of str, length n_samples, optional
    image_ids : sequence of str, length n_images, optional
    dtype : {"float32", "float16"}
        Storage dtype of the features.

    Returns
    -------
    pathlib.Path
        `path`.

    Raises
    ------
    ValueError, TypeError
        One line naming the argument and the row.
    """
    dim, counts = _write_cache_iv(candidate_offsets, raw, sample_image, iou, iou_offsets)
    # Chunks are allocated whole: no chunk longer than the candidate datasets need.
    chunk_rows = min(4096, max(1, int(counts.sum())))
    with CacheWriter(path, experts=experts, dim=dim, dtype=dtype, chunk_rows=chunk_rows) as writer:
        writer.add_images(raw, expert_features, counts, image_ids)
        writer.add_queries(text, labels)
        writer.add_samples(sample_image, sample_query, iou, split, source)
    return writer.path
