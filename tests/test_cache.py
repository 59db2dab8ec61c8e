"""Tests of the v1 feature cache reader and writers (the package qmsr_oracle/cache/).

Reference layout: `spec_datasets` + `write_spec` below write a cache with plain
h5py calls, exactly as docs/formats/cache.md describes it, independently of our
writer; broken caches are that layout with one thing changed.
"""

import contextlib
import pathlib
import pickle
import re

import h5py
import numpy as np
import pytest

from qmsr_oracle.cache import CacheError, CacheWriter, open_cache, write_cache
from qmsr_oracle.cache.rules import _first_bad_vector

EXPERTS = ["funie", "ushape", "ucolor"]
K, D = len(EXPERTS), 8
COUNTS = np.array([3, 0, 4, 2])                # image 1 has no candidates
SAMPLE_IMAGE = np.array([0, 2, 2, 3, 1])
SAMPLE_QUERY = np.array([0, 1, 2, 0, 1])
for _a in (COUNTS, SAMPLE_IMAGE, SAMPLE_QUERY):
    _a.flags.writeable = False                 # tests mutate copies only
N_PAIRS = int(COUNTS[SAMPLE_IMAGE].sum())      # 3 + 4 + 4 + 2 + 0 = 13
SPEC_ATTRS = {"format": "qmsr-cache", "version": 1,
              "experts": np.array(EXPERTS, dtype=h5py.string_dtype())}


def make_arrays(seed=0, *, counts=COUNTS, n_queries=3, sample_image=SAMPLE_IMAGE,
                sample_query=SAMPLE_QUERY):
    """Keyword arguments of `write_cache` for a small random cache."""
    rng = np.random.default_rng(seed)
    n = int(np.sum(counts))
    n_pairs = int(np.asarray(counts)[sample_image].sum())
    return dict(
        experts=EXPERTS,
        candidate_offsets=np.r_[0, np.cumsum(counts)],
        raw=rng.normal(size=(n, D)),
        expert_features=rng.normal(size=(n, K, D)),
        text=rng.normal(size=(n_queries, D)),
        labels=[f"label {q} é🐟" for q in range(n_queries)],   # non-ASCII: UTF-8 round trip
        sample_image=np.array(sample_image), sample_query=np.array(sample_query),  # copies
        iou=rng.uniform(0, 1, size=n_pairs),
        split=list(np.array(["train", "val", "test"])[np.arange(len(sample_image)) % 3]),
        source=[f"src{s % 2}" for s in range(len(sample_image))],
        image_ids=[f"img{i}.png" for i in range(len(counts))],
    )


def spec_datasets(a, dtype=np.float32):
    """The spec's datasets for the arrays `a` (strings as lists of str), as fresh copies."""
    counts = np.diff(a["candidate_offsets"])
    return {
        "images/candidate_offsets": np.array(a["candidate_offsets"], np.int64),
        "images/id": list(a["image_ids"]),
        "candidates/raw": np.array(a["raw"], dtype),
        "candidates/experts": np.array(a["expert_features"], dtype),
        "queries/text": np.array(a["text"], dtype),
        "queries/label": list(a["labels"]),
        "samples/image": np.array(a["sample_image"], np.int64),
        "samples/query": np.array(a["sample_query"], np.int64),
        "samples/iou_offsets": np.r_[0, np.cumsum(counts[a["sample_image"]])].astype(np.int64),
        "samples/iou": np.array(a["iou"], np.float32),
        "samples/split": list(a["split"]),
        "samples/source": list(a["source"]),
    }


def write_spec(path, datasets, attrs=SPEC_ATTRS):
    """Write a cache with plain h5py (contiguous datasets, vlen UTF-8 strings)."""
    with h5py.File(path, "w") as f:
        for name, value in attrs.items():
            f.attrs[name] = value
        for name, value in datasets.items():
            if isinstance(value, list):
                f.create_dataset(name, data=np.array(value, dtype=object),
                                 dtype=h5py.string_dtype())
            else:
                f.create_dataset(name, data=value)
    return path


@pytest.fixture
def spec(tmp_path):
    """(path, datasets) of a valid reference-layout cache, to be broken and rewritten."""
    return tmp_path / "cache.h5", spec_datasets(make_arrays())


@contextlib.contextmanager
def cache_error(path, text, *, dataset=None, row=None, expert=None, attribute=None):
    """Expect a CacheError whose whole message is ``invalid cache `path`: text``."""
    full = f"invalid cache `{path}`: {text}"
    with pytest.raises(CacheError, match="^" + re.escape(full) + "$") as info:
        yield info
    err = info.value
    assert "\n" not in str(err)
    assert (err.path, err.dataset, err.row, err.expert, err.attribute) == (
        pathlib.Path(path), attribute or dataset, row, expert, attribute)


