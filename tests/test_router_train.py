"""Training, saving, loading and evaluating the router end to end on a tiny synthetic cache."""

from __future__ import annotations

import dataclasses
import json
import re
import struct

import numpy as np
import pytest
import torch

from qmsr_oracle import synth
from qmsr_oracle.synth.presets import cells
from qmsr_oracle.cli import main
from qmsr_oracle.router import (LossWeights, TrainConfig, evaluate_router, load_router, save_router,
                                train_router)
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.targets import read_targets, write_targets

torch.set_num_threads(1)

# 20 train samples (the overfit test's size), 8 val, 8 test; D = 32
_CELLS = cells({
    "train": {"COU": (5, 0), "TrashCan": (5, 0), "UIIS10K": (5, 0), "USIS10K": (5, 0)},
    "val": {"COU": (2, 0), "TrashCan": (2, 0), "UIIS10K": (2, 0), "USIS10K": (2, 0)},
    "test": {"COU": (3, 0), "UIIS10K": (3, 0), "USIS10K": (2, 0)},
})
PRESET = synth.Preset("router-test", 32, "float32", _CELLS, "router tests")
FAST = dict(hidden=32, perspectives=4)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("router")
    cache = synth.generate(PRESET, seed=0, out=d / "cache.h5")
    targets = write_targets(distillation_targets(cache, space="single", split="train"), d / "train.h5")
    return d, cache, targets


def _train(cache, targets, *, val_split="val", **kw):
    cfg = TrainConfig(**{**dict(epochs=2, patience=2, **FAST), **kw})
    return train_router(cache, targets, config=cfg, log=None, val_split=val_split)


def test_overfit_twenty_samples_beats_raw(data):
    """With room to overfit (validated on train itself), the router fits its 20 samples and beats Raw on them."""
    _, cache, targets = data
    res = _train(cache, targets, epochs=30, patience=30, lr=1e-2, warmup=0.0, hidden=64,
                 lambdas=LossWeights(distill=1.0, prior=0.1), val_split="train")
    assert res.meta["targets"]["n_samples"] == 20
    ev = evaluate_router(cache, res.router, split="train")
    assert ev.n_samples == 20
    assert ev.rows["router"]["ndcg@10"] > ev.rows["raw"]["ndcg@10"] + 0.05
    # it fitted the training objective: the loss fell by more than a third
    assert min(h["total"] for h in res.history) < 0.66 * res.history[0]["total"]


def test_same_seed_same_weights_bit_for_bit(data):
    _, cache, targets = data
    a, b, c = _train(cache, targets), _train(cache, targets), _train(cache, targets, seed=1)
    sa, sb, sc = a.router.state_dict(), b.router.state_dict(), c.router.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert a.meta["tau_rho"] == b.meta["tau_rho"] and a.meta["val_ndcg@10"] == b.meta["val_ndcg@10"]
    assert a.meta["fingerprint"] == b.meta["fingerprint"]


def test_refuses_val_or_test_samples(data, tmp_path):
    d, cache, _ = data
    for split, bad in (("val", "val"), ("all", "val"), ("test", "test")):
        t = write_targets(distillation_targets(cache, space="single", split=split), tmp_path / f"{split}.h5")
        with pytest.raises(ValueError, match=re.escape("samples outside the train split")) as exc:
            _train(cache, t)
        assert f"split `{bad}`" in str(exc.value) or split == "all"


