"""Read only what is asked: statistics of a split, and the statistics file beside its cache.

* A split's reduction reads only the candidates (and texts) of the images its
  samples use, and gives bitwise the numbers of the full reduction: the
  statistics, and every solve on them (weights, scores, NDCG, bound).
* ``X.stats.h5`` beside ``X.h5`` is used when it was made from that very
  cache (size, modification time, fingerprint); a stale one is rebuilt with a
  one-line notice; a stale statistics file passed as ``--cache`` is refused.
* A split-only statistics file refuses another split in one line.
"""

from __future__ import annotations

import json
import os
import re
import shutil

import h5py
import numpy as np
import pytest

import qmsr_oracle.stats as stats_mod
import qmsr_oracle.stats._load as stats_load
from qmsr_oracle.stats import (
    cache_identity, features_digest, load_stats, read_stats, reduce_cache, sibling_stats, stale_reason, write_stats,
)
from qmsr_oracle.cache.reader import CacheReader
from qmsr_oracle.cli import main
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import read_targets, targets_of_run
from tests.cachegen import build_arrays, write_h5_cache

SPLITS = ("test", "train", "val")


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _hostile_arrays(seed=7):
    """Images shared by samples of different splits, an image without candidates, duplicated candidates."""
    rng = np.random.default_rng(seed)
    counts = np.array([5, 9, 3, 12, 4, 7, 6, 3, 8])
    arrays = build_arrays(rng, n_images=counts.size, counts=counts, n_queries=4, samples_per_image=3)
    # image 1: no candidates, one (unscored) sample of it in the test split
    arrays["candidate_offsets"] = off = np.insert(arrays["candidate_offsets"], 1, arrays["candidate_offsets"][1])
    image = np.asarray(arrays["sample_image"])
    arrays["sample_image"] = np.append(image + (image >= 1), 1)
    arrays["sample_query"] = np.append(arrays["sample_query"], 0)
    arrays["iou_offsets"] = np.append(arrays["iou_offsets"], arrays["iou_offsets"][-1])
    # image 4: two candidates bitwise-identical to two of image 2 (ties across images and splits)
    arrays["raw"][off[4]:off[4] + 2] = arrays["raw"][off[2]:off[2] + 2]
    arrays["expert_features"][off[4]:off[4] + 2] = arrays["expert_features"][off[2]:off[2] + 2]
    n = len(arrays["sample_image"])
    # splits by sample, not by image: most images serve several splits; each split misses some
    split = np.array(SPLITS)[np.arange(n) % 3]
    for img, only in ((0, "test"), (3, "val"), (9, "train")):
        split[np.asarray(arrays["sample_image"]) == img] = only
    split[-1] = "test"
    arrays["split"] = split
    return arrays


@pytest.fixture
def cache(tmp_path):
    arrays = _hostile_arrays()
    return write_h5_cache(tmp_path / "c.h5", arrays), arrays


def _split_images(arrays, split):
    return np.unique(np.asarray(arrays["sample_image"])[np.asarray(arrays["split"]) == split])


def _candidate_rows(arrays, images):
    off = arrays["candidate_offsets"]
    return np.concatenate([np.arange(off[i], off[i + 1]) for i in images]).astype(np.int64)


