"""Property-based fuzzing of the v1 cache reader (``qmsr_oracle/cache/``) and the CLI.

Hypothesis builds small valid caches (`specs`: 1--5 images of 1--12
candidates, K = 1--4 experts, D = 1--8, float16 or float32, optional
``images/id``, ``samples/split``, ``samples/source``), written with plain h5py
by ``tests/cachegen.py``, then breaks each one in exactly one way
(`MUTATIONS`: every rule of ``../shared/cache-format.md``, wrong dtypes, wrong
ranks, empty datasets, offsets that overflow or go backwards, links and
virtual datasets). Every broken cache must end in the reader's one-line
`CacheError` naming the dataset (or root attribute) in backticks, and the row
where the mutation has one, and ``qmsr-oracle solve --space raw`` must exit
with status 2 and exactly one line on stderr: never a traceback, a hang or a
wrong result. Files cut at random lengths and random byte overwrites are
fuzzed too. Valid caches, plain or stored in unusual but legal ways
(`VALID_VARIANTS`), must read back the exact values written, and the CLI's
NDCG@10 of the ``raw`` space must match an independent computation.

The number of cases per kind is printed at the end of the run by the last
test, on the terminal, also without ``-s``:
``fuzz reader: N cases, M kinds (kind: n, ...); byte overwrites: ...``.
Gaps it found in the reader and the CLI (now fixed) are the `test_regression_*` tests below.

Bounded time: ``derandomize=True`` (the same examples on every run, no
example database), a fixed number of examples per kind (`EXAMPLES` for each
of the ~100 mutation kinds, `FILE_EXAMPLES`, `VALID_EXAMPLES`): ~630 cases,
25--45 s on the loaded 2-core development machine, so under 60 s in CI. Each
case runs under `case_limits`: a 30 s alarm (a hang fails the test at once,
without minutes of shrinking), a 120 s `faulthandler` watchdog that ends the
run if a hang sits inside C code, and a memory cap.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import faulthandler
import io
import json
import os
import pathlib
import posixpath
import re
import signal
import sys
import tempfile
from typing import Callable

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import qmsr_oracle.oracle  # noqa: F401  (the CLI imports it lazily: here, not inside a timed case)
import scipy.special  # noqa: F401  (likewise)
from qmsr_oracle.cache import CacheError, open_cache
from qmsr_oracle.cli import main
from tests.cachegen import build_arrays, write_h5_cache

resource = pytest.importorskip("resource", reason="the memory cap needs POSIX resource limits")

pytestmark = pytest.mark.skipif(not hasattr(signal, "setitimer"),
                                reason="the hang guard needs POSIX interval timers")

EXAMPLES = 5          # per mutation kind
FILE_EXAMPLES = 40    # truncations and byte overwrites
VALID_EXAMPLES = 12   # per valid storage variant
# one case (write, mutate, read, CLI): ~0.05 s unloaded, <= 0.5 s loaded; the
# limit is wide because a machine at load 10+ stretched single cases past 5 s
# (the heavy modules the CLI imports lazily are imported below, not inside a case)
CASE_SECONDS = 30
WATCHDOG_SECONDS = 120
MEMORY_HEADROOM = 2**30  # address space a case may add (tiny files need a few MB)

FUZZ = settings(deadline=None, derandomize=True, database=None, print_blob=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

STR = h5py.string_dtype()
SPLITS = ("train", "val", "test")
FEATURES = ("candidates/raw", "candidates/experts", "queries/text")
INDEXES = ("images/candidate_offsets", "samples/image", "samples/query", "samples/iou_offsets")
OFFSETS = ("images/candidate_offsets", "samples/iou_offsets")
REQUIRED = (*FEATURES, "queries/label", *INDEXES, "samples/iou")
OPTIONAL = ("images/id", "samples/split", "samples/source")
STRINGS = ("queries/label", *OPTIONAL)
DATASETS = REQUIRED + OPTIONAL
ROLE = {**dict.fromkeys(FEATURES, "feature"), **dict.fromkeys(INDEXES, "index"),
        "samples/iou": "float", **dict.fromkeys(STRINGS, "string")}
INT64 = (-2**63, 2**63 - 1)

CASES = collections.Counter()  # kind -> cases run, printed by `test_zz_case_counts`
OVERWRITES = collections.Counter()  # outcome of the byte overwrites: refused / read back
REAL_STDERR = [None]  # the terminal's stderr (pytest captures fd 2), for the watchdog's dump

# ----------------------------------------------------------------------------- valid caches


@dataclasses.dataclass(frozen=True)
class Spec:
    """Parameters of one small valid cache (the arrays come from `seed`)."""

    seed: int
    counts: tuple
    K: int
    D: int
    n_queries: int
    samples_per_image: int
    dtype: str
    split: bool
    source: bool
    ids: bool


specs = st.builds(
    Spec, seed=st.integers(0, 2**32 - 1),
    counts=st.lists(st.integers(1, 12), min_size=1, max_size=5).map(tuple),
    K=st.integers(1, 4), D=st.integers(1, 8), n_queries=st.integers(1, 4),
    samples_per_image=st.integers(1, 4), dtype=st.sampled_from(["float16", "float32"]),
    split=st.booleans(), source=st.booleans(), ids=st.booleans())


def arrays_of(spec):
    """The arrays of `spec`'s cache (float64 features, as `build_arrays` gives them)."""
    rng = np.random.default_rng(spec.seed)
    a = build_arrays(rng, n_images=len(spec.counts), K=spec.K, dim=spec.D, counts=spec.counts,
                     n_queries=spec.n_queries, samples_per_image=spec.samples_per_image,
                     split=spec.split)
    if spec.ids:
        a["image_ids"] = [f"img{i:03d}" for i in range(len(spec.counts))]
    if spec.source:
        a["source"] = [("UIIS", "USIS10K")[s % 2] for s in range(len(a["sample_image"]))]
    return a


