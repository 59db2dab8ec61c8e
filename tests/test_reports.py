"""Reports: Table 1 baselines and Table 4 coverage agree with direct runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

import h5py

from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.reports.tables import baselines_report, coverage_report, gain_coverage
from qmsr_oracle.spaces import parse_space


def test_gain_coverage_is_the_papers_ratio():
    # paper Eq. 17: (0.74982 - 0.46548) / (0.75482 - 0.46548)
    assert gain_coverage(0.46548, 0.74982, 0.75482) == pytest.approx((0.74982 - 0.46548) / (0.75482 - 0.46548))
    assert np.isnan(gain_coverage(0.5, 0.5, 0.5))


def _stable_ndcg10(scores, iou):
    """NDCG@10 from the definition, ties by candidate order (NaN when the IoUs are all 0)."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))[:10]
    disc = 1.0 / np.log2(np.arange(len(order)) + 2.0)
    idcg = np.sort(iou)[::-1][:10] @ disc
    return float(np.asarray(iou)[order] @ disc / idcg) if idcg > 0 else float("nan")


def _fixed_ndcg10(path, lam_of):
    """Mean NDCG@10 of a fixed action over a cache's samples, from its D-dimensional features.

    ``lam_of(K)`` gives the K+1 weights of (Raw, experts); the fused feature is
    the weighted sum of the unit features, scored by its cosine with the text.
    """
    with h5py.File(path, "r") as f:
        raw = f["candidates/raw"][()].astype(np.float64)
        ex = f["candidates/experts"][()].astype(np.float64)
        text = f["queries/text"][()].astype(np.float64)
        off, img, qry = f["images/candidate_offsets"][()], f["samples/image"][()], f["samples/query"][()]
        ioff, iou = f["samples/iou_offsets"][()], f["samples/iou"][()].astype(np.float64)
    V = np.concatenate([raw[:, None], ex], axis=1)
    V /= np.linalg.norm(V, axis=-1, keepdims=True)
    lam = np.asarray(lam_of(ex.shape[1]), dtype=np.float64)
    vals = []
    for s, (i, q) in enumerate(zip(img, qry)):
        F = np.einsum("k,ckd->cd", lam, V[off[i]:off[i + 1]])
        t = text[q] / np.linalg.norm(text[q])
        vals.append(_stable_ndcg10(F @ t / np.linalg.norm(F, axis=1), iou[ioff[s]:ioff[s + 1]]))
    vals = np.array(vals)
    return float(np.nanmean(vals)), int(np.isfinite(vals).sum())


def _one_hot(K, e):
    lam = np.zeros(K + 1)
    lam[e] = 1.0
    return lam


def test_baselines_rows_match_an_independent_recomputation(tmp_path, small_cache):
    """Each row of Table 1 against NDCG@10 recomputed here from the cache's features."""
    path, arrays = small_cache
    data = json.loads(baselines_report(path, tmp_path, split="all")["json"].read_text())
    K = len(arrays["experts"])
    lams = {"raw": lambda K: _one_hot(K, 0), "uniform": lambda K: np.r_[0.0, np.full(K, 1.0 / K)]}
    lams.update({f"fixed:{e}": (lambda K, j=j: _one_hot(K, j + 1)) for j, e in enumerate(arrays["experts"])})
    assert [r["space"] for r in data["rows"]] == ["raw"] + [f"fixed:{e}" for e in arrays["experts"]] + ["uniform"]
    for r in data["rows"]:
        ref, n_scored = _fixed_ndcg10(path, lams[r["space"]])
        assert r["n_scored"] == n_scored > 0
        assert r["metrics"]["ndcg@10"] == pytest.approx(ref, abs=1e-12), r["space"]  # score noise ~1e-16


def test_baselines_rows_match_solve(tmp_path, small_cache):
    path, arrays = small_cache
    paths = baselines_report(path, tmp_path, split="all")
    data = json.loads(paths["json"].read_text())
    names = [r["space"] for r in data["rows"]]
    assert names == ["raw"] + [f"fixed:{e}" for e in arrays["experts"]] + ["uniform"]
    stats = reduce_cache(path)
    for r in data["rows"]:
        run = solve_space(stats, parse_space(r["space"], stats.experts), split="all")
        assert r["metrics"]["ndcg@10"] == pytest.approx(run.summary.metrics["ndcg@10"], abs=1e-15)
    md = paths["markdown"].read_text()
    assert md.count("\n| ") == len(names) + 1  # header + one row per method


