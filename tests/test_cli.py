"""The command line: JSON contract, independent metrics, errors, atomic outputs."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest
from sklearn.metrics import ndcg_score

from qmsr_oracle.cli import main


def _run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def _unit(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_solve_raw_json_matches_independent_metrics(capsys, small_cache):
    path, arrays = small_cache
    code, out, _ = _run(capsys, "solve", "--cache", str(path), "--space", "raw", "--split", "all", "--json", "--quiet")
    assert code == 0
    obj = json.loads(out)
    for key in ("space", "solver", "experts", "split", "n_samples", "n_scored", "metrics", "seconds"):
        assert key in obj
    assert set(obj["metrics"]) >= {"ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3"}
    raw, text = _unit(np.float32(arrays["raw"])), _unit(np.float32(arrays["text"]))
    off, ioff = arrays["candidate_offsets"], arrays["iou_offsets"]
    nd, scored = [], 0
    for s, (img, q) in enumerate(zip(arrays["sample_image"], arrays["sample_query"])):
        sc = raw[off[img]:off[img + 1]] @ text[q]
        y = arrays["iou"][ioff[s]:ioff[s + 1]]
        if y.max() > 0:
            scored += 1
            nd.append(ndcg_score([y], [sc], k=10) if y.size > 1 else 1.0)
    assert obj["n_samples"] == len(arrays["sample_image"]) and obj["n_scored"] == scored
    assert obj["metrics"]["ndcg@10"] == pytest.approx(np.mean(nd), abs=1e-12)
    assert obj["space"] == "raw" and obj["experts"] == []


def test_unknown_space_lists_the_registry(capsys, small_cache):
    path, _ = small_cache
    code, out, err = _run(capsys, "solve", "--cache", str(path), "--space", "best", "--quiet")
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "fixed:NAME, raw, single, uniform, unrestricted" in err


def test_broken_cache_exits_2_with_one_line(capsys, tmp_path, small_cache):
    path, _ = small_cache
    bad = tmp_path / "bad.h5"
    bad.write_bytes(path.read_bytes())
    with h5py.File(bad, "r+") as f:
        f["samples/iou"][3] = 1.5
    code, out, err = _run(capsys, "solve", "--cache", str(bad), "--space", "raw", "--quiet")
    assert code == 2 and "Traceback" not in err
    assert err.count("\n") == 1 and "`samples/iou`" in err and "row 3" in err


def test_out_is_atomic_and_never_overwrites_an_input(capsys, tmp_path, small_cache):
    path, _ = small_cache
    before = path.read_bytes()
    code, _, err = _run(capsys, "solve", "--cache", str(path), "--space", "single", "--out", str(path), "--quiet")
    assert code == 2 and "input" in err and path.read_bytes() == before
    out = tmp_path / "targets.h5"
    out.write_text("old")
    code, _, _ = _run(capsys, "solve", "--cache", str(path), "--space", "single", "--out", str(out), "--quiet", "--split", "all")
    assert code == 0
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "qmsr-targets" and f.attrs["space"] == "single"
    assert not list(tmp_path.glob("*.tmp"))


def test_reduce_then_solve_from_statistics_gives_the_same_numbers(capsys, tmp_path, small_cache):
    path, _ = small_cache
    stats = tmp_path / "stats.h5"
    assert _run(capsys, "reduce", "--cache", str(path), "--out", str(stats), "--quiet")[0] == 0
    a = json.loads(_run(capsys, "solve", "--cache", str(path), "--space", "unrestricted", "--json", "--quiet", "--split", "all")[1])
    b = json.loads(_run(capsys, "solve", "--cache", str(stats), "--space", "unrestricted", "--json", "--quiet", "--split", "all")[1])
    assert a["metrics"] == b["metrics"] and a["bound@10"] == b["bound@10"]


def test_jobs_do_not_change_the_numbers(capsys, small_cache):
    path, _ = small_cache
    one = json.loads(_run(capsys, "solve", "--cache", str(path), "--space", "single", "--json", "--quiet", "--split", "all")[1])
    two = json.loads(_run(capsys, "solve", "--cache", str(path), "--space", "single", "--json", "--quiet", "--split", "all", "--jobs", "2")[1])
    assert one["metrics"] == two["metrics"] and one["bound@10"] == two["bound@10"]
