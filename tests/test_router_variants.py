"""Router variants (issue 11 §1-2): ``--no-soft-rank``, the shared and analysis routers, unseen categories."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from qmsr_oracle import synth
from qmsr_oracle.cli import main
from qmsr_oracle.router import TrainConfig, load_router, train_router
from qmsr_oracle.router.data import batch, load_split
from qmsr_oracle.router.train import _soft_state, step_losses
from qmsr_oracle.targets import distillation_targets, read_targets, write_targets
from tests.test_router_train import FAST, PRESET

torch.set_num_threads(1)

# sha256 of the state dict (sorted keys, raw bytes) of the router that main's code (commit cb0f11f, before
# the variants existed) trains with `_train(cache, targets)` below; torch 2.13.0+cpu, one thread
MAIN_WEIGHTS_SHA256 = "67e78ccc3b9eaf9fb83ede2ca5402ab4caaa808c309dcba80ef669b6c714f548"
MAIN_TORCH = "2.13.0+cpu"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("variants")
    cache = synth.generate(PRESET, seed=0, out=d / "cache.h5")
    targets = write_targets(distillation_targets(cache, space="single", split="train"), d / "train.h5")
    return d, cache, targets


def _cfg(**kw):
    return TrainConfig(**{**dict(epochs=2, patience=2, **FAST), **kw})


def _train(cache, targets, **kw):
    return train_router(cache, targets, config=_cfg(**kw), log=None)


def _sha(router):
    h = hashlib.sha256()
    for k, v in sorted(router.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def test_default_training_unchanged_bit_for_bit(data):
    """The default router (variant mask, soft rank on) has the very weights main's code trained before."""
    if torch.__version__ != MAIN_TORCH:
        pytest.skip(f"reference weights recorded with torch {MAIN_TORCH}; this is {torch.__version__}")
    _, cache, targets = data
    assert _sha(_train(cache, targets).router) == MAIN_WEIGHTS_SHA256


def _first_batch(cache, targets):
    from qmsr_oracle import load_stats

    stats = load_stats(cache)
    tg = read_targets(targets)
    cols = np.arange(len(stats.experts) + 1)
    split = load_split(stats, np.asarray(tg.index), cols=cols, cache_path=cache, targets=tg)
    return batch(split, np.arange(8))


def test_no_soft_rank_removes_the_soft_term_and_changes_gradients(data):
    from qmsr_oracle.router import Router, RouterConfig

    _, cache, targets = data
    b = _first_batch(cache, targets)
    on, off = _cfg(), _cfg(soft_rank=False)
    total = 100
    w_on, tau_on = _soft_state(0, total, on)
    w_off, _ = _soft_state(0, total, off)
    assert w_on == 1.0 and w_off == 0.0
    assert all(_soft_state(s, total, off)[0] == 0.0 for s in range(total))
    grads, losses = [], []
    for cfg in (on, off):
        torch.manual_seed(0)
        r = Router(RouterConfig(dim=32, experts=tuple(synth.EXPERTS), **FAST))
        w, tau = _soft_state(0, total, cfg)
        loss, terms = step_losses(r, b, cfg, w, tau)
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in r.parameters()]))
        losses.append((float(loss.detach()), terms))
    (l_on, t_on), (l_off, t_off) = losses
    assert "rank_soft" in t_on and "rank_soft" not in t_off
    assert t_on["rank_soft"] > 0
    # the only difference is the soft term: same hard/distill/rho/prior/center values
    assert {k: v for k, v in t_on.items() if k != "rank_soft"} == t_off
    assert l_on - l_off == pytest.approx(on.lambdas.soft * w_on * t_on["rank_soft"], rel=1e-5)
    assert not torch.allclose(grads[0], grads[1])


def test_no_soft_rank_training_and_cli(data, tmp_path, capsys):
    _, cache, targets = data
    a, b = _train(cache, targets, soft_rank=False), _train(cache, targets, soft_rank=False)
    d = _train(cache, targets)
    assert all("rank_soft" not in h for h in a.history) and "rank_soft" in d.history[0]
    assert _sha(a.router) == _sha(b.router) != _sha(d.router)
    assert a.meta["training"]["soft_rank"] is False and d.meta["training"]["soft_rank"] is True
    out = tmp_path / "r"
    rc = main(["train", "--cache", str(cache), "--targets", str(targets), "--out", str(out), "--epochs", "1",
               "--no-soft-rank", "--quiet"])
    assert rc == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["training"]["soft_rank"] is False
    assert all("rank_soft" not in h for h in cfg["history"])
    assert load_router(out).meta["training"]["soft_rank"] is False