def assert_same_cache(cache, a, feature_dtype):
    """Everything `cache` returns equals the arrays `a` stored as `feature_dtype`."""
    f32 = lambda x: np.asarray(x, feature_dtype).astype(np.float32)  # noqa: E731
    counts = np.diff(a["candidate_offsets"])
    assert cache.experts == tuple(a["experts"]) and (cache.K, cache.D) == (K, D)
    assert cache.feature_dtype == np.dtype(feature_dtype)
    assert (cache.n_images, cache.n_candidates, cache.n_queries, cache.n_samples, cache.n_pairs) == (
        len(counts), counts.sum(), len(a["labels"]), len(a["sample_image"]), len(a["iou"]))
    np.testing.assert_array_equal(cache.candidate_offsets, a["candidate_offsets"])
    np.testing.assert_array_equal(cache.image_ids, a["image_ids"])
    np.testing.assert_array_equal(cache.query_labels, a["labels"])
    np.testing.assert_array_equal(cache.sample_image, a["sample_image"])
    np.testing.assert_array_equal(cache.sample_query, a["sample_query"])
    np.testing.assert_array_equal(cache.iou_offsets, np.r_[0, np.cumsum(counts[a["sample_image"]])])
    np.testing.assert_array_equal(cache.iou, np.asarray(a["iou"], np.float32))
    np.testing.assert_array_equal(cache.split, a["split"])
    np.testing.assert_array_equal(cache.source, a["source"])
    for arr in (cache.candidate_offsets, cache.sample_image, cache.sample_query,
                cache.iou_offsets, cache.iou):
        assert arr.dtype in (np.int64, np.float32)
    raw, experts = cache.read_candidates(0, cache.n_candidates)
    assert raw.dtype == experts.dtype == np.float32
    np.testing.assert_array_equal(raw, f32(a["raw"]))        # exact: one cast each way
    np.testing.assert_array_equal(experts, f32(a["expert_features"]))
    rows = np.arange(cache.n_queries)
    np.testing.assert_array_equal(cache.read_text(rows), f32(a["text"]))
    cache.validate_features(max_candidates=2)


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_write_cache_round_trip(tmp_path, dtype):
    a = make_arrays()
    path = write_cache(tmp_path / "c.h5", **a, dtype=dtype)
    assert path == tmp_path / "c.h5"
    with open_cache(path) as cache:
        assert_same_cache(cache, a, dtype)
        assert cache.has_split
    with h5py.File(path, "r") as f:   # stored bytes are exactly the input cast once
        assert f["candidates/raw"][()].tobytes() == np.asarray(a["raw"], dtype).tobytes()
        assert f["candidates/experts"].dtype == np.dtype(dtype)
        assert h5py.check_string_dtype(f["queries/label"].dtype).encoding == "utf-8"


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_cache_writer_in_chunks_equals_write_cache(tmp_path, dtype):
    a = make_arrays(seed=1)
    offs = a["candidate_offsets"]
    # chunk_rows=2: every dataset spans several HDF5 chunks and most appends are partial.
    with CacheWriter(tmp_path / "w.h5", experts=EXPERTS, dim=D, dtype=dtype, chunk_rows=2) as w:
        for i0, i1 in [(0, 1), (1, 3), (3, 4)]:   # image 1 (no candidates) in a middle call
            c0, c1 = offs[i0], offs[i1]
            assert w.add_images(a["raw"][c0:c1], a["expert_features"][c0:c1],
                                np.diff(offs[i0:i1 + 1]), a["image_ids"][i0:i1]) == i0
        assert w.add_queries(a["text"][:1], a["labels"][:1]) == 0
        assert w.add_queries(a["text"][1:], a["labels"][1:]) == 1
        pairs = np.r_[0, np.cumsum(COUNTS[SAMPLE_IMAGE])]
        for s0, s1 in [(0, 2), (2, 2), (2, 5)]:   # includes an empty call
            assert w.add_samples(SAMPLE_IMAGE[s0:s1], SAMPLE_QUERY[s0:s1],
                                 a["iou"][pairs[s0]:pairs[s1]], a["split"][s0:s1],
                                 a["source"][s0:s1]) == s0
        assert not (tmp_path / "w.h5").exists()   # nothing at `path` before close
    write_cache(tmp_path / "ref.h5", **a, dtype=dtype)
    with open_cache(tmp_path / "w.h5") as cache:
        assert_same_cache(cache, a, dtype)
    with h5py.File(tmp_path / "w.h5", "r") as f, h5py.File(tmp_path / "ref.h5", "r") as g:
        for name in ("candidates/raw", "candidates/experts", "queries/text"):
            assert f[name][()].tobytes() == g[name][()].tobytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ref.h5", "w.h5"]  # no temp left


def test_reads_cache_written_with_plain_h5py(tmp_path):
    """A user's cache in the spec layout (float16, contiguous, not written by us) reads back."""
    a = make_arrays(seed=2)
    path = write_spec(tmp_path / "user.h5", spec_datasets(a, np.float16))
    with open_cache(path) as cache:
        assert_same_cache(cache, a, "float16")