def write_file(path, spec, a):
    write_h5_cache(path, a, dtype=spec.dtype)
    with h5py.File(path, "r+") as f:
        for name, key in (("images/id", "image_ids"), ("samples/source", "source")):
            if key in a:
                f.create_dataset(name, data=np.array(a[key], dtype=object), dtype=STR)
    return path


@dataclasses.dataclass(frozen=True)
class Case:
    """A valid cache being broken: its spec, its arrays and a scratch folder."""

    spec: Spec
    arrays: dict
    folder: pathlib.Path

    @property
    def n_images(self):
        return len(self.spec.counts)

    @property
    def n_samples(self):
        return len(self.arrays["sample_image"])

    @property
    def n_queries(self):
        return self.spec.n_queries


# ----------------------------------------------------------------------------- mutations


@dataclasses.dataclass(frozen=True)
class Hit:
    """Where the reader must say the file is broken (`datasets`: when the mutation picks them)."""

    datasets: tuple = ()
    row: int | None = None
    expert: int | None = None


@dataclasses.dataclass(frozen=True)
class Mutation:
    """``apply(f, case, draw) -> Hit`` breaks one rule of the open file `f`.

    `names`: the datasets or attributes the error may name (a consistency
    error may be blamed on either side); None: the one the Hit names.
    """

    apply: Callable
    names: tuple | None


def _replace(f, name, data, dtype=None):
    """Re-create dataset `name` holding `data` (any shape, h5py.Empty for a null dataspace)."""
    if name in f:
        del f[name]
    if isinstance(data, h5py.Empty):
        f.create_dataset(name, data=data)
    elif dtype is not None and h5py.check_string_dtype(np.dtype(dtype)) is not None:
        f.create_dataset(name, data=np.asarray(data, dtype=object), dtype=STR)
    else:
        f.create_dataset(name, data=np.asarray(data, dtype=dtype))


def _row(draw, n):
    return draw(st.integers(0, n - 1))


def _ensure(f, name, case):
    """Dataset `name`, created with valid strings if the optional dataset is absent."""
    if name not in f:
        n = case.n_images if name == "images/id" else case.n_samples
        fill = "test" if name == "samples/split" else "x"
        f.create_dataset(name, data=np.array([fill] * n, dtype=object), dtype=STR)
    return f[name]


def _feature_row(f, name, case, draw):
    if name == "queries/text":  # a query some sample uses (see test_unreferenced_text_row...)
        return draw(st.sampled_from(sorted(set(case.arrays["sample_query"].tolist()))))
    return _row(draw, f[name].shape[0])


def nonfinite(name):
    def apply(f, case, draw):
        ds = f[name]
        row = _feature_row(f, name, case, draw)
        index = (row, *(_row(draw, n) for n in ds.shape[1:]))
        ds[index] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        return Hit(row=row, expert=index[1] if ds.ndim == 3 else None)
    return apply


def zero_vector(name):
    def apply(f, case, draw):
        ds = f[name]
        row = _feature_row(f, name, case, draw)
        index = (row, *(_row(draw, n) for n in ds.shape[1:-1]))
        ds[index] = draw(st.sampled_from([0.0, -0.0]))
        return Hit(row=row, expert=index[1] if ds.ndim == 3 else None)
    return apply


WRONG_DTYPES = {  # per role, dtypes the format forbids ("str": variable-length strings)
    "feature": ["int8", "int16", "int32", "int64", "uint8", "float64", "bool", "complex64", "str"],
    "index": ["float16", "float32", "float64", "uint64", "bool", "complex128", "str"],
    "float": ["int8", "int32", "int64", "uint16", "bool", "complex64", "str"],
    "string": ["int64", "uint8", "float32", "float64"],
}


def wrong_dtype(name):
    def apply(f, case, draw):
        data = _ensure(f, name, case)[()]
        dtype = draw(st.sampled_from(WRONG_DTYPES[ROLE[name]]))
        if dtype == "str":
            new = np.array([str(v) for v in data.ravel()], dtype=object).reshape(data.shape)
            _replace(f, name, new, STR)
        elif data.dtype == object:  # strings -> numbers
            _replace(f, name, np.arange(data.size).reshape(data.shape), dtype)
        else:
            with np.errstate(all="ignore"):
                _replace(f, name, data.astype(dtype), dtype)
        return Hit()
    return apply


def wrong_rank(name):
    """The dataset with one rank too few or too many, a scalar, or a null dataspace."""
    def apply(f, case, draw):
        ds = _ensure(f, name, case)
        data, dtype = ds[()], ds.dtype
        target = draw(st.sampled_from([r for r in (0, 1, 2, 3, 4) if r != data.ndim] + ["null"]))
        if target == "null":
            new = h5py.Empty(dtype)
        elif target == 0:
            new = data.flat[0]
        elif target < data.ndim:
            new = data.reshape(data.shape[:target - 1] + (-1,))
        else:
            new = data.reshape(data.shape + (1,) * (target - data.ndim))
        _replace(f, name, new, dtype)
        return Hit()
    return apply