@pytest.mark.parametrize("split", SPLITS)
def test_split_statistics_are_bitwise_the_full_statistics_rows(cache, split):
    path, arrays = cache
    full, part = reduce_cache(path), reduce_cache(path, split=split)
    samples = np.flatnonzero(np.asarray(arrays["split"]) == split)
    assert part.scope == split and part.n_samples == samples.size
    assert np.array_equal(part.sample_index, samples)
    assert np.array_equal(part.image_index, _split_images(arrays, split))
    assert np.array_equal(part.candidate_index, _candidate_rows(arrays, part.image_index))
    pair_rows, _ = full.pairs_of(samples)
    assert np.array_equal(part.gram, full.gram[part.candidate_index])  # bitwise, not approximately
    assert np.array_equal(part.a, full.a[pair_rows])
    assert np.array_equal(part.iou, full.iou[pair_rows])
    assert np.array_equal(part.sample_query, full.sample_query[samples])
    # the renumbered index addresses the same rows: each sample's pairs sit on its own image's candidates
    assert np.array_equal(part.candidate_index[part.pair_candidate], full.pair_candidate[pair_rows])
    # a split of a file of every sample reads the same rows
    restricted = full.restrict(split)
    for name in ("gram", "a", "candidate_offsets", "sample_image", "iou_offsets", "sample_index", "candidate_index"):
        assert np.array_equal(getattr(restricted, name), getattr(part, name)), name


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_split_only_solve_is_bitwise_the_full_cache_solve(cache, space, tmp_path):
    path, arrays = cache
    full = reduce_cache(path)
    for split in SPLITS:
        ref = solve_space(full, parse_space(space, full.experts), split=split)
        part = reduce_cache(path, split=split)
        run = solve_space(part, parse_space(space, part.experts), split=split)
        assert np.array_equal(run.sample_index, ref.samples)  # the cache's rows
        for name in ("weights", "scores", "ndcg", "bound", "margin", "certified", "pair_offsets"):
            assert np.array_equal(getattr(run, name), getattr(ref, name), equal_nan=True), (split, name)
        assert run.summary.metrics == ref.summary.metrics
        assert run.status == ref.status and run.n_certified == ref.n_certified
    # through the command line: the targets file of a split-only read equals the full-cache solve's
    ref = solve_space(full, parse_space(space, full.experts), split="test")
    out = tmp_path / "t.h5"
    assert main(["solve", "--cache", str(path), "--space", space, "--split", "test", "--out", str(out), "--quiet"]) == 0
    got, want = read_targets(out), targets_of_run(ref, cache_path=path)
    assert np.array_equal(got.index, np.flatnonzero(np.asarray(arrays["split"]) == "test"))
    for name in ("index", "offsets", "weights", "score", "ndcg", "bound", "certified", "rho", "q"):
        assert np.array_equal(getattr(got, name), getattr(want, name), equal_nan=True), name
    assert not sibling_stats(path).exists()  # a solve writes no statistics file of its own


class _Counting:
    """Wraps the cache reader's feature reads, recording the rows read."""

    def __init__(self, monkeypatch):
        self.candidates, self.texts = [], []
        read_candidates, read_text = CacheReader.read_candidates, CacheReader.read_text
        counter = self

        def candidates(self, start, stop, **kw):
            counter.candidates.append(np.arange(start, stop))
            return read_candidates(self, start, stop, **kw)

        def text(self, rows):
            counter.texts.append(np.asarray(rows))
            return read_text(self, rows)

        monkeypatch.setattr(CacheReader, "read_candidates", candidates)
        monkeypatch.setattr(CacheReader, "read_text", text)

    def rows(self, which):
        parts = getattr(self, which)
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)


@pytest.mark.parametrize("split", SPLITS)
def test_split_solve_reads_only_the_split_images(cache, split, monkeypatch, capsys):
    path, arrays = cache
    count = _Counting(monkeypatch)
    code, out, err = _run(capsys, "solve", "--cache", path, "--space", "single", "--split", split, "--json", "--quiet")
    assert code == 0, err
    want = _candidate_rows(arrays, _split_images(arrays, split))
    got = count.rows("candidates")
    assert np.array_equal(np.sort(got), want)  # every row of the split's images, each once, and nothing else
    assert got.size < len(arrays["raw"])
    samples = np.asarray(arrays["split"]) == split
    assert np.array_equal(np.unique(count.rows("texts")), np.unique(np.asarray(arrays["sample_query"])[samples]))
    assert json.loads(out)["n_samples"] == int(samples.sum())