def test_cli_leak_refusal_one_line_exit_2(data, tmp_path, capsys):
    _, cache, _ = data
    t = write_targets(distillation_targets(cache, space="single", split="all"), tmp_path / "all.h5")
    out = tmp_path / "r"
    rc = main(["train", "--cache", str(cache), "--targets", str(t), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert err.startswith("qmsr-oracle: error: `--targets` includes ") and "train only on train samples" in err
    assert not out.exists()


def test_refuses_other_cache_and_other_experts(data, tmp_path):
    _, cache, targets = data
    other = synth.generate(PRESET, seed=1, out=tmp_path / "other.h5")
    t_other = write_targets(distillation_targets(other, space="single", split="train"), tmp_path / "t-other.h5")
    with pytest.raises(ValueError, match="it was made from another cache"):
        _train(cache, t_other)
    t = read_targets(targets)
    renamed = dataclasses.replace(t, experts=tuple(reversed(t.experts)))
    with pytest.raises(ValueError, match=re.escape("was made with experts " + ",".join(reversed(t.experts)))):
        _train(cache, renamed)
    # same shapes, other weights: the stored scores no longer match this cache's features
    w = t.weights.copy()
    w[0] = 0.0
    w[0, 3] = 1.0 if t.weights[0, 3] != 1.0 else 0.5
    with pytest.raises(ValueError, match=re.escape("row 0: its scores are not those of this cache's features")):
        _train(cache, dataclasses.replace(t, weights=w))


def test_safetensors_round_trip(data, tmp_path):
    _, cache, targets = data
    res = _train(cache, targets)
    out = save_router(res.router, res.meta, tmp_path / "router")
    raw = (out / "router.safetensors").read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])                 # safetensors: length-prefixed JSON header, no pickle
    assert header["__metadata__"]["format"] == "qmsr-router"
    back = load_router(out)
    sa, sb = res.router.state_dict(), back.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    cfg = json.loads((out / "config.json").read_text())
    for key in ("architecture", "lambdas", "tau_rho", "experts", "targets", "fingerprint"):
        assert key in cfg
    assert cfg["targets"]["space"] == "single" and cfg["targets"]["solver"] == "exact"
    e1 = evaluate_router(cache, res.router, split="val")
    e2 = evaluate_router(cache, back, split="val")
    assert e1.rows["router"] == e2.rows["router"]
    # damaged files: one clear error naming the file
    (out / "router.safetensors").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=re.escape("router.safetensors`: not a readable safetensors file")):
        load_router(out)


def test_raw_fallback_threshold(data):
    """tau_rho above every strength keeps every candidate at Raw: the router row is the Raw row exactly."""
    _, cache, targets = data
    res = _train(cache, targets)
    res.router.meta = dict(res.meta, tau_rho=1.5)
    ev = evaluate_router(cache, res.router, split="test")
    assert ev.rows["router"] == ev.rows["raw"] and ev.raw_share == 1.0 and sum(ev.expert_use.values()) == 0
    res.router.meta = dict(res.meta, tau_rho=0.0)
    ev0 = evaluate_router(cache, res.router, split="test")
    assert ev0.raw_share == 0.0 and sum(ev0.expert_use.values()) > 0
    # the gain share is computed from the rows it reports
    r, w, o = (ev0.rows[k]["ndcg@10"] for k in ("router", "raw", "oracle"))
    assert ev0.oracle_gain_share == (r - w) / (o - w)
    assert ev0.rows["oracle"]["ndcg@10"] >= max(ev0.rows[k]["ndcg@10"] for k in ("raw", "uniform", "best_fixed"))


def test_cli_train_and_evaluate_json(data, tmp_path, capsys):
    _, cache, targets = data
    out = tmp_path / "r"
    rc = main(["train", "--cache", str(cache), "--targets", str(targets), "--out", str(out), "--epochs", "1", "--quiet"])
    assert rc == 0 and (out / "router.safetensors").is_file() and (out / "config.json").is_file()
    capsys.readouterr()
    rc = main(["evaluate", "--cache", str(cache), "--router", str(out), "--json", "--quiet"])
    obj = json.loads(capsys.readouterr().out)
    assert rc == 0
    keys = {"ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3"}
    for k in ("router", "raw", "uniform"):
        assert set(obj[k]) == keys
    assert set(obj["best_fixed"]) == keys | {"name"} and obj["best_fixed"]["name"] in synth.EXPERTS
    assert isinstance(obj["oracle_gain_share"], float)
    rc = main(["evaluate", "--cache", str(cache), "--router", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0 and "Router (ours)" in text and "oracle gain share" in text and "kept at Raw" in text
    rc = main(["evaluate", "--cache", str(cache), "--router", str(tmp_path / "nope"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "missing `config.json`" in err
