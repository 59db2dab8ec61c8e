"""The two atomic writers of a v1 feature cache: `CacheWriter` (streaming) and `write_cache`.

Both write a temporary file next to the target and rename it into place on
success, so the target never holds a half-written cache. Arguments are
checked before anything is written; a bad argument is a `ValueError` or
`TypeError` naming the argument and the row.
"""

from __future__ import annotations

import contextlib
import pathlib

import h5py
import numpy as np

from qmsr_oracle._util.atomic import commit, create_h5, temp_name
from qmsr_oracle.cache.errors import _READ_ERRORS
from qmsr_oracle.cache.rules import (
    _FEATURE_DTYPES, FORMAT, VERSION, _first_bad_iou, _first_bad_length, _first_bad_offset,
    _first_bad_split, _first_bad_vector, _first_out_of_range,
)
from solvers._validate import check_int

__all__ = ["CacheWriter", "write_cache"]

_STR = h5py.string_dtype()  # variable-length UTF-8
_TEXT_CHUNK_ROWS = 256  # queries are few: keep the padding of the last text chunk small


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
    dim = check_int(dim, "dim", low=1)
    try:
        dtype = np.dtype(dtype)
    except TypeError:
        raise TypeError(f"`dtype` must be float16 or float32, found {dtype!r}") from None
    if dtype not in _FEATURE_DTYPES:
        raise ValueError(f"`dtype` must be float16 or float32, found {dtype}")
    return path, tuple(experts), dim, dtype, check_int(chunk_rows, "chunk_rows", low=1)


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
    >>> from qmsr_oracle.cache import open_cache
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
        self._tmp = temp_name(self.path)
        self._file = create_h5(self._tmp, self.path)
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

    def _append_optional(self, name, values, dtype=_STR):
        """Append to an optional dataset: given in every call or in none (the first call decides)."""
        if name not in self._optional:
            self._optional[name] = values is not None
            if values is not None:
                self._create(name, (), dtype)
        if self._optional[name] != (values is not None):
            raise ValueError(f"`{name}` was {'given' if self._optional[name] else 'not given'} in "
                             "earlier calls; give it in every call or in none")
        if values is not None:
            self._append(name, values)

    def _visible_iv(self, expert, gain, n_pairs):
        if (expert is None) != (gain is None):
            raise ValueError("`visible_expert` and `visible_gain` go together: give both or neither")
        if expert is None:
            return None, None
        expert = _index_iv("visible_expert", expert)
        if len(expert) != n_pairs:
            raise ValueError(f"`visible_expert` must have one value per IoU ({n_pairs}), found {len(expert)}")
        bad = _first_out_of_range(expert, self.K, "expert")
        if bad is not None:
            raise ValueError(f"`visible_expert` row {bad[0]}: {bad[1]}")
        gain = np.asarray(gain)
        if gain.dtype.kind not in "fiu" or gain.shape != (n_pairs,):
            raise ValueError(f"`visible_gain` must be {n_pairs} floats (one per IoU), found {gain.dtype} "
                             f"array of shape {gain.shape}")
        gain = gain.astype(np.float32)
        if not np.isfinite(gain).all():
            raise ValueError(f"`visible_gain` row {int(np.argmax(~np.isfinite(gain)))}: not finite")
        return expert, gain

    def set_attributes(self, **attrs) -> None:
        """Optional root attributes (ints, floats or strings), e.g. a synthetic cache's ``generator_version``."""
        f = self._require_open()
        for name, value in attrs.items():
            if name in ("format", "version", "experts"):
                raise ValueError(f"`{name}` is a required attribute the writer sets itself")
            if isinstance(value, bool) or not isinstance(value, (int, float, str, np.integer, np.floating)):
                raise TypeError(f"attribute `{name}` must be an int, a float or a str, found {type(value).__name__}")
            f.attrs[name] = value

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

    def add_samples(self, image, query, iou, split=None, source=None, *, visible_expert=None,
                    visible_gain=None) -> int:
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
        visible_expert, visible_gain : array_like, shape (n_pairs,), optional
            A synthetic cache's ground truth (``samples/visible_expert``,
            int64 expert indices, and ``samples/visible_gain``, float32), one
            value per IoU; given together, in every call or in none.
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
        vis_e, vis_g = self._visible_iv(visible_expert, visible_gain, len(iou))
        first = f["samples/image"].shape[0]
        self._append_optional("samples/split", split)
        self._append_optional("samples/source", source)
        self._append_optional("samples/visible_expert", vis_e, np.int64)
        self._append_optional("samples/visible_gain", vis_g, np.float32)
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
            commit(self._tmp, self.path)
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
