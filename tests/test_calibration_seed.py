"""Calibration of the synthetic `small` preset on a seed it was not tuned on (issue 8, section 4).

The generator (``qmsr_oracle.synth``) was tuned so that seed 0 reproduces the
paper's Table 1 and Table 4 within the ranges of its issue
(``tests/test_synth.py``); the same ranges must hold for another seed, or
the calibration is a property of one draw rather than of the generator.
"""

from __future__ import annotations

import pytest

from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.synth import PRESETS, synth_stats

SEED = 1


@pytest.fixture(scope="module")
def stats():
    return synth_stats("small", seed=SEED, splits=("test",))


def test_table_1_ranges_hold_on_another_seed(stats):
    assert stats.n_samples == PRESETS["small"].total("test")
    experts = stats.experts
    ndcg = {name: solve_space(stats, parse_space(name, experts)).summary.metrics["ndcg@10"]
            for name in ["raw", "uniform"] + [f"fixed:{e}" for e in experts]}
    raw = ndcg["raw"]
    fixed = [ndcg[f"fixed:{e}"] for e in experts]
    # paper Table 1: Raw 0.4655, best fixed expert below Raw, Uniform-9 within 1 % of Raw
    assert 0.44 <= raw <= 0.49
    assert 0.97 * raw <= max(fixed) < raw
    assert abs(ndcg["uniform"] / raw - 1.0) <= 0.01


def test_oracle_table_ranges_hold_on_another_seed(stats):
    raw = solve_space(stats, parse_space("raw", stats.experts)).summary.metrics["ndcg@10"]
    single = solve_space(stats, parse_space("single", stats.experts))
    unrestricted = solve_space(stats, parse_space("unrestricted", stats.experts))
    assert single.status == unrestricted.status == "optimal"
    assert single.n_certified == unrestricted.n_certified == single.summary.n_scored
    # paper Table 4: 0.7548 unrestricted, 98.3 % gain coverage
    assert 0.75 <= unrestricted.mean_bound <= 0.90
    assert (single.mean_bound - raw) / (unrestricted.mean_bound - raw) >= 0.95
    assert single.mean_bound <= unrestricted.mean_bound + 1e-12