def test_optional_datasets_absent_and_compatible_dtypes(tmp_path):
    """No split/source/id; int32 indices and float64 IoU are accepted (int64/float32-compatible)."""
    a = make_arrays(seed=3)
    d = spec_datasets(a)
    for name in ("images/id", "samples/split", "samples/source"):
        del d[name]
    for name in ("images/candidate_offsets", "samples/image", "samples/query",
                 "samples/iou_offsets"):
        d[name] = d[name].astype(np.int32)
    d["samples/iou"] = np.asarray(a["iou"], np.float64)
    d["queries/text"] = d["queries/text"].astype(np.float16)   # mixed feature dtypes
    with open_cache(write_spec(tmp_path / "c.h5", d)) as cache:
        assert not cache.has_split and cache.image_ids is None
        np.testing.assert_array_equal(cache.split, ["test"] * 5)
        np.testing.assert_array_equal(cache.source, [""] * 5)
        assert cache.sample_image.dtype == np.int64 and cache.iou.dtype == np.float32
        np.testing.assert_array_equal(cache.iou, np.asarray(a["iou"], np.float32))
        assert cache.feature_dtype == np.float32   # widest stored dtype
        np.testing.assert_array_equal(cache.read_text([2]),
                                      np.asarray(a["text"][2:], np.float16).astype(np.float32))


def test_valid_soft_link_is_followed(spec):
    path, d = spec
    raw = d.pop("candidates/raw")
    write_spec(path, {**d, "data/raw": raw})
    with h5py.File(path, "a") as f:
        f["candidates/raw"] = h5py.SoftLink("/data/raw")
    with open_cache(path) as cache:
        np.testing.assert_array_equal(cache.read_candidates(0, 9)[0], raw)


def test_empty_cache_works(tmp_path):
    """No images, candidates, queries or samples: opens, iterates nothing, reads empty arrays."""
    path = write_cache(tmp_path / "e.h5", experts=EXPERTS, candidate_offsets=[0],
                       raw=np.zeros((0, D)), expert_features=np.zeros((0, K, D)),
                       text=np.zeros((0, D)), labels=[], sample_image=[], sample_query=[],
                       iou=[])
    with open_cache(path) as cache:
        assert (cache.n_images, cache.n_candidates, cache.n_queries, cache.n_samples,
                cache.n_pairs) == (0, 0, 0, 0, 0)
        assert list(cache.iter_image_chunks()) == []
        raw, experts = cache.read_candidates(0, 0)
        assert raw.shape == (0, D) and experts.shape == (0, K, D)
        assert cache.read_text(np.array([], dtype=np.int64)).shape == (0, D)
        cache.validate_features()


def test_cache_with_no_samples_works(spec):
    path, d = spec
    for name in ("samples/image", "samples/query", "samples/iou", "samples/split",
                 "samples/source"):
        d[name] = d[name][:0]
    d["samples/iou_offsets"] = np.zeros(1, np.int64)
    with open_cache(write_spec(path, d)) as cache:
        assert cache.n_samples == cache.n_pairs == 0 and cache.n_candidates == 9


# ----------------------------------------------------------------------------- reading API


def greedy_chunks(counts, max_candidates):
    """Brute-force reference: walk the images, start a new chunk when the next one would not fit."""
    chunks, start, total = [], 0, 0
    for i, c in enumerate(counts):
        if i > start and total + c > max_candidates:
            chunks.append((start, i))
            start, total = i, 0
        total += c
    if len(counts):
        chunks.append((start, len(counts)))
    return chunks


@pytest.mark.parametrize("max_candidates", [1, 5, 7, 16, 1000])
def test_iter_image_chunks_bounded_and_covering(tmp_path, max_candidates):
    counts = np.random.default_rng(4).integers(0, 8, size=40)
    counts[[3, 17]] = [0, 12]                     # an empty image and one larger than most bounds
    a = make_arrays(counts=counts, sample_image=np.array([17]), sample_query=np.array([0]))
    with open_cache(write_cache(tmp_path / "c.h5", **a)) as cache:
        chunks = list(cache.iter_image_chunks(max_candidates=max_candidates))
    assert chunks == greedy_chunks(counts, max_candidates)
    covered = np.concatenate([np.arange(i0, i1) for i0, i1 in chunks])
    np.testing.assert_array_equal(covered, np.arange(len(counts)))   # each image exactly once
    for i0, i1 in chunks:
        assert counts[i0:i1].sum() <= max_candidates or i1 - i0 == 1


def test_iter_image_chunks_rejects_bad_bound(spec):
    path, d = spec
    with open_cache(write_spec(path, d)) as cache:
        with pytest.raises(ValueError, match=re.escape("`max_candidates` must be >= 1; found 0")):
            cache.iter_image_chunks(max_candidates=0)
        with pytest.raises(TypeError, match=re.escape("`max_candidates` must be an integer; found float")):
            cache.iter_image_chunks(max_candidates=2.5)


def test_read_text_any_order_duplicates_and_gaps(tmp_path):
    """Rows in any order with repeats and gaps wider than one contiguous read."""
    n_queries = 400
    a = make_arrays(n_queries=n_queries, sample_query=np.array([0, 1, 2, 399, 5]))
    with open_cache(write_cache(tmp_path / "c.h5", **a)) as cache:
        rows = np.array([399, 0, 5, 5, 200, 1, 399, 398, 0])
        np.testing.assert_array_equal(cache.read_text(rows),
                                      np.asarray(a["text"], np.float32)[rows])
        np.testing.assert_array_equal(cache.read_text(np.arange(n_queries)),
                                      np.asarray(a["text"], np.float32))
        with pytest.raises(ValueError, match=re.escape(
                "`rows` row 1: query index 400 is out of range [0, 400)")):
            cache.read_text([3, 400])
        with pytest.raises(TypeError, match=re.escape("`rows` must be a 1-D array of integers")):
            cache.read_text([0.5])