def resize_axis(name, axis, *, lengths=None):
    """Axis `axis` of `name` resized (rows repeated cyclically) to a length it must not have."""
    def apply(f, case, draw):
        ds = _ensure(f, name, case)
        data, dtype = ds[()], ds.dtype
        old = data.shape[axis]
        if lengths is None:
            new_len = draw(st.integers(1, old + 3).filter(lambda n: n != old))
        else:
            new_len = draw(lengths.filter(lambda n: n != old))
        _replace(f, name, np.take(data, np.arange(new_len) % old, axis=axis), dtype)
        return Hit()
    return apply


def experts_count(f, case, draw):
    """K of ``candidates/experts`` differs from the ``experts`` attribute (either side changed)."""
    K = case.spec.K
    new_k = draw(st.integers(1, K + 3).filter(lambda k: k != K))
    if draw(st.booleans()):
        f.attrs["experts"] = np.array([f"X{e}" for e in range(new_k)], dtype=STR)
        return Hit()
    return resize_axis("candidates/experts", 1, lengths=st.just(new_k))(f, case, draw)


def offsets_start(name):
    def apply(f, case, draw):
        f[name][0] = draw(st.one_of(st.integers(INT64[0], -1), st.integers(1, INT64[1])))
        return Hit(row=0)
    return apply


def offsets_backwards(name):
    def apply(f, case, draw):
        o = f[name][()]
        i = draw(st.integers(1, len(o) - 1))
        f[name][i] = draw(st.integers(INT64[0], int(o[i - 1]) - 1))
        return Hit(row=i)
    return apply


def offsets_overflow(name):
    """One offset near ``2**63 - 1``: the next one goes backwards, or the last is wrong."""
    def apply(f, case, draw):
        n = f[name].shape[0] - 1
        i = draw(st.integers(1, n))
        f[name][i] = draw(st.integers(2**62, INT64[1]))
        return Hit(row=i + 1 if i < n else n)
    return apply


def offsets_end(name):
    def apply(f, case, draw):
        o = f[name][()]
        n = len(o) - 1
        f[name][n] = draw(st.integers(*INT64).filter(lambda v: v != o[n]))
        return Hit(row=n)
    return apply


def iou_count(f, case, draw):
    """Sample s gets more or fewer IoU values than its image has candidates (offsets still tile)."""
    o, iou = case.arrays["iou_offsets"], case.arrays["iou"]
    s = _row(draw, case.n_samples)
    old = int(o[s + 1] - o[s])
    new = draw(st.integers(0, old + 3).filter(lambda n: n != old))
    seg = np.resize(iou[o[s]:o[s + 1]], new)
    _replace(f, "samples/iou", np.concatenate([iou[:o[s]], seg, iou[o[s + 1]:]]), np.float32)
    _replace(f, "samples/iou_offsets", np.r_[o[:s + 1], o[s + 1:] + new - old], np.int64)
    return Hit(row=s)


def index_range(name, bound):
    def apply(f, case, draw):
        n = getattr(case, bound)
        s = _row(draw, case.n_samples)
        f[name][s] = draw(st.one_of(st.just(n), st.integers(INT64[0], -1),
                                    st.integers(n, INT64[1])))
        return Hit(row=s)
    return apply


def iou_range(f, case, draw):
    r = _row(draw, len(case.arrays["iou"]))
    f["samples/iou"][r] = draw(st.one_of(
        st.floats(width=32, max_value=0.0).filter(lambda v: v < 0),
        st.floats(width=32, min_value=1.0).filter(lambda v: v > 1),
        st.just(np.nan)))
    return Hit(row=r)


def missing(name):
    def apply(f, case, draw):
        del f[name]
        return Hit()
    return apply


def group_instead(f, case, draw):
    name = draw(st.sampled_from([n for n in DATASETS if n in f]))
    del f[name]
    f.create_group(name).create_dataset("values", data=np.zeros(3))
    return Hit(datasets=(name,))


def attr_missing(name):
    def apply(f, case, draw):
        del f.attrs[name]
        return Hit()
    return apply


TEXT = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12)
BAD_ATTR = {
    "format": st.one_of(TEXT.filter(lambda s: s != "qmsr-cache"),
                        st.sampled_from(["QMSR-CACHE", "qmsr-cache ", "qmsr_cache", ""]),
                        st.integers(*INT64),
                        st.floats(), st.just(np.array(["qmsr-cache"], dtype=STR))),
    "version": st.one_of(st.integers(*INT64).filter(lambda v: v != 1),
                         st.sampled_from(["1", b"1", 1.0, True, np.float32(1)]),
                         st.just(np.array([1])), st.floats()),
    "experts": st.one_of(st.integers(*INT64), TEXT, st.just(np.array([], dtype=STR)),
                         st.just(np.array([["E0"], ["E1"]], dtype=STR)),
                         st.just(np.arange(3)), st.just(np.ones(2))),
}


def attr_value(name):
    def apply(f, case, draw):
        f.attrs[name] = draw(BAD_ATTR[name])
        return Hit()
    return apply


def split_value(f, case, draw):
    ds = _ensure(f, "samples/split", case)
    s = _row(draw, case.n_samples)
    ds[s] = draw(st.one_of(TEXT.filter(lambda v: v not in SPLITS),
                           st.sampled_from(["Test", "TRAIN", " val", "test ", "dev", ""])))
    return Hit(row=s)


def _is_utf8(b):
    try:
        b.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def not_utf8(name):
    def apply(f, case, draw):
        ds = _ensure(f, name, case)
        s = _row(draw, ds.shape[0])
        ds[s] = draw(st.one_of(st.sampled_from([b"\xff", b"\xc3", b"ab\xed\xa0\x80", b"\x80z"]),
                               st.binary(min_size=1, max_size=6).filter(
                                   lambda b: b"\x00" not in b and not _is_utf8(b))))
        return Hit(row=s)
    return apply


