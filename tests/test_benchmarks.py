"""The benchmarks' answer checks pass on right answers and fail on tampered ones (so they cannot rot)."""

from __future__ import annotations

import dataclasses
import re

import h5py
import numpy as np
import pytest

from benchmarks import _checks
from benchmarks._checks import (AnswerMismatch, check_exact_answer, check_realised_vs_bound, check_subsample,
                                check_surrogate_below_bound, check_verify)
from benchmarks._common import plain_paper_baseline, surrogate_defaults
from benchmarks.generation import check_generated
from qmsr_oracle import load_stats, parse_space, solve_space
from qmsr_oracle.targets import targets_of_run, write_targets
from solvers.topk.references import BRUTE_FORCE_MAX_N
from tests.cachegen import build_arrays, write_h5_cache

# 5 and 7 candidates: brute force; 11 and 12: the MILP (BRUTE_FORCE_MAX_N = 8)
COUNTS = [5, 7, 11, 12]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(cache path, stats, {space: (exact run, targets path)}) of a tiny float32 cache, all samples `test`."""
    tmp = tmp_path_factory.mktemp("bench")
    arrays = build_arrays(np.random.default_rng(20261215), counts=COUNTS, K=3, dim=16, split=False)
    path = write_h5_cache(tmp / "cache.h5", arrays)
    stats = load_stats(path)
    runs = {}
    for sp in ("single", "unrestricted"):
        run = solve_space(stats, parse_space(sp, stats.experts))
        runs[sp] = (run, write_targets(targets_of_run(run, cache_path=path), tmp / f"targets-{sp}.h5"))
    return path, stats, runs


def _with(run, **fields):
    return dataclasses.replace(run, **fields)


@pytest.mark.parametrize("sp", ["single", "unrestricted"])
def test_exact_check_passes_on_the_run_and_uses_both_references(world, sp):
    path, stats, runs = world
    run, targets = runs[sp]
    assert run.n_certified >= 6  # enough certified samples to check
    out = check_exact_answer(stats, path, run, targets, n_check=100, seed=0)
    sub = out["subsample"]
    assert sub["n_checked"] == run.n_certified - sub["skipped_degenerate"] - sub["skipped_tied_ends"]
    # both references ran: brute force on the samples of <= 8 candidates, the MILP on the others
    assert BRUTE_FORCE_MAX_N == 8
    assert sub["reference"].get("brute force", 0) >= 1 and sub["reference"].get("MILP", 0) >= 1
    assert sub["max_abs_reference_minus_bound"] <= _checks.TOL
    assert sub["max_interval_violation"] <= _checks.TOL
    assert sub["max_sampled_ndcg_minus_bound"] <= _checks.TOL
    assert out["verify"]["verdict"].startswith("verify: OK")


@pytest.mark.parametrize("sp", ["single", "unrestricted"])
def test_subsample_check_fails_on_a_raised_bound(world, sp):
    """A certificate above the true optimum (over the intervals) is caught by brute force / MILP."""
    path, stats, runs = world
    run, _ = runs[sp]
    bad = _with(run, bound=run.bound + 1e-6)
    with pytest.raises(AnswerMismatch, match=r"certified bound .* over the intervals"):
        check_subsample(stats, path, bad, n_check=100)


@pytest.mark.parametrize("sp", ["single", "unrestricted"])
def test_subsample_check_fails_on_a_lowered_bound(world, sp):
    """A certificate that sampled weights beat is caught before the reference is even asked."""
    path, stats, runs = world
    run, _ = runs[sp]
    bad = _with(run, bound=np.where(run.certified, 0.0, run.bound))
    with pytest.raises(AnswerMismatch, match=r"sampled weights reach NDCG@10 .* above the certified bound 0\.0"):
        check_subsample(stats, path, bad, n_check=100)


def test_subsample_check_fails_on_intervals_too_narrow(world, monkeypatch):
    """Intervals that miss reachable scores are caught by the dense sampling on the D-dimensional features."""
    path, stats, runs = world
    run, _ = runs["unrestricted"]
    kernel = _checks.INTERVALS["unrestricted"]

    def narrowed(G, a, **kw):
        iv = kernel(G, a, **kw)
        mid = (iv.lo + iv.hi) / 2
        return dataclasses.replace(iv, lo=mid, hi=mid)

    monkeypatch.setitem(_checks.INTERVALS, "unrestricted", narrowed)
    with pytest.raises(AnswerMismatch, match=r"sampled weights score .* outside its interval"):
        check_subsample(stats, path, run, n_check=100)


def test_realised_check_fails_on_tampered_ndcg(world):
    path, stats, runs = world
    run, _ = runs["single"]
    s = int(np.flatnonzero(run.certified)[0])
    above = run.ndcg.copy()
    above[s] = run.bound[s] + 1e-6
    with pytest.raises(AnswerMismatch, match=rf"sample {int(run.samples[s])} realises NDCG@10 .* above"):
        check_realised_vs_bound(_with(run, ndcg=above))
    below = run.ndcg.copy()
    below[s] = run.bound[s] - 1e-3
    with pytest.raises(AnswerMismatch, match=rf"sample {int(run.samples[s])} is certified but realises NDCG@10"):
        check_realised_vs_bound(_with(run, ndcg=below))


def test_verify_check_fails_on_tampered_targets(world, tmp_path):
    path, stats, runs = world
    _, targets = runs["unrestricted"]
    assert check_verify(path, targets)["verdict"].startswith("verify: OK")
    bad = tmp_path / "tampered.h5"
    bad.write_bytes(targets.read_bytes())
    with h5py.File(bad, "r+") as f:
        s = f["pairs/score"][...]
        s[0] += 1e-3
        f["pairs/score"][...] = s
    with pytest.raises(AnswerMismatch, match=re.escape(f"`{bad}`: verify: FAILED")):
        check_verify(path, bad)


def test_surrogate_check_fails_above_the_bound(world):
    path, stats, runs = world
    run, _ = runs["unrestricted"]
    sur = solve_space(stats, run.space, solver="surrogate", rng=0, max_iter=20)
    out = check_surrogate_below_bound(run, sur)
    # the same list scored twice agrees to rounding: the check's tolerance 1e-12
    assert out["n_compared"] == np.isfinite(run.bound).sum() and out["max_excess_over_bound"] <= 1e-12
    s = int(np.flatnonzero(np.isfinite(run.bound))[-1])
    nd = sur.ndcg.copy()
    nd[s] = run.bound[s] + 1e-9
    with pytest.raises(AnswerMismatch, match=rf"surrogate NDCG@10 .* above the exact bound .* on sample {int(run.samples[s])}"):
        check_surrogate_below_bound(run, _with(sur, ndcg=nd))


def test_generation_check(world, tmp_path):
    """A cache with other sample counts than the preset plans is reported."""
    from qmsr_oracle import synth

    path, _, _ = world
    problems = check_generated(path, "tiny")
    assert len(problems) == 1 and "preset `tiny` plans" in problems[0]
    out = synth.generate("tiny", seed=0, out=tmp_path / "tiny.h5")
    assert check_generated(out, "tiny") == []


def test_plain_baseline_uses_the_surrogate_defaults_and_stays_below_the_bound(world):
    """The plain baseline: the paper preset's settings, never above the exact optimum, above Raw at worst."""

    from solvers.surrogate import SURROGATE_PRESETS

    d = surrogate_defaults()
    paper = SURROGATE_PRESETS["paper"]   # the paper's method: one run from Raw
    assert (d["gamma"], d["lr"], d["max_iter"]) == (paper.gamma, paper.lr, paper.max_iter)
    assert paper.restarts == 0 and not paper.vertex_starts
    path, stats, runs = world
    run, _ = runs["unrestricted"]
    raw_run = solve_space(stats, parse_space("raw", stats.experts))
    from qmsr_oracle.cache import open_cache

    with open_cache(path) as c:
        for i, s in enumerate(run.samples):
            if not np.isfinite(run.bound[i]):
                continue
            img, q = c.sample_image[s], c.sample_query[s]
            raw, ex = c.read_candidates(int(c.candidate_offsets[img]), int(c.candidate_offsets[img + 1]))
            text = c.read_text(np.array([q]))[0]
            iou = c.iou[c.iou_offsets[s]:c.iou_offsets[s + 1]]
            v, _ = plain_paper_baseline(raw, ex, text, iou, steps=10)
            assert raw_run.ndcg[i] - 1e-6 <= v <= run.bound[i] + 1e-6  # float32 features: 1e-6
