"""The command line: JSON contract, independent metrics, errors, atomic outputs."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import stat
import sys

import h5py
import numpy as np
import pytest
from sklearn.metrics import ndcg_score

from qmsr_oracle._util.atomic import OutputError, atomic_output, check_out_dir, check_out_file
from qmsr_oracle.cli import build_parser, main
from tests.cachegen import build_arrays, write_h5_cache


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


def _targets(tmp_path, path, space="single"):
    out = tmp_path / f"t-{space}.h5"
    assert main(["solve", "--cache", str(path), "--space", space, "--split", "all", "--out", str(out), "--quiet"]) == 0
    return out


def test_verify_json_is_exactly_one_object_and_quiet_prints_nothing(capsys, tmp_path, small_cache):
    path, _ = small_cache
    targets = _targets(tmp_path, path)
    capsys.readouterr()
    code, out, err = _run(capsys, "verify", "--cache", str(path), "--targets", str(targets), "--json")
    obj = json.loads(out)  # fails on a verdict line before the object
    assert code == 0 and err == "" and out.count("\n") == 1
    assert obj["ok"] is True and obj["verdict"].startswith("verify: OK") and obj["targets_cache"] == str(path)
    code, out, err = _run(capsys, "verify", "--cache", str(path), "--targets", str(targets), "--quiet")
    assert (code, out, err) == (0, "", "")
    code, out, _ = _run(capsys, "verify", "--cache", str(path), "--targets", str(targets))
    assert code == 0 and out.startswith("verify: OK") and out.count("\n") == 1


def test_verify_against_another_cache_names_the_recorded_cache(capsys, tmp_path, small_cache):
    path, _ = small_cache
    targets = _targets(tmp_path, path)
    other = write_h5_cache(tmp_path / "other.h5", build_arrays(np.random.default_rng(3), n_images=4, K=3, dim=16))
    capsys.readouterr()
    code, out, err = _run(capsys, "verify", "--cache", str(other), "--targets", str(targets))
    assert code == 1 and err == "" and out.startswith("verify: FAILED") and out.count("\n") == 1
    assert f"the targets were computed from `{path}`, not `{other}`" in out
    code, out, _ = _run(capsys, "verify", "--cache", str(other), "--targets", str(targets), "--quiet")
    assert (code, out) == (1, "")


def test_written_files_get_the_umask_permissions(capsys, tmp_path, small_cache):
    path, _ = small_cache
    old = os.umask(0o027)
    try:
        stats = tmp_path / "s.h5"
        assert main(["reduce", "--cache", str(path), "--out", str(stats), "--quiet"]) == 0
        targets = _targets(tmp_path, stats)
        assert main(["report", "baselines", "--cache", str(stats), "--out", str(tmp_path / "rr"), "--quiet"]) == 0
    finally:
        os.umask(old)
    for p in (stats, targets, tmp_path / "rr" / "baselines.md", tmp_path / "rr" / "baselines.json"):
        assert stat.S_IMODE(p.stat().st_mode) == 0o640, p  # 0o666 & ~0o027, not mkstemp's 0o600
    assert not [p for p in tmp_path.rglob(".*")]  # no temporary or probe file left


def test_atomic_output_names_the_users_path_and_leaves_nothing(tmp_path):
    target = tmp_path / "t.h5"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_output(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old" and sorted(tmp_path.iterdir()) == [target]
    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match=re.escape(f"{tmp_path / 'd'} is a folder; give a file name")):
        with atomic_output(tmp_path / "d") as tmp:
            tmp.write_text("x")
    assert sorted(tmp_path.iterdir()) == [tmp_path / "d", target]
    with pytest.raises(OutputError, match=re.escape(f"`--out` {tmp_path / 'x' / 'y'}: folder {tmp_path / 'x'} does not exist")):
        check_out_file(tmp_path / "x" / "y")
    with pytest.raises(OutputError, match=re.escape(f"`--out` {target} is a file, not a folder")):
        check_out_dir(target)
    check_out_dir(tmp_path / "new")  # the last missing component may be created (later, with the results)
    with pytest.raises(OutputError, match=re.escape(f"folder {tmp_path / 'new'} does not exist")):
        check_out_dir(tmp_path / "new" / "deeper")  # one folder rule: never a missing parent (issue 23)
    assert not (tmp_path / "new").exists()  # checking creates nothing


def test_report_folder_is_created_only_with_the_results(capsys, tmp_path, small_cache):
    path, _ = small_cache
    (tmp_path / "a").mkdir()  # one folder rule: the report creates its own folder, not its parents
    code, out, err = _run(capsys, "report", "coverage", "--cache", str(path), "--out", str(tmp_path / "a" / "rr"),
                          "--split", "all", "--quiet")
    assert code == 0 and out.startswith("# Gain coverage")
    assert sorted(p.name for p in (tmp_path / "a" / "rr").iterdir()) == ["coverage.json", "coverage.md", "coverage.png"]


def _options_of(parser):
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            yield "/".join(action.option_strings), action


def test_every_option_of_every_subcommand_has_help_and_its_default():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    seen = 0
    for name, sp in sub.choices.items():
        text = " ".join(sp.format_help().split())
        for flags, action in _options_of(sp):
            seen += 1
            assert action.help, f"{name} {flags} has no description"
            shown = " ".join(sp._get_formatter()._expand_help(action).split())  # the text --help prints
            assert "default" in shown or "(required)" in shown, f"{name} {flags}: {shown}"
            assert shown in text
    assert seen >= 30


def test_synth_help_lists_the_registrys_presets(capsys):
    from qmsr_oracle import synth

    with pytest.raises(SystemExit) as exc:
        main(["synth", "--help"])
    assert exc.value.code == 0
    out = re.sub(r"\n {3,}(?=\S)", " ", capsys.readouterr().out)  # a long row wraps under its text column
    for name, preset in synth.PRESETS.items():
        assert re.search(rf"^  {re.escape(name)}\s+{re.escape(preset.description)}$", out, re.M), name


def test_cache_writer_uses_the_same_atomic_write(tmp_path):
    from qmsr_oracle.cache import CacheWriter

    old = os.umask(0o022)
    try:
        with CacheWriter(tmp_path / "c.h5", experts=["a"], dim=3) as w:
            w.add_images(np.ones((1, 3)), np.ones((1, 1, 3)), [1])
            w.add_queries(np.ones((1, 3)), ["crab"])
            w.add_samples([0], [0], [0.5])
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "c.h5").stat().st_mode) == 0o644
    w = CacheWriter(tmp_path / "d.h5", experts=["a"], dim=3)
    (tmp_path / "d.h5").mkdir()  # a folder appears where the cache goes while it is written
    with pytest.raises(OutputError, match=re.escape(f"{tmp_path / 'd.h5'} is a folder; give a file name")):
        w.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.h5", "d.h5"]  # the temporary file is gone
    if pathlib.Path("/sys").is_dir():  # read-only even for root on Linux
        try:
            CacheWriter("/sys/c.h5", experts=["a"], dim=3).abort()
        except OutputError as exc:
            # the user's path and the OS's reason, never the temporary file
            assert re.fullmatch(r"cannot write /sys/c\.h5 \((Permission denied|Read-only file system)\)", str(exc))
        else:
            pytest.skip("/sys is writable here")


def test_ctrl_c_says_interrupted_on_its_own_line_and_exits_130(capsys, monkeypatch, small_cache):
    import qmsr_oracle.cli.solve as solve

    def interrupted(args):
        print("partial", end="", file=sys.stderr)  # what a bar may leave on the line
        raise KeyboardInterrupt

    monkeypatch.setattr(solve, "cmd_solve", interrupted)
    monkeypatch.setattr("qmsr_oracle._util.progress.interactive", lambda stream=None: True)
    code, out, err = _run(capsys, "solve", "--cache", str(small_cache[0]), "--space", "raw")
    assert code == 130 and out == ""
    assert err.splitlines() == ["partial", "qmsr-oracle: interrupted"]