def test_a_split_validates_the_features_it_reads_and_only_those(cache, capsys):
    path, arrays = cache
    off = arrays["candidate_offsets"]
    with h5py.File(path, "r+") as f:  # image 3 serves the val split only
        f["candidates/raw"][off[3] + 1, 0] = np.nan
    assert _run(capsys, "solve", "--cache", path, "--space", "raw", "--split", "test", "--quiet")[0] == 0
    for argv in (["solve", "--space", "raw", "--split", "val"], ["solve", "--space", "raw", "--split", "all"],
                 ["reduce", "--out", path.with_name("s.h5")]):
        code, _, err = _run(capsys, *argv, "--cache", path, "--quiet")
        assert code == 2 and err.count("\n") == 1
        assert f"`candidates/raw` row {off[3] + 1}: " in err


def test_full_reduction_reads_every_candidate_once(cache, monkeypatch):
    path, arrays = cache
    count = _Counting(monkeypatch)
    reduce_cache(path)
    assert np.array_equal(np.sort(count.rows("candidates")), np.arange(len(arrays["raw"])))


def test_report_reads_only_the_split_and_matches_a_full_statistics_file(cache, tmp_path, monkeypatch, capsys):
    path, arrays = cache
    full = tmp_path / "full.stats.h5"
    assert main(["reduce", "--cache", str(path), "--out", str(full), "--quiet"]) == 0
    capsys.readouterr()
    assert _run(capsys, "report", "baselines", "--cache", full, "--split", "val", "--out", tmp_path / "a")[0] == 0
    count = _Counting(monkeypatch)
    assert _run(capsys, "report", "baselines", "--cache", path, "--split", "val", "--out", tmp_path / "b")[0] == 0
    assert np.array_equal(np.sort(count.rows("candidates")), _candidate_rows(arrays, _split_images(arrays, "val")))
    a = json.loads((tmp_path / "a" / "baselines.json").read_text())
    b = json.loads((tmp_path / "b" / "baselines.json").read_text())
    assert [r["metrics"] for r in a["rows"]] == [r["metrics"] for r in b["rows"]]


def _untimed(obj):
    """An analysis's JSON without its timings and input path (what may differ between two equal runs)."""
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if "seconds" not in k and k not in ("cache", "timings")}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def test_analyze_reads_only_the_split_and_matches_a_full_statistics_file(cache, tmp_path, monkeypatch, capsys):
    path, arrays = cache
    full = tmp_path / "full.stats.h5"
    write_stats(reduce_cache(path), full)
    want_rows = _candidate_rows(arrays, _split_images(arrays, "val"))
    for argv in (["removal", "--experts", "E0,E1"], ["complementarity", "--solver", "exact"]):
        code, ref, err = _run(capsys, "analyze", *argv, "--cache", full, "--split", "val", "--json", "--quiet")
        assert code == 0, err
        count = _Counting(monkeypatch)
        code, got, err = _run(capsys, "analyze", *argv, "--cache", path, "--split", "val", "--json", "--quiet")
        assert code == 0, err
        assert np.array_equal(np.sort(count.rows("candidates")), want_rows)
        assert _untimed(json.loads(got)) == _untimed(json.loads(ref))
        monkeypatch.undo()


def test_complementarity_of_a_targets_file_reads_its_split(cache, tmp_path, monkeypatch, capsys):
    path, arrays = cache
    t = tmp_path / "t.h5"
    assert main(["solve", "--cache", str(path), "--space", "unrestricted", "--split", "train", "--out", str(t),
                 "--quiet"]) == 0
    full = tmp_path / "full.stats.h5"
    write_stats(reduce_cache(path), full)
    capsys.readouterr()
    argv = ["analyze", "complementarity", "--targets", t, "--json", "--quiet"]
    code, ref, err = _run(capsys, *argv, "--cache", full)
    assert code == 0, err
    count = _Counting(monkeypatch)
    code, got, err = _run(capsys, *argv, "--cache", path)  # the targets' split (train), whatever --split says
    assert code == 0, err
    assert np.array_equal(np.sort(count.rows("candidates")), _candidate_rows(arrays, _split_images(arrays, "train")))
    ref, got = json.loads(ref), json.loads(got)
    assert got["events"] == ref["events"] > 0 and got["per_expert"] == ref["per_expert"]
    # statistics of another split cannot hold the targets' samples: one line naming the dataset and row
    other = tmp_path / "val.stats.h5"
    write_stats(reduce_cache(path, split="val"), other)
    from qmsr_oracle.analyses.complementarity import complementarity
    first = int(read_targets(t).index[0])
    with pytest.raises(ValueError, match=re.escape(f"`--targets`: dataset `samples/index` row 0: sample {first} is "
                                                   "not in the statistics of split 'val'")):
        complementarity(read_stats(other), read_targets(t))