def test_coverage_report_numbers_and_plot(tmp_path, small_cache):
    path, _ = small_cache
    paths = coverage_report(path, tmp_path, split="all")
    data = json.loads(paths["json"].read_text())
    ex = data["solvers"]["exact"]
    raw = data["raw"]["ndcg@10"]
    assert raw == pytest.approx(_fixed_ndcg10(path, lambda K: _one_hot(K, 0))[0], abs=1e-12)  # independent
    assert ex["coverage"] == pytest.approx(gain_coverage(raw, ex["single"]["ndcg@10"], ex["unrestricted"]["ndcg@10"]))
    assert raw <= ex["single"]["ndcg@10"] + 1e-12 <= ex["unrestricted"]["ndcg@10"] + 2e-12
    md = paths["markdown"].read_text()
    assert f"{ex['coverage'] * 100:.1f}%" in md
    # every scored sample is counted certified or bounded, as the oracle run says, and the report says it
    stats = reduce_cache(path)
    for space in ("single", "unrestricted"):
        run = solve_space(stats, parse_space(space, stats.experts), split="all")
        assert (ex[space]["n_certified"], ex[space]["n_bounded"]) == (run.n_certified, run.n_bounded)
        assert ex[space]["n_certified"] + ex[space]["n_bounded"] == data["n_scored"] > 0
    assert (f"certified / bounded samples: {ex['single']['n_certified']} / {ex['single']['n_bounded']} (single)"
            in md)
    assert paths["png"].stat().st_size > 1000 and paths["png"].read_bytes()[:4] == b"\x89PNG"


# --- report format (issue 8, section 2) ---------------------------------------


def test_coverage_report_defines_gain_coverage_and_shows_a_dash_when_raw_is_perfect(tmp_path):
    from qmsr_oracle.reports.tables import COVERAGE_DEFINITION
    from tests.cachegen import build_arrays, write_h5_cache

    # one candidate per image, every IoU positive: every ranking is perfect, Raw included
    arrays = build_arrays(np.random.default_rng(4), n_images=4, K=2, dim=6, counts=[1, 1, 1, 1])
    arrays["iou"][:] = 0.5
    path = write_h5_cache(tmp_path / "perfect.h5", arrays)
    paths = coverage_report(path, tmp_path / "rr", split="all")
    md = paths["markdown"].read_text()
    data = json.loads(paths["json"].read_text())
    assert data["raw"]["ndcg@10"] == 1.0 and data["solvers"]["exact"]["coverage"] is None  # NaN -> null
    assert COVERAGE_DEFINITION in md and "(single − Raw) / (unrestricted − Raw)" in COVERAGE_DEFINITION
    assert "nan" not in md.lower()
    single_row = next(line for line in md.splitlines() if line.startswith("| Raw + Single Expert"))
    assert single_row.split("|")[-2].strip() == "—"


def test_surrogate_alone_is_not_called_certified(tmp_path, small_cache):
    path, _ = small_cache
    md = coverage_report(path, tmp_path, split="all", solvers="surrogate")["markdown"].read_text()
    assert "certified optim" not in md and "Exact" not in md
    assert "not certified" in md


def test_surrogate_single_above_its_unrestricted_is_called_its_optimisation_gap():
    from qmsr_oracle.reports.tables import _solver_notes

    def col(single, unres):
        return {"single": {"ndcg@10": single}, "unrestricted": {"ndcg@10": unres}}

    inverted = " ".join(_solver_notes({"surrogate": col(0.81, 0.79)}, ["surrogate"]))
    assert "surrogate's optimisation gap" in inverted and "0.8100" in inverted and "0.7900" in inverted
    assert "exact oracle never" in inverted
    assert _solver_notes({"surrogate": col(0.79, 0.81)}, ["surrogate"]) == []


def test_plot_draws_steps_and_a_log_count_gap_histogram():
    import matplotlib.pyplot as plt

    from qmsr_oracle.reports.tables import _figure

    v = np.array([0.9, 0.2, np.nan, 0.5])
    fig = _figure({"Raw": v, "gap single": np.array([0.0, 0.0, 0.1, np.nan])})
    try:
        dist, hist = fig.axes
        (line,) = dist.get_lines()
        assert line.get_drawstyle() == "steps-post"
        # the empirical CDF of the 3 finite values: 0 before the smallest, k/3 from the k-th on
        np.testing.assert_array_equal(line.get_xdata(), [0.2, 0.2, 0.5, 0.9])
        np.testing.assert_array_equal(line.get_ydata(), np.arange(4) / 3)
        assert hist.get_yscale() == "log" and dist.get_yscale() == "linear"
    finally:
        plt.close(fig)


