"""The surrogate's defaults, presets and command-line options (issue 20 §1-§2)."""

from __future__ import annotations

import dataclasses
import inspect
import json
import math

import h5py
import numpy as np
import pytest

from benchmarks.surrogate_worlds import wide_world
from qmsr_oracle.cli import main
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.targets import read_targets
from solvers.surrogate import SURROGATE_PRESETS, TUNABLE, SurrogateOptions, solve_surrogate, surrogate_preset

PAPER = {k: v for k, v in SURROGATE_PRESETS["paper"].as_dict().items() if k != "track_loss"}


def _run(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's errors
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


# ---------------------------------------------------------------- defaults and presets


def test_kernel_signature_defaults_are_the_options_defaults():
    sig = inspect.signature(solve_surrogate).parameters
    for f in dataclasses.fields(SurrogateOptions):
        assert sig[f.name].default == f.default, f.name


def test_paper_preset_is_the_plain_method_and_default_differs():
    p = SURROGATE_PRESETS["paper"]
    assert (p.restarts, p.max_iter, p.gamma, p.gamma_final, p.lr, p.vertex_starts) == (0, 150, 500.0, None, 0.2, False)
    assert SURROGATE_PRESETS["default"] == SurrogateOptions()
    assert SurrogateOptions().restarts >= 1  # the run from Raw alone stalls on wide worlds (below)
    assert set(TUNABLE) <= set(SurrogateOptions.__dataclass_fields__)


def test_surrogate_preset_overrides_and_refuses():
    o = surrogate_preset("paper", restarts=3, lr=0.5)
    assert (o.restarts, o.lr, o.max_iter) == (3, 0.5, 150)
    with pytest.raises(ValueError, match="unknown preset `fast`"):
        surrogate_preset("fast")
    with pytest.raises(ValueError, match="`nope` is not an option"):
        surrogate_preset("default", nope=1)
    with pytest.raises(ValueError, match="`restarts` must be"):
        surrogate_preset("default", restarts=-1)


@pytest.fixture(scope="module")
def wide():
    # experts far from Raw (features' cosines sqrt(r_v r_w), r in 0.3-0.7): wide score intervals
    return wide_world(60, seed=2, r=(0.3, 0.7), signal=0.04, spread=0.08)


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_default_reaches_095_of_exact_on_a_wide_world(wide, space):
    sp = parse_space(space, wide.experts)
    ex = solve_space(wide, sp)
    ok = np.isfinite(ex.bound)
    assert ok.sum() == 60 and ex.n_certified == 60  # the reference: the certified optimum
    exact = float(np.mean(ex.bound[ok]))
    default = solve_space(wide, sp, solver="surrogate", rng=0)
    paper = solve_space(wide, sp, solver="surrogate", rng=0, **PAPER)
    # a lower bound of the optimum, never above it
    assert np.all(default.ndcg[ok] <= ex.bound[ok] + 1e-12)
    assert np.mean(default.ndcg[ok]) >= 0.95 * exact
    # the world is one where the paper's plain method (the old default) falls short
    assert np.mean(paper.ndcg[ok]) < 0.95 * exact


def test_paper_regime_default_reaches_095():
    st = wide_world(40, seed=3, r=(0.9, 0.97), signal=0.08, spread=0.04)
    for space in ("single", "unrestricted"):
        sp = parse_space(space, st.experts)
        ex = solve_space(st, sp)
        ok = np.isfinite(ex.bound)
        su = solve_space(st, sp, solver="surrogate", rng=0)
        assert np.mean(su.ndcg[ok]) >= 0.95 * np.mean(ex.bound[ok])


# ---------------------------------------------------------------- command line


@pytest.fixture
def stats_file(small_cache, tmp_path):
    path, _ = small_cache
    out = tmp_path / "cache.stats.h5"
    from qmsr_oracle.stats import write_stats

    write_stats(reduce_cache(path), out)
    return path, out


def test_solve_records_the_options_in_the_targets_and_json(capsys, stats_file, tmp_path):
    cache, _ = stats_file
    out = tmp_path / "t.h5"
    code, js, err = _run(capsys, "solve", "--cache", str(cache), "--space", "single", "--solver", "surrogate",
                         "--split", "all", "--restarts", "1", "--max-iter", "7", "--gamma", "300", "--gamma-final",
                         "900", "--lr", "0.3", "--vertex-starts", "--out", str(out), "--json", "--quiet")
    assert code == 0, err
    rec = json.loads(js)["surrogate_options"]
    want = dict(SurrogateOptions(restarts=1, max_iter=7, gamma=300.0, gamma_final=900.0, lr=0.3,
                                 vertex_starts=True, track_loss=False).as_dict(), surrogate="custom")
    assert rec == want
    with h5py.File(out) as f:
        for name, value in want.items():
            assert f.attrs[name] == value, name
    # the numbers are the library's with those options
    t = read_targets(out)
    from qmsr_oracle.stats import load_stats

    st = load_stats(cache)
    run = solve_space(st, parse_space("single", st.experts), solver="surrogate", split="all", rng=0, restarts=1,
                      max_iter=7, gamma=300.0, gamma_final=900.0, lr=0.3, vertex_starts=True)
    assert np.array_equal(t.weights, run.weights)


def test_solve_default_and_paper_presets(capsys, stats_file, tmp_path):
    cache, _ = stats_file
    outs = {}
    for preset in ("default", "paper"):
        out = tmp_path / f"{preset}.h5"
        argv = ["solve", "--cache", str(cache), "--space", "unrestricted", "--solver", "surrogate", "--split", "all",
                "--out", str(out), "--quiet", "--json"] + (["--surrogate", "paper"] if preset == "paper" else [])
        code, js, err = _run(capsys, *argv)
        assert code == 0, err
        rec = json.loads(js)["surrogate_options"]
        assert rec["surrogate"] == preset
        with h5py.File(out) as f:
            assert f.attrs["surrogate"] == preset
            assert f.attrs["restarts"] == SURROGATE_PRESETS[preset].restarts
            assert f.attrs["max_iter"] == SURROGATE_PRESETS[preset].max_iter
            assert math.isnan(f.attrs["gamma_final"])  # None: constant gamma
        assert rec["gamma_final"] is None
        outs[preset] = read_targets(out)
    from qmsr_oracle.stats import load_stats

    st = load_stats(cache)
    paper = solve_space(st, parse_space("unrestricted", st.experts), solver="surrogate", split="all", rng=0, **PAPER)
    assert np.array_equal(outs["paper"].weights, paper.weights)
    default = solve_space(st, parse_space("unrestricted", st.experts), solver="surrogate", split="all", rng=0)
    assert np.array_equal(outs["default"].weights, default.weights)


def test_exact_targets_record_no_surrogate_options(capsys, stats_file, tmp_path):
    cache, _ = stats_file
    out = tmp_path / "e.h5"
    code, js, err = _run(capsys, "solve", "--cache", str(cache), "--space", "single", "--split", "all", "--out",
                         str(out), "--json", "--quiet")
    assert code == 0, err
    assert "surrogate_options" not in json.loads(js)
    with h5py.File(out) as f:
        assert not {"surrogate", "restarts", "gamma", "lr"} & set(f.attrs)


@pytest.mark.parametrize("argv, message", [
    (["--restarts", "-1"], "the number of restarts must be an integer >= 0; found -1"),
    (["--restarts", "two"], "the number of restarts must be an integer >= 0; found `two`"),
    (["--max-iter", "1.5"], "the number of steps must be an integer >= 0; found `1.5`"),
    (["--gamma", "0"], "gamma must be a finite number > 0; found `0`"),
    (["--gamma-final", "inf"], "the final gamma must be a finite number > 0; found `inf`"),
    (["--lr", "-0.1"], "the step size must be a finite number > 0; found `-0.1`"),
    (["--lr", "nan"], "the step size must be a finite number > 0; found `nan`"),
    (["--surrogate", "fast"], "invalid choice: 'fast'"),
])
def test_bad_values_one_line_exit_2(capsys, small_cache, argv, message):
    cache, _ = small_cache
    for cmd in (["solve", "--space", "single", "--solver", "surrogate"], ["report", "all"],
                ["analyze", "removal", "--solver", "surrogate"]):
        code, out, err = _run(capsys, *cmd, "--cache", str(cache), *argv, "--quiet")
        assert code == 2 and out == ""
        assert err.count("\n") == 1 and message in err, (cmd, err)


@pytest.mark.parametrize("cmd", [
    ["solve", "--space", "single"],                                  # the exact solver
    ["solve", "--space", "raw", "--solver", "surrogate"],            # a fixed space: nothing to optimise
    ["report", "baselines"],
    ["report", "coverage"],                                          # exact only by default
    ["analyze", "removal"],
    ["analyze", "shapley"],
])
def test_surrogate_options_where_no_surrogate_runs_are_refused(capsys, small_cache, cmd):
    cache, _ = small_cache
    for extra in (["--restarts", "1"], ["--vertex-starts"], ["--surrogate", "paper"]):
        code, out, err = _run(capsys, *cmd, "--cache", str(cache), *extra, "--quiet")
        assert code == 2 and out == "", (cmd, extra)
        assert err.count("\n") == 1 and "applies to the surrogate only" in err


def test_analyze_passes_and_prints_the_options(capsys, stats_file):
    cache, _ = stats_file
    code, js, err = _run(capsys, "analyze", "complementarity", "--cache", str(cache), "--solver", "surrogate",
                         "--split", "all", "--surrogate", "paper", "--max-iter", "9", "--json", "--quiet")
    assert code == 0, err
    rec = json.loads(js)["surrogate_options"]
    assert rec["surrogate"] == "custom" and rec["max_iter"] == 9 and rec["restarts"] == 0
    code, js, err = _run(capsys, "analyze", "removal", "--cache", str(cache), "--solver", "surrogate", "--split",
                         "all", "--experts", "E0,E1", "--restarts", "0", "--max-iter", "5", "--json",
                         "--quiet")
    assert code == 0, err
    data = json.loads(js)
    assert data["surrogate_options"]["max_iter"] == 5 and data["surrogate_options"]["restarts"] == 0
    # v(all) of the curve is the surrogate's with those options
    from qmsr_oracle.stats import load_stats

    st = load_stats(cache)
    run = solve_space(st, parse_space("unrestricted", st.experts, experts=["E0", "E1"]), solver="surrogate",
                      split="all", rng=0, **{**SurrogateOptions().as_dict(), "restarts": 0, "max_iter": 5,
                                             "track_loss": False})
    assert data["full"] == run.summary.metrics["ndcg@10"]


def test_report_coverage_records_and_report_all_checks_the_options(capsys, stats_file, tmp_path):
    cache, _ = stats_file
    cov = tmp_path / "cov"
    code, _, err = _run(capsys, "report", "coverage", "--cache", str(cache), "--solvers", "exact,surrogate",
                        "--restarts", "0", "--max-iter", "6", "--out", str(cov), "--quiet")
    assert code == 0, err
    rec = json.loads((cov / "coverage.json").read_text())["surrogate_options"]
    assert (rec["restarts"], rec["max_iter"], rec["surrogate"]) == (0, 6, "custom")
    # an earlier coverage made with other surrogate options is not this report's Table 4
    code, out, err = _run(capsys, "report", "all", "--cache", str(cache), "--coverage", str(cov / "coverage.json"),
                          "--out", str(tmp_path / "all"), "--quiet")
    assert code == 2 and err.count("\n") == 1
    assert "surrogate options differ: surrogate 'custom' (this report: 'default'), max_iter 6" in err
    assert not (tmp_path / "all" / "report.html").exists()