# -- the statistics file beside its cache


def test_matching_sibling_is_read_instead_of_reducing(cache, monkeypatch, capsys):
    path, _ = cache
    assert main(["reduce", "--cache", str(path), "--out", str(sibling_stats(path)), "--quiet"]) == 0
    capsys.readouterr()
    ref = json.loads(_run(capsys, "solve", "--cache", path, "--space", "unrestricted", "--json", "--quiet")[1])

    def no_reduce(*a, **k):
        raise AssertionError("reduced although a matching statistics file lies beside the cache")

    monkeypatch.setattr(stats_load, "reduce_cache", no_reduce)
    count = _Counting(monkeypatch)
    code, out, err = _run(capsys, "solve", "--cache", path, "--space", "unrestricted", "--json", "--quiet")
    assert code == 0 and err == "" and count.rows("candidates").size == 0
    got = json.loads(out)
    assert got["metrics"] == ref["metrics"] and got["bound@10"] == ref["bound@10"]
    assert load_stats(path, split="test").cache_path == path.resolve()


def _rewrite_iou(path, arrays, sample, value):
    """The same cache with one IoU changed: same size; the modification time is then set back."""
    st = os.stat(path)
    changed = dict(arrays, iou=arrays["iou"].copy())
    changed["iou"][arrays["iou_offsets"][sample]] = value
    write_h5_cache(path, changed)
    assert os.stat(path).st_size == st.st_size
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    return changed


def test_stale_sibling_beside_a_modified_cache_is_rebuilt(cache, capsys):
    path, arrays = cache
    sib = sibling_stats(path)
    assert main(["reduce", "--cache", str(path), "--out", str(sib), "--quiet"]) == 0
    capsys.readouterr()
    test0 = int(np.flatnonzero(np.asarray(arrays["split"]) == "test")[0])
    old = float(arrays["iou"][arrays["iou_offsets"][test0]])
    changed = _rewrite_iou(path, arrays, test0, 0.5 if old != 0.5 else 0.25)
    assert stale_reason(sib, path) == f"{path} changed since it was reduced (content)"  # size and time are the same
    code, out, err = _run(capsys, "solve", "--cache", path, "--space", "single", "--json", "--quiet")
    assert code == 0
    assert err == f"qmsr-oracle: {sib} is stale: {path} changed since it was reduced (content); rebuilding it\n"
    want = solve_space(reduce_cache(path), parse_space("single", read_stats(sib).experts), split="test")
    assert json.loads(out)["metrics"] == dict(want.summary.metrics)  # the modified cache's numbers
    rebuilt = read_stats(sib)
    assert rebuilt.scope == "all" and rebuilt.cache_identity == dict(cache_identity(path), features=features_digest(path))
    assert np.array_equal(rebuilt.iou, changed["iou"])
    # rebuilt once: the next run reads it silently
    code, _, err = _run(capsys, "solve", "--cache", path, "--space", "single", "--json", "--quiet")
    assert code == 0 and err == ""


