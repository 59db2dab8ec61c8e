"""The ``misrank`` world (issue 19 §2): Raw misranks most weighted pairs, and the trained router is still
never below Raw on the validation split."""

from __future__ import annotations

import pytest
import torch

from qmsr_oracle import load_stats, parse_space, solve_space, synth
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.router import TrainConfig, train_router
from qmsr_oracle.synth.presets import MISRANK_MODEL, PRESETS, cells
from qmsr_oracle.targets import write_targets

torch.set_num_threads(1)

_CELLS = cells({"train": {"COU": (15, 0), "UIIS10K": (15, 0)}, "val": {"COU": (10, 0), "UIIS10K": (10, 0)},
                 "test": {"COU": (30, 0), "UIIS10K": (30, 0)}})


def _metrics(model, tmp_path, name):
    cache = synth.generate(synth.Preset(name, 128, "float32", _CELLS, "test", model=model), seed=0,
                           out=tmp_path / f"{name}.h5")
    st = load_stats(cache)
    return cache, {s: solve_space(st, parse_space(s, st.experts)).summary.metrics for s in ("raw", "single")}


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    d = tmp_path_factory.mktemp("misrank")
    return _metrics(MISRANK_MODEL, d, "misrank"), _metrics((), d, "calibrated")


def test_raw_misranks_on_the_misrank_world(worlds):
    (_, mis), (_, cal) = worlds
    assert mis["raw"]["top1_iou"] < 0.6 * cal["raw"]["top1_iou"]
    assert mis["raw"]["ndcg@10"] < cal["raw"]["ndcg@10"] - 0.1
    assert mis["single"]["ndcg@10"] > mis["raw"]["ndcg@10"] + 0.15      # the experts can still repair it


def test_registered_preset_and_calibrated_presets_untouched():
    assert PRESETS["misrank"].model == MISRANK_MODEL
    assert all(PRESETS[n].model == () for n in ("tiny", "small", "medium", "paper-test", "paper"))


@pytest.mark.parametrize("loss", ["paper", "raw-normalised"])
def test_trained_router_never_below_raw_on_val(worlds, tmp_path, loss):
    (cache, _), _ = worlds
    t = write_targets(distillation_targets(cache, space="single", split="train"), tmp_path / "t.h5")
    res = train_router(cache, t, config=TrainConfig(epochs=2, hidden=32, perspectives=4, loss=loss), log=None)
    st = load_stats(cache)
    raw_val = solve_space(st, parse_space("raw", st.experts), split="val").summary.metrics["ndcg@10"]
    assert res.meta["tau_grid"][str(res.meta["tau_rho"])] >= raw_val