def test_read_candidates_slices_and_range_errors(spec):
    path, d = spec
    with open_cache(write_spec(path, d)) as cache:
        raw, experts = cache.read_candidates(3, 7)   # image 2
        np.testing.assert_array_equal(raw, d["candidates/raw"][3:7])
        np.testing.assert_array_equal(experts, d["candidates/experts"][3:7])
        with pytest.raises(ValueError, match=re.escape(
                "`start`, `stop` must satisfy 0 <= start <= stop <= n_candidates = 9, found 2, 10")):
            cache.read_candidates(2, 10)
    with pytest.raises(ValueError, match="is closed"):
        cache.read_candidates(0, 1)


def test_cache_error_message_layout():
    """The one-line layout other modules rely on when they raise CacheError themselves."""
    err = CacheError("bad\nthing", path="s.h5", dataset="stats/a", row=3, expert=1)
    assert str(err) == "invalid cache `s.h5`: `stats/a` row 3 (expert 1): bad thing"
    assert str(CacheError("no such file", path="s.h5")) == "invalid cache `s.h5`: no such file"
    err = CacheError("missing", path="s.h5", attribute="format")
    assert str(err) == "invalid cache `s.h5`: attribute `format`: missing"
    assert (err.dataset, err.attribute, err.row) == ("format", "format", None)
    assert isinstance(err, ValueError)


def test_reader_and_error_pickle(spec):
    path, d = spec
    with open_cache(write_spec(path, d)) as cache:
        clone = pickle.loads(pickle.dumps(cache))      # reopens by path (joblib workers)
        with clone:
            np.testing.assert_array_equal(clone.read_candidates(0, 9)[0], d["candidates/raw"])
    d["samples/iou"][3] = 2.0
    write_spec(path, d)
    with pytest.raises(CacheError) as info:
        open_cache(path)
    err = pickle.loads(pickle.dumps(info.value))
    assert (str(err), err.path, err.dataset, err.row) == (str(info.value), path, "samples/iou", 3)


# ----------------------------------------------------------------------------- broken features


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_raw(spec, bad):
    path, d = spec
    d["candidates/raw"][4, 2] = bad
    with open_cache(write_spec(path, d)) as cache:
        cache.read_candidates(0, 4)                    # rows before the bad one are fine
        for start in (0, 3):                           # the row is absolute, not chunk-relative
            with cache_error(path, "`candidates/raw` row 4: non-finite value",
                             dataset="candidates/raw", row=4):
                cache.read_candidates(start, 6)
        with cache_error(path, "`candidates/raw` row 4: non-finite value",
                         dataset="candidates/raw", row=4):
            cache.validate_features(max_candidates=3)


def test_zero_expert_vector(spec):
    path, d = spec
    d["candidates/experts"][5, 2] = 0.0
    with open_cache(write_spec(path, d)) as cache:
        for call in (lambda: cache.read_candidates(5, 6), cache.validate_features):
            with cache_error(path, "`candidates/experts` row 5 (expert 2): zero vector",
                             dataset="candidates/experts", row=5, expert=2):
                call()


def test_non_finite_text(spec):
    path, d = spec
    d["queries/text"][1, 0] = np.nan
    with open_cache(write_spec(path, d)) as cache:
        np.testing.assert_array_equal(cache.read_text([2, 0]), d["queries/text"][[2, 0]])
        for call in (lambda: cache.read_text([2, 1, 1]), cache.validate_features):
            with cache_error(path, "`queries/text` row 1: non-finite value",
                             dataset="queries/text", row=1):
                call()