def test_touched_cache_and_statistics_without_identity_are_stale(cache, capsys):
    path, _ = cache
    sib = sibling_stats(path)
    write_stats(reduce_cache(path), sib)
    assert stale_reason(sib, path) is None
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert stale_reason(sib, path) == f"{path} changed since it was reduced (modification time)"
    with h5py.File(sib, "a") as f:  # as written before statistics recorded their cache
        for name in ("cache_size", "cache_mtime_ns", "cache_fingerprint", "split"):
            del f.attrs[name]
    assert stale_reason(sib, path) == f"it records no identity of its cache {path} (an older version wrote it)"
    code, _, err = _run(capsys, "solve", "--cache", path, "--space", "raw", "--quiet")
    assert code == 0 and err.count("\n") == 1 and "is stale: it records no identity" in err
    assert stale_reason(sib, path) is None


def test_unreadable_sibling_is_rebuilt(cache, capsys):
    path, _ = cache
    sib = sibling_stats(path)
    sib.write_bytes(b"not an HDF5 file")
    code, out, err = _run(capsys, "solve", "--cache", path, "--space", "raw", "--split", "val", "--json", "--quiet")
    assert code == 0
    assert err == f"qmsr-oracle: {sib} is stale: it is not a readable statistics file; rebuilding it\n"
    assert stale_reason(sib, path) is None and read_stats(sib).scope == "all"


