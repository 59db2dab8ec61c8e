"""Reports: Table 1 baselines and Table 4 coverage agree with direct runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from qmsr_oracle._stats import reduce_cache
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.reports import baselines_report, coverage_report, gain_coverage
from qmsr_oracle.spaces import parse_space


def test_gain_coverage_is_the_papers_ratio():
    # paper Eq. 17: (0.74982 - 0.46548) / (0.75482 - 0.46548)
    assert gain_coverage(0.46548, 0.74982, 0.75482) == pytest.approx((0.74982 - 0.46548) / (0.75482 - 0.46548))
    assert np.isnan(gain_coverage(0.5, 0.5, 0.5))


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
    assert ex["coverage"] == pytest.approx(gain_coverage(raw, ex["single"]["ndcg@10"], ex["unrestricted"]["ndcg@10"]))
    assert raw <= ex["single"]["ndcg@10"] + 1e-12 <= ex["unrestricted"]["ndcg@10"] + 2e-12
    md = paths["markdown"].read_text()
    assert f"{ex['coverage'] * 100:.1f}%" in md
    assert paths["png"].stat().st_size > 1000 and paths["png"].read_bytes()[:4] == b"\x89PNG"