def test_report_refuses_an_empty_split_and_empty_solver_list(tmp_path, small_cache):
    import re

    from tests.cachegen import build_arrays, write_h5_cache

    path = write_h5_cache(tmp_path / "nosplit.h5", build_arrays(np.random.default_rng(1), n_images=3, split=False))
    with pytest.raises(ValueError, match=re.escape(f"split 'train' has no samples in {path}")):
        baselines_report(path, tmp_path / "rr", split="train")
    with pytest.raises(ValueError, match=re.escape("`--solvers`: empty list")):
        coverage_report(small_cache[0], tmp_path / "rr", solvers=" , ")
    assert not (tmp_path / "rr").exists()


def _independent_intervals(Vc, t, space):
    """Score interval of one candidate from its unit features ``Vc`` [K+1, D], computed here.

    ``single``: each Raw-expert segment scanned on a grid and refined by a
    bounded scalar minimiser (scipy). ``unrestricted``: the largest score over
    the hull by cvxpy/Clarabel (the norm of T's projection onto the cone) where
    some vertex cosine is positive, else the largest vertex cosine (cos is
    quasi-concave where it is >= 0, of -T here); the smallest likewise with -T.
    """
    from scipy.optimize import minimize_scalar

    from solvers.convex_checks import cvx_max_score

    vcos = Vc @ t
    if space == "single":
        lo, hi = vcos[0], vcos[0]
        for e in range(1, Vc.shape[0]):
            def cos(r, e=e):
                F = (1 - r) * Vc[0] + r * Vc[e]
                return float(F @ t / np.linalg.norm(F))
            grid = np.linspace(0.0, 1.0, 2001)
            vals = np.array([cos(r) for r in grid])
            for sign, pick in ((1.0, np.argmin), (-1.0, np.argmax)):
                j = int(pick(vals))
                res = minimize_scalar(lambda r: sign * cos(r), bounds=(grid[max(j - 1, 0)], grid[min(j + 1, 2000)]),
                                      method="bounded", options={"xatol": 1e-12})
                best = min(sign * vals[j], res.fun) * sign
                lo, hi = (min(lo, best), hi) if sign > 0 else (lo, max(hi, best))
        return lo, hi
    G = Vc @ Vc.T
    hi = cvx_max_score(G, Vc @ t).value if vcos.max() > 0 else vcos.max()
    lo = -cvx_max_score(G, -(Vc @ t)).value if vcos.min() < 0 else vcos.min()
    return lo, hi


def test_coverage_report_exact_values_match_an_independent_oracle(tmp_path):
    """Table 4's exact columns against intervals computed here and a MILP over them.

    Neither the solver's intervals nor its branch-and-bound are used: the
    intervals come from the D-dimensional features (grid + scipy for
    ``single``, cvxpy/Clarabel for ``unrestricted``), the best top-10 list
    over them from scipy's HiGHS MILP (``solvers.topk.references``). The
    references are accurate to ~1e-8 in the interval ends, so the means agree
    to 1e-6 unless two ends of different candidates lie within 1e-8 (not on
    this seeded cache).
    """
    from solvers.topk.references import milp_top_k
    from tests.cachegen import build_arrays, write_h5_cache

    rng = np.random.default_rng(8)
    arrays = build_arrays(rng, n_images=5, K=3, dim=12, counts=rng.integers(3, 9, size=5))
    path = write_h5_cache(tmp_path / "c.h5", arrays)
    data = json.loads(coverage_report(path, tmp_path / "rr", split="all")["json"].read_text())
    with h5py.File(path, "r") as f:
        raw, ex, text = (f[n][()].astype(np.float64) for n in ("candidates/raw", "candidates/experts", "queries/text"))
        off, img, qry = f["images/candidate_offsets"][()], f["samples/image"][()], f["samples/query"][()]
        ioff, iou = f["samples/iou_offsets"][()], f["samples/iou"][()].astype(np.float64)
    V = np.concatenate([raw[:, None], ex], axis=1)
    V /= np.linalg.norm(V, axis=-1, keepdims=True)
    for space in ("single", "unrestricted"):
        vals = []
        for s, (i, q) in enumerate(zip(img, qry)):
            gain = iou[ioff[s]:ioff[s + 1]]
            if gain.max() <= 0:
                continue
            t = text[q] / np.linalg.norm(text[q])
            ends = np.array([_independent_intervals(V[c], t, space) for c in range(off[i], off[i + 1])])
            best = milp_top_k(ends[:, 0], ends[:, 1], gain, k=10).value
            ideal = np.sort(gain)[::-1][:10] @ (1.0 / np.log2(np.arange(min(10, gain.size)) + 2.0))
            vals.append(best / ideal)
        assert len(vals) >= 5  # the check is not vacuous
        assert data["solvers"]["exact"][space]["ndcg@10"] == pytest.approx(np.mean(vals), abs=1e-6), space
    assert data["solvers"]["exact"]["single"]["ndcg@10"] > data["raw"]["ndcg@10"] + 0.01  # the oracle moved something