def test_stale_statistics_file_given_as_cache_is_refused(cache, tmp_path, capsys):
    path, arrays = cache
    out = tmp_path / "elsewhere.stats.h5"
    assert main(["reduce", "--cache", str(path), "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    _rewrite_iou(path, arrays, 0, 0.75)
    code, stdout, err = _run(capsys, "solve", "--cache", out, "--space", "single", "--quiet")
    assert code == 2 and stdout == ""
    assert err == (f"qmsr-oracle: error: `--cache` {out} is stale: {path} changed since it was reduced (content); "
                   f"pass the cache itself, or rerun `qmsr-oracle reduce --cache {path} --out {out}`\n")


def test_identity_follows_content_not_place(cache, tmp_path):
    path, arrays = cache
    copy = tmp_path / "copy.h5"
    shutil.copy2(path, copy)  # content and modification time kept
    a, b = cache_identity(path), cache_identity(copy)
    assert a == b and len(a["fingerprint"]) == 64
    write_h5_cache(copy, dict(arrays, split=np.roll(arrays["split"], 1)))  # a split moved: same size
    assert cache_identity(copy)["fingerprint"] != a["fingerprint"]
    # statistics of a copy moved with it (cp -p) stay valid beside it
    write_stats(reduce_cache(path), sibling_stats(path))
    shutil.copy2(sibling_stats(path), sibling_stats(tmp_path / "moved.h5"))
    shutil.copy2(path, tmp_path / "moved.h5")
    assert stale_reason(sibling_stats(tmp_path / "moved.h5"), tmp_path / "moved.h5") is None


# -- split-only statistics files


def test_reduce_split_writes_a_split_only_file(cache, tmp_path, capsys):
    path, arrays = cache
    out = tmp_path / "test.stats.h5"
    code, _, err = _run(capsys, "reduce", "--cache", path, "--split", "test", "--out", out, "--quiet")
    n = int(np.sum(np.asarray(arrays["split"]) == "test"))
    assert code == 0 and f"statistics of {n} samples (split 'test' only) written to {out}" in err
    with h5py.File(out, "r") as f:
        assert f.attrs["split"] == "test"
        assert np.array_equal(f["samples/cache_index"][()], np.flatnonzero(np.asarray(arrays["split"]) == "test"))
        assert int(f.attrs["cache_size"]) == os.stat(path).st_size
    write_stats(reduce_cache(path), tmp_path / "full.stats.h5")
    with h5py.File(tmp_path / "full.stats.h5", "r") as f:
        assert f.attrs["split"] == "all" and "samples/cache_index" not in f


def test_split_only_file_refuses_another_split_in_one_line(cache, tmp_path, capsys):
    path, arrays = cache
    out = tmp_path / "test.stats.h5"
    assert main(["reduce", "--cache", str(path), "--split", "test", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    want = (f"qmsr-oracle: error: `--split`: statistics file {out} holds split 'test' only (reduced with "
            "`--split test`) and cannot answer split '{split}'; pass the feature cache, or statistics of every sample\n")
    for split in ("train", "val", "all"):
        code, stdout, err = _run(capsys, "solve", "--cache", out, "--space", "single", "--split", split, "--quiet")
        assert (code, stdout, err) == (2, "", want.format(split=split))
    code, _, err = _run(capsys, "report", "baselines", "--cache", out, "--split", "train", "--out", tmp_path / "r")
    assert (code, err) == (2, want.format(split="train")) and not (tmp_path / "r").exists()
    # the split it holds: the full solve's numbers, and the targets record the cache's rows
    t = tmp_path / "t.h5"
    assert main(["solve", "--cache", str(out), "--space", "single", "--out", str(t), "--quiet"]) == 0
    ref = solve_space(reduce_cache(path), parse_space("single", read_stats(out).experts), split="test")
    got = read_targets(t)
    assert np.array_equal(got.index, ref.samples) and np.array_equal(got.weights, ref.weights)
    # in the library: the same refusal from Stats.select
    with pytest.raises(ValueError, match=re.escape("holds split 'test' only")):
        read_stats(out).select("train")


def test_split_only_sibling_does_not_block_another_split(cache, capsys):
    path, arrays = cache
    assert main(["reduce", "--cache", str(path), "--split", "test", "--out", str(sibling_stats(path)), "--quiet"]) == 0
    capsys.readouterr()
    code, out, err = _run(capsys, "solve", "--cache", path, "--space", "raw", "--split", "train", "--json", "--quiet")
    assert code == 0 and err == ""
    assert json.loads(out)["n_samples"] == int(np.sum(np.asarray(arrays["split"]) == "train"))
    assert load_stats(path, split="test").scope == "test"


def test_empty_split_is_refused_in_one_line(tmp_path, capsys):
    arrays = build_arrays(np.random.default_rng(3), n_images=3)
    arrays["split"] = np.array(["test", "train"])[np.arange(len(arrays["sample_image"])) % 2]
    path = write_h5_cache(tmp_path / "noval.h5", arrays)
    code, _, err = _run(capsys, "reduce", "--cache", path, "--split", "val", "--out", tmp_path / "v.h5", "--quiet")
    assert (code, err) == (2, f"qmsr-oracle: error: `--split`: split 'val' has no samples in {path}\n")
    assert not (tmp_path / "v.h5").exists()


def test_sibling_from_an_earlier_reduction_is_rebuilt_to_fresh_bits(cache, capsys):
    """A sibling written before the exact-dot reduction (no `reduction` attribute, or another one) is
    rebuilt once, and the rebuilt file holds a fresh reduction's bits; given explicitly it is read."""
    path, _ = cache
    sib = sibling_stats(path)
    fresh = reduce_cache(path)
    write_stats(fresh, sib)
    assert stale_reason(sib, path) is None
    with h5py.File(sib, "a") as f:  # as an earlier version wrote it, with its last-bit different cosines
        del f.attrs["reduction"]
        f["stats/a"][0, 0] = np.nextafter(f["stats/a"][0, 0], 2.0)
    reason = stale_reason(sib, path)
    assert reason is not None and "earlier reduction" in reason and stats_mod.REDUCTION in reason
    code, _, err = _run(capsys, "solve", "--cache", sib, "--space", "raw", "--quiet")
    assert code == 0 and err == ""  # a statistics file named by the user is its input as it is
    code, _, err = _run(capsys, "solve", "--cache", path, "--space", "raw", "--quiet")
    assert code == 0 and err.count("\n") == 1 and "is stale: it was made by an earlier reduction" in err
    assert stale_reason(sib, path) is None
    again = read_stats(sib)
    assert np.array_equal(again.a, fresh.a) and np.array_equal(again.gram, fresh.gram)


def _reextract_features(path, arrays, rows):
    """The same cache with the raw features of candidate ``rows`` changed (a re-extraction), copied over it
    as ``cp -p`` would: same size, same index, the modification time set back."""
    st = os.stat(path)
    changed = dict(arrays, raw=np.array(arrays["raw"], copy=True))
    changed["raw"][rows] = changed["raw"][rows][::-1] * 1.5 + 0.25  # other values, the same dtype and shape
    write_h5_cache(path, changed)
    assert os.stat(path).st_size == st.st_size
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    return changed


def test_sibling_reduced_from_other_feature_values_is_rebuilt(cache, tmp_path, capsys):
    """Issue 20 §5: a cache whose features changed while size, time and index stayed (``cp -p`` of a
    re-extracted cache) does not reuse its sibling statistics; a statistics file given directly is refused."""
    path, arrays = cache
    sib = sibling_stats(path)
    assert main(["reduce", "--cache", str(path), "--out", str(sib), "--quiet"]) == 0
    other = tmp_path / "elsewhere.stats.h5"
    assert main(["reduce", "--cache", str(path), "--out", str(other), "--quiet"]) == 0
    capsys.readouterr()
    with h5py.File(sib, "r") as f:
        assert f.attrs["cache_features_digest"] == features_digest(path) != ""
    before = json.loads(_run(capsys, "solve", "--cache", path, "--space", "single", "--json", "--quiet")[1])
    n = len(arrays["raw"])
    _reextract_features(path, arrays, np.arange(n))
    assert cache_identity(path)["fingerprint"] == read_stats(sib).cache_identity["fingerprint"]  # the index is the same
    reason = f"the features of {path} changed since it was reduced (its features digest differs)"
    assert stale_reason(sib, path) == reason
    code, out, err = _run(capsys, "solve", "--cache", path, "--space", "single", "--json", "--quiet")
    assert code == 0 and err == f"qmsr-oracle: {sib} is stale: {reason}; rebuilding it\n"
    want = solve_space(reduce_cache(path), parse_space("single", read_stats(sib).experts), split="test")
    assert json.loads(out)["metrics"] == dict(want.summary.metrics) != before["metrics"]
    assert stale_reason(sib, path) is None
    code, stdout, err = _run(capsys, "solve", "--cache", other, "--space", "single", "--quiet")
    assert code == 2 and stdout == "" and err.startswith(f"qmsr-oracle: error: `--cache` {other} is stale: {reason}")


def test_features_digest_reads_sampled_rows_and_layout(cache, tmp_path):
    """The digest changes with a sampled row (the first, the last) and with the storage layout (chunks), not with
    the file's place; an older sibling without it is rebuilt, an older statistics file given directly is read."""
    path, arrays = cache
    d0 = features_digest(path)
    copy = tmp_path / "copy.h5"
    shutil.copy2(path, copy)
    assert features_digest(copy) == d0
    n = len(arrays["raw"])
    for row in (0, n - 1):
        _reextract_features(copy, arrays, np.array([row]))
        assert features_digest(copy) != d0
        shutil.copy2(path, copy)
    with h5py.File(path, "r") as src, h5py.File(copy, "a") as dst:  # the same values, stored in other chunks
        del dst["candidates/raw"]
        dst.create_dataset("candidates/raw", data=src["candidates/raw"][()], chunks=(2, src["candidates/raw"].shape[1]))
    assert features_digest(copy) != d0
    sib = sibling_stats(path)
    write_stats(reduce_cache(path), sib)
    with h5py.File(sib, "a") as f:
        del f.attrs["cache_features_digest"]  # as written before the digest
    assert stale_reason(sib, path) == f"it records no digest of the features of {path} (an older version wrote it)"
    assert read_stats(sib).cache_identity.get("features") is None
    assert load_stats(sib).n_samples == len(arrays["sample_image"])  # given directly: not refused