def test_float16_zero_after_conversion_is_caught(spec):
    """A float16 vector of subnormal values is non-zero: accepted; an all-zero one is not."""
    path, d = spec
    d = {k: (v.astype(np.float16) if k.startswith(("candidates", "queries/text")) else v)
         for k, v in d.items()}
    d["candidates/raw"][0] = np.float16(6e-8)          # smallest float16 subnormal: not zero
    d["candidates/raw"][1] = np.float16(0.0)
    with open_cache(write_spec(path, d)) as cache:
        cache.read_candidates(0, 1)
        with cache_error(path, "`candidates/raw` row 1: zero vector", dataset="candidates/raw",
                         row=1):
            cache.read_candidates(0, 2)


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_first_bad_vector_matches_direct_definition(dtype):
    """The one-reduction test equals "some entry non-finite or all entries zero", per vector."""
    rng = np.random.default_rng(6)
    x = rng.normal(size=(400, 3, 5)).astype(dtype)
    tiny = np.finfo(dtype).smallest_subnormal
    cells = rng.integers(0, 400, size=(6, 12))
    big = np.inf if dtype == np.float16 else 70000.0   # 70000 overflows float16
    for value, rows in zip([np.nan, np.inf, -np.inf, tiny, -tiny, big], cells):
        x[rows, rows % 3, rows % 5] = value
    x[cells[0, :6] // 2, 1] = 0.0
    x[cells[1, :6] // 2, 2] = -0.0              # negative zero is zero
    x[cells[2, :6] // 2, 0] = tiny              # a vector of subnormals is not zero
    bad = ~(np.isfinite(x).all(axis=-1) & (x != 0).any(axis=-1))
    for n in range(0, 400, 7):                  # prefixes: the first bad vector each time
        got = _first_bad_vector(x[:n])
        if not bad[:n].any():
            assert got is None
            continue
        first = np.unravel_index(np.argmax(bad[:n]), bad[:n].shape)
        reason = "non-finite value" if not np.isfinite(x[first]).all() else "zero vector"
        assert got == (first, reason)


# ----------------------------------------------------------------------------- broken structure


@pytest.mark.parametrize("value, shown", [(1.5, "IoU 1.5 is outside [0, 1]"),
                                          (-0.25, "IoU -0.25 is outside [0, 1]"),
                                          (np.nan, "non-finite IoU nan")])
def test_bad_iou(spec, value, shown):
    path, d = spec
    d["samples/iou"][3] = value
    with cache_error(path, f"`samples/iou` row 3: {shown}", dataset="samples/iou", row=3):
        open_cache(write_spec(path, d))


@pytest.mark.parametrize("name, change, row, reason", [
    ("images/candidate_offsets", (0, 1), 0, "first offset is 1, expected 0"),
    ("images/candidate_offsets", (2, 2), 2, "offsets decrease (2 after 3)"),
    ("images/candidate_offsets", (4, 8), 4,
     "last offset is 8, expected 9 (the number of rows of `candidates/raw`)"),
    ("samples/iou_offsets", (0, 1), 0, "first offset is 1, expected 0"),
    ("samples/iou_offsets", (2, 2), 2, "offsets decrease (2 after 3)"),
    ("samples/iou_offsets", (5, 14), 5,
     "last offset is 14, expected 13 (the length of `samples/iou`)"),
    ("samples/iou_offsets", (1, 2), 0, "sample 0 has 2 IoU values but its image 0 has 3 candidates"),
    ("samples/image", (3, 4), 3, "image index 4 is out of range [0, 4)"),
    ("samples/query", (1, -1), 1, "query index -1 is out of range [0, 3)"),
    ("samples/query", (4, 3), 4, "query index 3 is out of range [0, 3)"),
])
def test_bad_offsets_and_indices(spec, name, change, row, reason):
    path, d = spec
    d[name][change[0]] = change[1]
    with cache_error(path, f"`{name}` row {row}: {reason}", dataset=name, row=row):
        open_cache(write_spec(path, d))


REQUIRED = ["images/candidate_offsets", "candidates/raw", "candidates/experts", "queries/text",
            "queries/label", "samples/image", "samples/query", "samples/iou_offsets",
            "samples/iou"]


@pytest.mark.parametrize("name", REQUIRED)
def test_missing_required_dataset(spec, name):
    path, d = spec
    del d[name]
    with cache_error(path, f"`{name}`: required dataset is missing", dataset=name):
        open_cache(write_spec(path, d))


@pytest.mark.parametrize("attrs, text, attribute", [
    ({"format": "qmsr-stats"}, "expected 'qmsr-cache', found 'qmsr-stats'", "format"),
    ({"version": 2}, "expected 1, found 2 (this reader reads version 1)", "version"),
    ({"version": "1"}, "expected 1, found '1' (this reader reads version 1)", "version"),
    ({"version": 1.0}, "expected 1, found 1.0 (this reader reads version 1)", "version"),
    ({"experts": "funie"}, "expected a 1-D array of strings, found 'funie'", "experts"),
    ({"experts": np.arange(3)}, "expected a 1-D array of strings, found an array of shape (3,)",
     "experts"),
    ({"format": None}, "required root attribute is missing", "format"),
    ({"version": None}, "required root attribute is missing", "version"),
])
def test_bad_root_attributes(spec, attrs, text, attribute):
    path, d = spec
    merged = {k: v for k, v in {**SPEC_ATTRS, **attrs}.items() if v is not None}
    with cache_error(path, f"attribute `{attribute}`: {text}", attribute=attribute):
        open_cache(write_spec(path, d, merged))


def test_experts_attribute_length_mismatch(spec):
    path, d = spec
    attrs = {**SPEC_ATTRS, "experts": np.array(EXPERTS + ["pugan"], dtype=h5py.string_dtype())}
    with cache_error(path, "`candidates/experts`: axis 1 (K) has length 3, but attribute "
                           "`experts` gives K = 4", dataset="candidates/experts"):
        open_cache(write_spec(path, d, attrs))


@pytest.mark.parametrize("name, shape, text", [
    ("queries/text", (3, 6), "axis 1 (D) has length 6, but `candidates/raw` gives D = 8"),
    ("candidates/experts", (9, 3, 6), "axis 2 (D) has length 6, but `candidates/raw` gives D = 8"),
    ("candidates/experts", (8, 3, 8),
     "axis 0 (n_candidates) has length 8, but `candidates/raw` gives n_candidates = 9"),
    ("queries/label", (2,), "axis 0 (n_queries) has length 2, but `queries/text` gives n_queries = 3"),
    ("images/id", (3,),
     "axis 0 (n_images) has length 3, but `images/candidate_offsets` gives n_images = 4"),
    ("samples/split", (4,), "axis 0 (n_samples) has length 4, but `samples/image` gives n_samples = 5"),
    ("samples/iou_offsets", (5,),
     "axis 0 (n_samples + 1) has length 5, but `samples/image` gives n_samples + 1 = 6"),
    ("samples/iou", (13, 1, 1), "expected a 1-D array [n_pairs], found shape (13, 1, 1)"),
    ("candidates/raw", (9,), "expected a 2-D array [n_candidates, D], found shape (9,)"),
])
def test_bad_shapes(spec, name, shape, text):
    path, d = spec
    value = d[name]
    # Strings: keep the first rows; numbers: the first elements in the new shape.
    d[name] = value[:shape[0]] if isinstance(value, list) else \
        np.ravel(value)[:np.prod(shape)].reshape(shape)
    with cache_error(path, f"`{name}`: {text}", dataset=name):
        open_cache(write_spec(path, d))


@pytest.mark.parametrize("name, value, found, want", [
    ("samples/image", ["0", "2", "2", "3", "1"], "strings", "an integer type that fits int64"),
    ("images/candidate_offsets", np.array([0, 3, 3, 7, 9], np.uint64), "uint64",
     "an integer type that fits int64"),
    ("samples/query", np.array([0, 1, 2, 0, 1], np.float64), "float64",
     "an integer type that fits int64"),
    ("candidates/raw", np.ones((9, D), np.int32), "int32", "float16 or float32"),
    ("candidates/experts", np.ones((9, K, D), np.float64), "float64", "float16 or float32"),
    ("queries/text", ["a", "b", "c"], "strings", "float16 or float32"),
    ("samples/iou", np.zeros(13, np.int64), "int64", "a floating-point type"),
    ("queries/label", np.arange(3), "int64", "strings"),
])
def test_wrong_dtypes(spec, name, value, found, want):
    path, d = spec
    d[name] = value
    with cache_error(path, f"`{name}`: expected {want}, found {found}", dataset=name):
        open_cache(write_spec(path, d))


def test_bad_split_value(spec):
    path, d = spec
    d["samples/split"][2] = "dev"
    with cache_error(path, "`samples/split` row 2: split 'dev' is not one of 'train', 'val', "
                           "'test'", dataset="samples/split", row=2):
        open_cache(write_spec(path, d))


def test_group_where_dataset_belongs(spec):
    path, d = spec
    d["queries/text/values"] = d.pop("queries/text")
    with cache_error(path, "`queries/text`: expected a dataset, found a group",
                     dataset="queries/text"):
        open_cache(write_spec(path, d))


def test_empty_offsets_and_zero_dimension(spec):
    path, d = spec
    with cache_error(path, "`images/candidate_offsets`: has no elements; it needs n_images + 1 "
                           "(a single 0 when there are no images)",
                     dataset="images/candidate_offsets"):
        open_cache(write_spec(path, {**d, "images/candidate_offsets": np.zeros(0, np.int64)}))
    zero_d = {**d, "candidates/raw": np.zeros((9, 0), np.float32),
              "candidates/experts": np.zeros((9, K, 0), np.float32),
              "queries/text": np.zeros((3, 0), np.float32)}
    with cache_error(path, "`candidates/raw`: feature dimension D is 0", dataset="candidates/raw"):
        open_cache(write_spec(path, zero_d))


# ----------------------------------------------------------------------------- links, files


def test_external_link_refused_even_to_valid_data(spec, tmp_path):
    path, d = spec
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["raw"] = d["candidates/raw"]
    write_spec(path, {k: v for k, v in d.items() if k != "candidates/raw"})
    with h5py.File(path, "a") as f:
        f["candidates/raw"] = h5py.ExternalLink("other.h5", "/raw")
    with cache_error(path, "`candidates/raw`: external link to `other.h5:/raw` is not allowed "
                           "(a cache must be self-contained)", dataset="candidates/raw"):
        open_cache(path)


def test_external_link_anywhere_refused(spec):
    path, d = spec
    write_spec(path, d)
    with h5py.File(path, "a") as f:
        f["extra/notes"] = h5py.ExternalLink("missing.h5", "/x")
    with cache_error(path, "`extra/notes`: external link to `missing.h5:/x` is not allowed "
                           "(a cache must be self-contained)", dataset="extra/notes"):
        open_cache(path)


def test_dangling_soft_link_refused(spec):
    path, d = spec
    write_spec(path, {k: v for k, v in d.items() if k != "images/id"})
    with h5py.File(path, "a") as f:
        f["images/id"] = h5py.SoftLink("/nowhere")
    with cache_error(path, "`images/id`: soft link to `/nowhere` points to no object in the file",
                     dataset="images/id"):
        open_cache(path)


def test_virtual_dataset_refused(spec, tmp_path):
    path, d = spec
    raw = d.pop("candidates/raw")
    with h5py.File(tmp_path / "src.h5", "w") as f:
        f["raw"] = raw
    write_spec(path, d)
    layout = h5py.VirtualLayout(shape=raw.shape, dtype=raw.dtype)
    layout[:] = h5py.VirtualSource(str(tmp_path / "src.h5"), "raw", shape=raw.shape)
    with h5py.File(path, "a") as f:
        f.create_virtual_dataset("candidates/raw", layout)
    with cache_error(path, "`candidates/raw`: virtual datasets are not allowed (a cache must be "
                           "self-contained)", dataset="candidates/raw"):
        open_cache(path)


def test_external_raw_storage_refused(spec, tmp_path):
    path, d = spec
    raw = d.pop("candidates/raw")
    write_spec(path, d)
    (tmp_path / "raw.bin").write_bytes(raw.tobytes())
    with h5py.File(path, "a") as f:
        f.create_dataset("candidates/raw", shape=raw.shape, dtype=raw.dtype,
                         external=[("raw.bin", 0, raw.nbytes)])
    with cache_error(path, "`candidates/raw`: raw data stored in external file `raw.bin` is not "
                           "allowed (a cache must be self-contained)", dataset="candidates/raw"):
        open_cache(path)


def test_truncated_file(spec):
    path, d = spec
    data = write_spec(path, d).read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    prefix = f"invalid cache `{path}`: truncated or corrupt HDF5 file ("
    with pytest.raises(CacheError, match="^" + re.escape(prefix) + r".*truncated file.*\)$") as e:
        open_cache(path)
    assert "\n" not in str(e.value) and (e.value.path, e.value.dataset) == (path, None)


def test_not_hdf5_and_missing_file(tmp_path):
    path = tmp_path / "notes.h5"
    path.write_text("image,query,iou\n0,0,0.5\n")
    with cache_error(path, "not an HDF5 file (no HDF5 signature)"):
        open_cache(path)
    with cache_error(tmp_path / "none.h5", "no such file"):
        open_cache(tmp_path / "none.h5")
    with cache_error(tmp_path, "not a regular file"):
        open_cache(tmp_path)


def test_corrupted_bytes_give_cache_error_or_valid_data(spec):
    """Random garbage over 64 bytes anywhere: a CacheError or a readable cache, never another error."""
    path, d = spec
    good = write_spec(path, d).read_bytes()
    rng = np.random.default_rng(5)
    outcomes = set()
    for start in rng.integers(0, len(good) - 64, size=30):
        bad = bytearray(good)
        bad[start:start + 64] = rng.integers(0, 256, size=64, dtype=np.uint8).tobytes()
        path.write_bytes(bytes(bad))
        try:
            with open_cache(path) as cache:
                cache.validate_features()
                cache.read_text(np.arange(cache.n_queries))
            outcomes.add("ok")
        except CacheError as err:
            assert "\n" not in str(err) and str(err).startswith(f"invalid cache `{path}`: ")
            outcomes.add("error")
    assert "error" in outcomes      # the corruption was noticed at least once


# ----------------------------------------------------------------------------- writer checks


def test_writer_rejects_bad_inputs(tmp_path):
    a = make_arrays()
    cases = [
        (dict(raw=np.where(np.arange(9)[:, None] == 1, np.nan, a["raw"])), ValueError,
         "`raw` row 1: non-finite value (stored as float32)"),
        (dict(expert_features=np.where(np.arange(K)[None, :, None] == 1, 0.0,
                                       a["expert_features"])), ValueError,
         "`expert_features` row 0 (expert 1): zero vector (stored as float32)"),
        (dict(raw=np.full((9, D), 1e5), dtype="float16"), ValueError,   # float16 max is 65504
         "`raw` row 0: non-finite value (stored as float16)"),
        (dict(raw=np.where(np.arange(9)[:, None] == 2, 1e-9, a["raw"]), dtype="float16"),
         ValueError, "`raw` row 2: zero vector (stored as float16)"),   # 1e-9 < 2**-25 -> 0
        (dict(candidate_offsets=[0, 3, 2, 7, 9]), ValueError,
         "`candidate_offsets` row 2: offsets decrease (2 after 3)"),
        (dict(candidate_offsets=[0, 3, 3, 7, 8]), ValueError,
         "`candidate_offsets` row 4: last offset is 8, expected 9 (the number of rows of `raw`)"),
        (dict(iou=np.r_[a["iou"][:-1], 1.5]), ValueError, "`iou` row 12: IoU 1.5 is outside [0, 1]"),
        (dict(iou=a["iou"][:-1]), ValueError,
         "`iou` must have 13 values (one per candidate of each sample's image), found 12"),
        (dict(iou_offsets=[0, 3, 6, 11, 13, 13]), ValueError,
         "`iou_offsets` row 1: sample 1 has 3 IoU values but its image 2 has 4 candidates"),
        (dict(sample_image=[0, 2, 2, 4, 1]), ValueError,
         "`image` row 3: image index 4 is out of range [0, 4) (add it first)"),
        (dict(split=["train", "val", "dev", "test", "test"]), ValueError,
         "`split` row 2: split 'dev' is not one of 'train', 'val', 'test'"),
        (dict(labels=["a", "b"]), ValueError, "`labels` must have 3 entries, found 2"),
        (dict(labels=["a", 2, "c"]), TypeError, "`labels` row 1: expected a string, found int"),
        (dict(text=a["text"][:, :6]), ValueError, "`text` must have shape [n, 8], found (3, 6)"),
        (dict(dtype="float64"), ValueError, "`dtype` must be float16 or float32, found float64"),
        (dict(experts=[]), ValueError, "`experts` must name at least one expert, found none"),
    ]
    for change, kind, message in cases:
        target = tmp_path / "c.h5"
        with pytest.raises(kind, match="^" + re.escape(message) + "$"):
            write_cache(target, **{**a, **change})
        assert list(tmp_path.iterdir()) == []       # nothing written, no temp file left


def test_writer_aborts_atomically_and_keeps_old_file(tmp_path):
    a = make_arrays()
    target = write_cache(tmp_path / "c.h5", **a)
    before = target.read_bytes()
    with pytest.raises(RuntimeError, match="boom"):
        with CacheWriter(target, experts=EXPERTS, dim=D) as w:
            w.add_images(a["raw"], a["expert_features"], COUNTS)
            raise RuntimeError("boom")
    assert target.read_bytes() == before and list(tmp_path.iterdir()) == [target]


def test_writer_optional_datasets_all_or_nothing(tmp_path):
    a = make_arrays()
    with CacheWriter(tmp_path / "c.h5", experts=EXPERTS, dim=D) as w:
        w.add_images(a["raw"][:3], a["expert_features"][:3], [3])
        with pytest.raises(ValueError, match=re.escape(
                "`images/id` was not given in earlier calls; give it in every call or in none")):
            w.add_images(a["raw"][3:], a["expert_features"][3:], [0, 4, 2], ["a", "b", "c"])
        w.add_queries(a["text"], a["labels"])
        with pytest.raises(ValueError, match=re.escape(
                "`image` row 0: image index 1 is out of range [0, 1) (add it first)")):
            w.add_samples([1], [0], [])
        w.add_samples([0], [0], [0.1, 0.2, 0.3], split=["val"])
        with pytest.raises(ValueError, match=re.escape(
                "`samples/split` was given in earlier calls; give it in every call or in none")):
            w.add_samples([0], [1], [0.1, 0.2, 0.3])
    with open_cache(tmp_path / "c.h5") as cache:
        assert cache.n_images == 1 and cache.image_ids is None and cache.has_split
        np.testing.assert_array_equal(cache.split, ["val"])


def test_docs_example_runs(tmp_path, monkeypatch):
    """The example of docs/formats/cache.md runs as written."""
    text = (pathlib.Path(__file__).parents[1] / "docs" / "formats" / "cache.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "docs/formats/cache.md has no python example"
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "docs/formats/cache.md", "exec"), {})


# -- the per-process index of validated files (a worker opens its cache once per chunk task)

def _settled_clock(monkeypatch, path):
    """Make ``path`` look settled (changed long before now) to the reader's clock."""
    import qmsr_oracle.cache.reader as reader

    ctime = path.stat().st_ctime_ns
    monkeypatch.setattr(reader.time, "time_ns", lambda: ctime + 10 * reader._SETTLED_NS)


def test_a_settled_file_is_validated_once_per_process(spec, monkeypatch):
    import qmsr_oracle.cache.reader as reader

    path = write_spec(*spec)
    monkeypatch.setattr(reader, "_VALIDATED", {})
    loads = []
    real = reader.CacheReader._load
    monkeypatch.setattr(reader.CacheReader, "_load", lambda self: loads.append(1) or real(self))
    with open_cache(path) as c:  # just written: not settled, so validated and not remembered
        first = (c.iou.copy(), c.split.copy(), c.candidate_offsets.copy())
    with open_cache(path):
        pass
    assert len(loads) == 2 and reader._VALIDATED == {}
    _settled_clock(monkeypatch, path)
    for _ in range(3):
        with open_cache(path) as c:
            assert np.array_equal(c.iou, first[0]) and np.array_equal(c.split, first[1])
            assert np.array_equal(c.candidate_offsets, first[2])
            raw, experts = c.read_candidates(0, 2)  # the feature handles are this file's
            assert raw.shape[0] == 2 and experts.shape[:2] == (2, c.K)
            assert not c.iou.flags.writeable
    assert len(loads) == 3  # validated once more, then remembered


def test_a_file_rewritten_in_place_is_validated_again(spec, monkeypatch, tmp_path):
    import time

    import qmsr_oracle.cache.reader as reader

    path = write_spec(*spec)
    monkeypatch.setattr(reader, "_VALIDATED", {})
    _settled_clock(monkeypatch, path)
    with open_cache(path):
        pass
    assert len(reader._VALIDATED) == 1
    time.sleep(0.05)  # past the file system's timestamp granularity: the rewrite's change time is later
    with h5py.File(path, "r+") as f:  # same size: the IoU of the first pair out of range
        iou = f["samples/iou"][()]
        iou[0] = 2.0
        f["samples/iou"][...] = iou
    with pytest.raises(CacheError, match="samples/iou"):
        open_cache(path)