GROUPS = ("candidates", "images", "queries", "samples")


def _link_target(f, draw, extra):
    return draw(st.sampled_from([n for n in DATASETS if n in f] + list(GROUPS) + [extra]))


def external_link(f, case, draw):
    """A dataset or group replaced by (or an extra name made) an external link."""
    other = write_file(case.folder / "other.h5", case.spec, case.arrays)
    target = _link_target(f, draw, "extra/elsewhere")
    filename = draw(st.sampled_from([str(other), other.name, "missing.h5"]))
    if target in f:
        del f[target]
    f[target] = h5py.ExternalLink(filename, "/" + target)
    return Hit(datasets=(target,))


def dangling_soft_link(f, case, draw):
    """A soft link to no object: to a missing path, to itself, or a two-link cycle."""
    target = _link_target(f, draw, "extra/nowhere")
    how = draw(st.sampled_from(["missing", "self", "cycle"]))
    if target in f:
        del f[target]
    if how == "missing":
        f[target] = h5py.SoftLink("/no/such/" + target)
    elif how == "self":
        f[target] = h5py.SoftLink("/" + target)
    else:
        f[target] = h5py.SoftLink("/extra/loop")
        f["extra/loop"] = h5py.SoftLink("/" + target)
        return Hit(datasets=(target, "extra/loop"))  # both point nowhere
    return Hit(datasets=(target,))


NUMERIC = (*FEATURES, *INDEXES, "samples/iou")


def virtual_dataset(f, case, draw):
    """A numeric dataset replaced by a virtual one mapping this file or another file."""
    target = draw(st.sampled_from(NUMERIC))
    data = f[target][()]
    if draw(st.booleans()):
        f["store/" + target] = data
        source = h5py.VirtualSource(".", "store/" + target, shape=data.shape, dtype=data.dtype)
    else:
        other = write_file(case.folder / "other.h5", case.spec, case.arrays)
        source = h5py.VirtualSource(str(other), target, shape=data.shape, dtype=data.dtype)
    layout = h5py.VirtualLayout(shape=data.shape, dtype=data.dtype)
    layout[...] = source
    del f[target]
    f.create_virtual_dataset(target, layout)
    return Hit(datasets=(target,))


def external_storage(f, case, draw):
    """A numeric dataset whose raw data lives in an external file."""
    target = draw(st.sampled_from(NUMERIC))
    data = f[target][()]
    raw_file = case.folder / "raw.bin"
    data.tofile(raw_file)
    del f[target]
    f.create_dataset(target, shape=data.shape, dtype=data.dtype,
                     external=[(str(raw_file), 0, data.nbytes)])
    return Hit(datasets=(target,))


def _table(pattern, make, names, blame=None):
    """``{pattern.format(name): Mutation(make(name), blame or (name,))}``."""
    return {pattern.format(n): Mutation(make(n), blame(n) if blame else (n,)) for n in names}


# A changed length of a dataset that defines a size is blamed on the dataset checked against it.
CHECKED_AGAINST = {"candidates/raw": "candidates/experts", "queries/text": "queries/label",
                   "samples/image": "samples/query", "samples/iou": "samples/iou_offsets",
                   "images/candidate_offsets": "images/id"}


def _length_blame(name):
    return (name, CHECKED_AGAINST[name]) if name in CHECKED_AGAINST else (name,)


MUTATIONS = {
    **_table("nonfinite:{}", nonfinite, FEATURES),
    **_table("zero-vector:{}", zero_vector, FEATURES),
    **_table("dtype:{}", wrong_dtype, DATASETS),
    **_table("rank:{}", wrong_rank, DATASETS),
    **_table("rows:{}", lambda n: resize_axis(n, 0), DATASETS, _length_blame),
    **_table("empty:{}", lambda n: resize_axis(n, 0, lengths=st.just(0)), DATASETS,
             _length_blame),
    "D:candidates/raw": Mutation(resize_axis("candidates/raw", 1, lengths=st.integers(0, 9)),
                                 ("candidates/raw", "candidates/experts")),
    "D:candidates/experts": Mutation(resize_axis("candidates/experts", 2), ("candidates/experts",)),
    "D:queries/text": Mutation(resize_axis("queries/text", 1), ("queries/text",)),
    "K:candidates/experts": Mutation(experts_count, ("candidates/experts",)),
    **_table("offsets-start:{}", offsets_start, OFFSETS),
    **_table("offsets-backwards:{}", offsets_backwards, OFFSETS),
    **_table("offsets-overflow:{}", offsets_overflow, OFFSETS),
    **_table("offsets-end:{}", offsets_end, OFFSETS),
    "iou-count:samples/iou_offsets": Mutation(iou_count, ("samples/iou_offsets",)),
    "range:samples/image": Mutation(index_range("samples/image", "n_images"), ("samples/image",)),
    "range:samples/query": Mutation(index_range("samples/query", "n_queries"), ("samples/query",)),
    "range:samples/iou": Mutation(iou_range, ("samples/iou",)),
    **_table("missing:{}", missing, REQUIRED),
    "group-instead": Mutation(group_instead, None),
    **_table("attr-missing:{}", attr_missing, ("format", "version", "experts")),
    **_table("attr-value:{}", attr_value, ("format", "version", "experts")),
    "value:samples/split": Mutation(split_value, ("samples/split",)),
    **_table("utf8:{}", not_utf8, STRINGS),
    "external-link": Mutation(external_link, None),
    "dangling-soft-link": Mutation(dangling_soft_link, None),
    "virtual-dataset": Mutation(virtual_dataset, None),
    "external-storage": Mutation(external_storage, None),
}

