"""The Raw fallback is a validated choice (issue 19 §1): the tau_rho grid spans [0, 1], ends with
"Raw everywhere", and the chosen router is never below Raw on the validation split."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.cachegen import build_arrays, write_h5_cache
from qmsr_oracle import load_stats, parse_space, solve_space
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.router import Router, TrainConfig, evaluate_router, train_router
from qmsr_oracle.router.data import load_split
from qmsr_oracle.router.model import RouterConfig
from qmsr_oracle.router.train import RAW_EVERYWHERE, TAU_GRID, calibrate_tau_rho
from qmsr_oracle.targets import write_targets

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def noise_world(tmp_path_factory):
    """Experts are noise unrelated to Raw: fusing any of them at rho near 1 can only hurt the ranking."""
    d = tmp_path_factory.mktemp("fallback")
    rng = np.random.default_rng(0)
    a = build_arrays(rng, n_images=60, K=2, dim=16, n_queries=6, samples_per_image=3, text_align=1.0)
    a["expert_features"] = rng.standard_normal(a["expert_features"].shape)
    cache = write_h5_cache(d / "noise.h5", a)
    targets = write_targets(distillation_targets(cache, space="single", split="train"), d / "t.h5")
    return cache, targets


def _saturated(monkeypatch):
    """Every router built from here on starts with rho = sigmoid(30) (1 in float32: saturated) on every candidate."""
    init = Router.__init__

    def patched(self, *a, **k):
        init(self, *a, **k)
        with torch.no_grad():
            self.f_rho.weight.zero_()
            self.f_rho.bias.fill_(30.0)
    monkeypatch.setattr(Router, "__init__", patched)


def test_grid_spans_zero_to_one_finer_near_one_then_raw_everywhere():
    assert TAU_GRID[0] == 0.0 and TAU_GRID[-1] == RAW_EVERYWHERE > 1.0
    inside = np.array(TAU_GRID[:-1])
    assert inside[-1] == 1.0 and np.all(np.diff(inside) > 0)
    steps = np.diff(inside)
    assert steps[-3:].max() < steps[:5].min()           # finer near 1
    assert {0.6, 0.9, 0.95, 0.99}.issubset(inside)


def test_calibration_falls_back_to_raw_when_every_routing_hurts(noise_world, monkeypatch):
    cache, _ = noise_world
    _saturated(monkeypatch)
    st = load_stats(cache)
    torch.manual_seed(0)
    router = Router(RouterConfig(dim=16, experts=tuple(st.experts), hidden=16, perspectives=4)).eval()
    val = load_split(st, st.select("val"), cols=np.arange(st.K + 1), cache_path=cache)
    tau, grid = calibrate_tau_rho(router, val)
    raw = solve_space(st, parse_space("raw", st.experts), split="val").summary.metrics["ndcg@10"]
    assert grid[RAW_EVERYWHERE] == raw                 # that entry scores Raw bit for bit
    old = [t for t in TAU_GRID if t <= 0.6]            # the grid before issue 19
    assert max(grid[t] for t in old) < raw - 0.01      # without the Raw entry the router falls below Raw
    assert max(grid[t] for t in TAU_GRID[:-1]) < raw   # even tau_rho = 1: saturated strengths stay fused
    assert tau == RAW_EVERYWHERE and grid[tau] == raw


def test_train_says_raw_wins_records_it_and_evaluate_keeps_all_at_raw(noise_world, monkeypatch, capsys):
    cache, targets = noise_world
    _saturated(monkeypatch)
    res = train_router(cache, targets, config=TrainConfig(epochs=1, lr=1e-9, hidden=16, perspectives=4), log=None)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("Raw wins on val: the router keeps every candidate at Raw")
    assert res.meta["tau_rho"] == RAW_EVERYWHERE and res.meta["raw_fallback"] is True
    st = load_stats(cache)
    raw = solve_space(st, parse_space("raw", st.experts), split="val").summary.metrics["ndcg@10"]
    assert res.meta["tau_grid"][str(RAW_EVERYWHERE)] == raw
    ev = evaluate_router(cache, res.router, split="val")
    assert ev.raw_share == 1.0 and ev.rows["router"]["ndcg@10"] == ev.rows["raw"]["ndcg@10"]


def test_a_router_that_helps_is_not_sent_to_raw(noise_world, capsys):
    """The other side: where routing beats Raw on val, a threshold below 1 wins and nothing is said."""
    cache, targets = noise_world
    res = train_router(cache, targets, config=TrainConfig(epochs=1, lr=1e-9, hidden=16, perspectives=4), log=None)
    assert "Raw wins" not in capsys.readouterr().err
    assert res.meta["raw_fallback"] is False and res.meta["tau_rho"] <= 1.0
    assert res.meta["tau_grid"][str(res.meta["tau_rho"])] >= res.meta["tau_grid"][str(RAW_EVERYWHERE)]