# ----------------------------------------------------------------------------- running a case


class CaseHang(BaseException):
    """A case ran past its time limit.

    A BaseException, so that no ``except`` in the code under test turns it
    into an error message and Hypothesis fails at once instead of spending
    minutes shrinking an example that takes the full limit on every try; the
    traceback shows where the code hung.
    """


def _address_space():
    """This process's virtual memory size in bytes (Linux), or None."""
    try:
        with open("/proc/self/status") as fh:
            return int(re.search(r"VmSize:\s+(\d+) kB", fh.read()).group(1)) * 1024
    except (OSError, AttributeError):
        return None


@contextlib.contextmanager
def case_limits(case, seconds=CASE_SECONDS):
    """Run one case under a time limit and a memory cap.

    More than `seconds` raises `CaseHang` (a hang inside C code, where the
    alarm cannot interrupt, is caught by the `faulthandler` watchdog, which
    ends the run). The address space may grow by `MEMORY_HEADROOM` only:
    libhdf5 allocates the length that a variable-length string claims in the
    file (up to 4 GiB) before checking it, so a corrupted length would
    otherwise take seconds and gigabytes (see
    `test_huge_string_length_in_experts_attribute_fails_fast`); under the cap
    the allocation fails and the reader reports the dataset.
    """
    def on_alarm(signum, frame):
        raise CaseHang(f"hang: {case} ran longer than {seconds} s")

    old_handler = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    faulthandler.dump_traceback_later(WATCHDOG_SECONDS, exit=True,
                                      file=REAL_STDERR[0] or sys.stderr)
    old_cap = resource.getrlimit(resource.RLIMIT_AS)
    size = _address_space()
    if size is not None:
        cap = size + MEMORY_HEADROOM
        if old_cap[1] != resource.RLIM_INFINITY:
            cap = min(cap, old_cap[1])
        resource.setrlimit(resource.RLIMIT_AS, (cap, old_cap[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old_cap)
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old_handler)
        faulthandler.cancel_dump_traceback_later()


def run_cli(path, *extra):
    """``(status, stdout, stderr)`` of ``qmsr-oracle solve``; stderr includes writes to fd 2."""
    out, err = io.StringIO(), io.StringIO()
    with tempfile.TemporaryFile() as fd2:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(fd2.fileno(), 2)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                status = main(["solve", "--cache", str(path), "--space", "raw", "--quiet", *extra])
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        fd2.seek(0)
        c_err = fd2.read().decode("utf-8", "replace")
    return status, out.getvalue(), err.getvalue() + c_err


def read_everything(path, *, chunk):
    """Every value the reader gives, reading features in chunks of `chunk` candidates."""
    with open_cache(path) as c:
        c.validate_features(max_candidates=chunk)
        text = c.read_text(np.arange(c.n_queries))
        raw = np.empty((0, c.D), np.float32)
        experts = np.empty((0, c.K, c.D), np.float32)
        for i0, i1 in c.iter_image_chunks(max_candidates=chunk):
            r, e = c.read_candidates(int(c.candidate_offsets[i0]), int(c.candidate_offsets[i1]))
            raw, experts = np.concatenate([raw, r]), np.concatenate([experts, e])
        got = {name: getattr(c, name) for name in (
            "experts", "K", "D", "feature_dtype", "n_images", "n_candidates", "n_queries",
            "n_samples", "n_pairs", "candidate_offsets", "image_ids", "query_labels",
            "sample_image", "sample_query", "iou_offsets", "iou", "split", "has_split", "source")}
    return {**got, "raw": raw, "expert_features": experts, "text": text}


def assert_follows_rules(got):
    """The format's rules, checked directly on what the reader returned."""
    o, n_cand = got["candidate_offsets"], got["n_candidates"]
    assert o[0] == 0 and np.all(np.diff(o) >= 0) and o[-1] == n_cand
    io_ = got["iou_offsets"]
    assert io_[0] == 0 and np.all(np.diff(io_) >= 0) and io_[-1] == got["n_pairs"]
    img, q = got["sample_image"], got["sample_query"]
    assert np.all((img >= 0) & (img < got["n_images"]))
    assert np.all((q >= 0) & (q < got["n_queries"]))
    assert np.array_equal(np.diff(io_), np.diff(o)[img])
    assert np.all((got["iou"] >= 0) & (got["iou"] <= 1))
    for name in ("raw", "expert_features", "text"):
        x = got[name].astype(np.float64)
        assert np.all(np.isfinite(x)) and np.all(np.abs(x).max(axis=-1) > 0), name
    assert set(got["split"].tolist()) <= set(SPLITS)


def assert_refused(path, names, hit, *, chunk):
    """The reader's one-line CacheError at `names` (and `hit`'s row); the CLI's exit 2."""
    with pytest.raises(CacheError) as info:
        read_everything(path, chunk=chunk)
    err, msg = info.value, str(info.value)
    assert "\n" not in msg and msg.startswith(f"invalid cache `{path}`: "), msg
    expected = hit.datasets if names is None else names
    assert err.dataset in expected, (msg, expected)
    assert f"`{err.dataset}`" in msg, msg
    if hit.row is not None:
        assert err.row == hit.row and f"row {hit.row}" in msg, (msg, hit)
    if hit.expert is not None:
        assert err.expert == hit.expert and f"(expert {hit.expert})" in msg, (msg, hit)
    # `--split all`: the whole file is read (a split's solve reads only the rows of its images)
    status, _, stderr = run_cli(path, "--split", "all")
    assert status == 2 and len(stderr.splitlines()) == 1 and "Traceback" not in stderr, stderr
    assert stderr.startswith("qmsr-oracle: error: invalid cache") and f"`{err.dataset}`" in stderr


# ----------------------------------------------------------------------------- the fuzz tests


@pytest.fixture(scope="module", autouse=True)
def _watchdog_output(pytestconfig):
    """Point the watchdog's traceback at the real stderr, past pytest's capture."""
    capture = pytestconfig.pluginmanager.get_plugin("capturemanager")
    with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
        fd = os.dup(sys.stderr.fileno())
    REAL_STDERR[0] = os.fdopen(fd, "w")
    yield
    REAL_STDERR[0].close()
    REAL_STDERR[0] = None


@pytest.mark.parametrize("kind", sorted(MUTATIONS))
@settings(FUZZ, max_examples=EXAMPLES)
@given(spec=specs, chunk=st.integers(1, 8), data=st.data())
def test_every_broken_rule_is_one_line_error(kind, spec, chunk, data):
    mutation = MUTATIONS[kind]
    with tempfile.TemporaryDirectory() as tmp, case_limits(f"{kind} of {spec}"):
        case = Case(spec, arrays_of(spec), pathlib.Path(tmp))
        path = write_file(case.folder / "cache.h5", spec, case.arrays)
        with h5py.File(path, "r+") as f:
            hit = mutation.apply(f, case, data.draw)
        assert_refused(path, mutation.names, hit, chunk=chunk)
    CASES[kind] += 1  # counted when complete (Hypothesis may abandon an example mid-draw)


@settings(FUZZ, max_examples=FILE_EXAMPLES)
@given(spec=specs, data=st.data())
def test_file_cut_at_random_length_is_one_line_error(spec, data):
    with tempfile.TemporaryDirectory() as tmp, case_limits(f"truncation of {spec}"):
        path = write_file(pathlib.Path(tmp) / "cache.h5", spec, arrays_of(spec))
        size = path.stat().st_size
        cut = data.draw(st.one_of(st.integers(0, size - 1),  # or within the last 64 bytes
                                  st.integers(max(0, size - 64), size - 1)))
        os.truncate(path, cut)
        with pytest.raises(CacheError) as info:
            read_everything(path, chunk=4)
        msg = str(info.value)
        assert "\n" not in msg and msg.startswith(f"invalid cache `{path}`: "), msg
        status, _, stderr = run_cli(path, "--split", "all")  # the whole file is read
        assert status == 2 and len(stderr.splitlines()) == 1 and "Traceback" not in stderr, stderr
        assert stderr.startswith(f"qmsr-oracle: error: invalid cache `{path}`"), stderr
    CASES["truncate"] += 1


def _data_regions(path):
    """``{name: (file offset, size)}`` of the contiguous numeric datasets of a valid cache."""
    with h5py.File(path, "r") as f:
        return {name: (f[name].id.get_offset(), f[name].id.get_storage_size())
                for name in NUMERIC if f[name].id.get_offset() is not None}


READ_NAME = {"candidates/raw": "raw", "candidates/experts": "expert_features",
             "queries/text": "text", "images/candidate_offsets": "candidate_offsets",
             "samples/image": "sample_image", "samples/query": "sample_query",
             "samples/iou_offsets": "iou_offsets", "samples/iou": "iou"}


@settings(FUZZ, max_examples=FILE_EXAMPLES)
@given(spec=specs, data=st.data())
def test_random_byte_overwrites_give_error_or_valid_data(spec, data):
    """Garbage anywhere: a one-line CacheError, or data that follow every rule and are unchanged
    wherever the garbage did not land."""
    with tempfile.TemporaryDirectory() as tmp, case_limits(f"overwrite of {spec}"):
        a = arrays_of(spec)
        path = write_file(pathlib.Path(tmp) / "cache.h5", spec, a)
        good = read_everything(path, chunk=4)
        regions = _data_regions(path)
        blob = bytearray(path.read_bytes())
        size = len(blob)
        start = data.draw(st.one_of(st.integers(0, 2047), st.integers(0, len(blob) - 1)))
        garbage = data.draw(st.binary(min_size=1, max_size=32))
        blob[start:start + len(garbage)] = garbage
        path.write_bytes(bytes(blob[:size]))
        stop = start + len(garbage)
        try:
            got = read_everything(path, chunk=4)
        except CacheError as err:
            OVERWRITES["refused"] += 1
            assert "\n" not in str(err) and str(err).startswith(f"invalid cache `{path}`: ")
            status, _, stderr = run_cli(path, "--split", "all")  # the whole file is read
            assert status == 2 and len(stderr.splitlines()) == 1, stderr
            assert "Traceback" not in stderr, stderr
            CASES["overwrite"] += 1
            return
        OVERWRITES["read back"] += 1
        assert_follows_rules(got)
        for name, (offset, size) in regions.items():
            if stop <= offset or start >= offset + size:
                assert np.array_equal(got[READ_NAME[name]], good[READ_NAME[name]]), name
        status, _, stderr = run_cli(path)
        assert status in (0, 2) and "Traceback" not in stderr, stderr
        assert len(stderr.splitlines()) == (status == 2), stderr
    CASES["overwrite"] += 1


# ----------------------------------------------------------------------------- valid caches


def _move_and_soft_link(f, case, draw):
    target = draw(st.sampled_from([n for n in DATASETS if n in f] + list(GROUPS)))
    f.require_group(posixpath.dirname("store/" + target))
    f.move(target, "store/" + target)
    f[target] = h5py.SoftLink("/store/" + target)


def _chunked_and_compressed(f, case, draw):
    for name in draw(st.lists(st.sampled_from([n for n in DATASETS if n in f]), min_size=1,
                              unique=True)):
        ds = f[name]
        data, dtype = ds[()], ds.dtype
        filters = {}
        if dtype != object:  # HDF5 refuses filters on variable-length strings
            filters = dict(compression=draw(st.sampled_from([None, "gzip", "lzf"])),
                           shuffle=draw(st.booleans()), fletcher32=draw(st.booleans()))
        del f[name]
        f.create_dataset(name, data=data, dtype=dtype, chunks=True, **filters)


def _extra_objects(f, case, draw):
    f.attrs["created_by"] = "fuzz"
    f["candidates"].attrs["note"] = np.arange(3)
    f["extra/numbers"] = np.arange(5.0)
    f["extra/alias"] = f[draw(st.sampled_from([n for n in DATASETS if n in f]))]  # hard link
    f.create_group("empty_group")


def _narrow_index_dtypes(f, case, draw):
    for name in INDEXES:
        _replace(f, name, f[name][()], draw(st.sampled_from(["int32", "uint32", "int16", "int64"])))


def _mixed_float_dtypes(f, case, draw):
    for name in FEATURES:
        _replace(f, name, f[name][()], draw(st.sampled_from(["float16", "float32"])))
    _replace(f, "samples/iou", f["samples/iou"][()].astype(np.float64), np.float64)  # exact


VALID_VARIANTS = {"plain": lambda f, case, draw: None, "soft-link": _move_and_soft_link,
                  "chunked": _chunked_and_compressed, "extra-objects": _extra_objects,
                  "narrow-index": _narrow_index_dtypes, "mixed-float": _mixed_float_dtypes}


def ndcg_at_10_of_raw(a, feats, stored_iou, test):
    """Mean NDCG@10 of ranking each test sample's candidates by cos(R_c, T), gain = IoU.

    Independent of the package: numpy only, ties by candidate order (stable sort).
    """
    raw = feats["raw"] / np.linalg.norm(feats["raw"], axis=1, keepdims=True)
    text = feats["text"] / np.linalg.norm(feats["text"], axis=1, keepdims=True)
    o, io_ = a["candidate_offsets"], a["iou_offsets"]
    values = []
    for s in np.flatnonzero(test):
        i, q = a["sample_image"][s], a["sample_query"][s]
        gain = stored_iou[io_[s]:io_[s + 1]].astype(np.float64)
        order = np.argsort(-(raw[o[i]:o[i + 1]] @ text[q]), kind="stable")[:10]
        ideal = np.sort(gain)[::-1][:10]
        idcg = ideal @ (1 / np.log2(np.arange(len(ideal)) + 2))
        if idcg > 0:
            values.append(gain[order] @ (1 / np.log2(np.arange(len(order)) + 2)) / idcg)
    return float(np.mean(values)) if values else None


@pytest.mark.parametrize("variant", sorted(VALID_VARIANTS))
@settings(FUZZ, max_examples=VALID_EXAMPLES)
@given(spec=specs, chunk=st.integers(1, 8), data=st.data())
def test_valid_cache_reads_exact_values(variant, spec, chunk, data):
    a = arrays_of(spec)
    with tempfile.TemporaryDirectory() as tmp, case_limits(f"valid:{variant} of {spec}"):
        case = Case(spec, a, pathlib.Path(tmp))
        path = write_file(case.folder / "cache.h5", spec, a)
        with h5py.File(path, "r+") as f:
            VALID_VARIANTS[variant](f, case, data.draw)
            stored = {name: f[name].dtype for name in FEATURES}
        got = read_everything(path, chunk=chunk)
        assert_follows_rules(got)
        # The reader returns the stored values exactly, converted to float32.
        feats = {key: np.asarray(a[key], spec.dtype).astype(stored[name]).astype(np.float32)
                 for name, key in (("candidates/raw", "raw"),
                                   ("candidates/experts", "expert_features"),
                                   ("queries/text", "text"))}
        for key, want in feats.items():
            assert got[key].dtype == np.float32 and np.array_equal(got[key], want), key
        assert got["feature_dtype"] == np.result_type(*stored.values())
        assert got["experts"] == tuple(a["experts"]) and got["K"] == spec.K and got["D"] == spec.D
        for key in ("candidate_offsets", "sample_image", "sample_query", "iou_offsets"):
            assert got[key].dtype == np.int64 and np.array_equal(got[key], a[key]), key
        assert got["iou"].dtype == np.float32 and np.array_equal(got["iou"], a["iou"])
        assert got["query_labels"].tolist() == a["labels"]
        assert got["has_split"] == spec.split
        split = a["split"] if spec.split else np.full(len(a["sample_image"]), "test")
        assert got["split"].tolist() == list(split)
        assert got["source"].tolist() == a.get("source", [""] * len(a["sample_image"]))
        if spec.ids:
            assert got["image_ids"].tolist() == a["image_ids"]
        else:
            assert got["image_ids"] is None
        status, out, stderr = run_cli(path, "--json")
        assert (status, stderr) == (0, ""), stderr
        result = json.loads(out)
        test = split == "test"
        assert result["n_samples"] == int(test.sum())
        want = ndcg_at_10_of_raw(a, {k: v.astype(np.float64) for k, v in feats.items()},
                                 a["iou"], test)
        # Both sides: float64 sums of <= 10 terms per sample, a mean of <= 20 samples, so
        # rounding differs by < 1e-14 relative; only a different ranking would exceed 1e-12.
        if want is None:
            assert result["metrics"]["ndcg@10"] is None
        else:
            assert result["metrics"]["ndcg@10"] == pytest.approx(want, rel=1e-12, abs=1e-15)
    CASES[f"valid:{variant}"] += 1


# ----------------------------------------------------------------------------- regressions (gaps found by this suite, fixed)


def _one_cache(tmp, **overrides):
    spec = Spec(seed=7, counts=(3, 4), K=2, D=4, n_queries=3, samples_per_image=1,
                dtype="float32", split=False, source=False, ids=False)
    spec = dataclasses.replace(spec, **overrides)
    a = arrays_of(spec)
    return write_file(pathlib.Path(tmp) / "cache.h5", spec, a), a


@pytest.mark.parametrize("value", [1 + 2**-30, -1e-60])
def test_regression_float64_iou_just_outside_unit_interval_is_refused(value):
    with tempfile.TemporaryDirectory() as tmp:
        path, a = _one_cache(tmp)
        iou = a["iou"].astype(np.float64)
        iou[1] = value
        with h5py.File(path, "r+") as f:
            _replace(f, "samples/iou", iou, np.float64)
        assert_refused(path, ("samples/iou",), Hit(row=1), chunk=4)


def test_regression_experts_attribute_not_utf8_is_refused():
    with tempfile.TemporaryDirectory() as tmp:
        path, _ = _one_cache(tmp)
        with h5py.File(path, "r+") as f:
            f.attrs["experts"] = np.array([b"E0", b"\xff"], dtype=STR)
        assert_refused(path, ("experts",), Hit(), chunk=4)


def test_regression_unreferenced_text_row_nonfinite_fails_the_cli():
    with tempfile.TemporaryDirectory() as tmp:
        path, a = _one_cache(tmp, n_queries=4)
        unused = sorted(set(range(4)) - set(a["sample_query"].tolist()))
        assert unused  # 2 samples, 4 queries
        with h5py.File(path, "r+") as f:
            f["queries/text"][unused[0], 0] = np.nan
        assert_refused(path, ("queries/text",), Hit(row=unused[0]), chunk=4)


def test_regression_format_attribute_not_utf8_names_the_attribute_in_cli():
    with tempfile.TemporaryDirectory() as tmp:
        path, _ = _one_cache(tmp)
        with h5py.File(path, "r+") as f:
            f.attrs["format"] = np.bytes_(b"\xffqmsr-cache")
        assert_refused(path, ("format",), Hit(), chunk=4)


@pytest.mark.skipif(_address_space() is None, reason="needs Linux /proc for the memory cap")
def test_huge_string_length_in_experts_attribute_fails_fast():
    """Regression (found by the byte overwrites): a 4-byte overwrite of the length of one
    variable-length string of the ``experts`` attribute made libhdf5 allocate ~2.8 GB and
    take seconds before failing; under the memory cap it is an immediate one-line error."""
    with tempfile.TemporaryDirectory() as tmp:
        path, a = _one_cache(tmp)
        names = [f"expert-name-{e}" for e in range(2)]  # 13 bytes: a length field b"\x0d\0\0\0"
        with h5py.File(path, "r+") as f:
            f.attrs["experts"] = np.array(names, dtype=STR)
        blob = bytearray(path.read_bytes())
        # The attribute's data: per string, its length (u32), heap collection address (u64)
        # and object index (u32); both strings live in the same collection.
        record = re.compile(rb"\x0d\x00\x00\x00(.{8}).{4}\x0d\x00\x00\x00\1", re.S)
        found = [m.start() for m in record.finditer(blob)]
        assert len(found) == 1, found
        blob[found[0]:found[0] + 4] = (0xFFFFFFF0).to_bytes(4, "little")
        path.write_bytes(bytes(blob))
        with case_limits("huge string length"):
            assert_refused(path, ("experts",), Hit(), chunk=4)


# ----------------------------------------------------------------------------- case count


FUZZ_TESTS = {"test_every_broken_rule_is_one_line_error": lambda p: p["kind"],
              "test_valid_cache_reads_exact_values": lambda p: f"valid:{p['variant']}",
              "test_file_cut_at_random_length_is_one_line_error": lambda p: "truncate",
              "test_random_byte_overwrites_give_error_or_valid_data": lambda p: "overwrite"}


def test_zz_case_counts(request, pytestconfig):
    """Every selected fuzz test ran cases; the counts go to the terminal (the last test here)."""
    selected = set()
    for item in request.session.items:
        name = getattr(item, "originalname", item.name)
        if getattr(item, "module", None) is request.module and name in FUZZ_TESTS:
            callspec = getattr(item, "callspec", None)
            selected.add(FUZZ_TESTS[name](callspec.params if callspec else {}))
    if not selected:
        pytest.skip("no fuzz test selected")
    line = (f"fuzz reader: {sum(CASES.values())} cases, {len(CASES)} kinds ("
            + ", ".join(f"{k}: {n}" for k, n in sorted(CASES.items())) + "); byte overwrites: "
            + ", ".join(f"{n} {k}" for k, n in sorted(OVERWRITES.items())))
    print(line)
    capture = pytestconfig.pluginmanager.get_plugin("capturemanager")
    reporter = pytestconfig.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
            reporter.write_line("")
            reporter.write_line(line)
    assert {k for k in selected if CASES[k] == 0} == set(), "fuzz kinds selected but never run"
