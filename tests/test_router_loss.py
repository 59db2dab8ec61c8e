"""The rank term's forms (issue 19 §2): ``paper`` (Eq. 15 as written) and ``raw-normalised``."""

from __future__ import annotations

import math

import pytest
import torch

from qmsr_oracle.router import TrainConfig
from qmsr_oracle.router import losses as L
from solvers.surrogate.loss import lambda_ndcg_loss

torch.set_num_threads(1)


def _batch(seed=0, B=4, C=7):
    g = torch.Generator().manual_seed(seed)
    scores = torch.randn(B, C, generator=g, dtype=torch.float64)
    raw = torch.randn(B, C, generator=g, dtype=torch.float64)
    iou = torch.where(torch.rand(B, C, generator=g) < 0.4, torch.rand(B, C, generator=g), torch.zeros(B, C)).double()
    mask = torch.ones(B, C, dtype=torch.bool)
    mask[1, 5:] = False
    iou[3] = 0.0                                 # a sample without any pair
    return scores, raw, iou, mask


def test_paper_form_is_the_mean_lambda_ndcg():
    s, _, iou, mask = _batch()
    want = lambda_ndcg_loss(s, iou, mask, gamma=100.0, k=10).mean()
    assert torch.equal(L.rank_loss(s, iou, mask, gamma=100.0), want)
    assert torch.equal(L.rank_loss(s, iou, mask, gamma=100.0, form="paper"), want)


def test_raw_normalised_by_hand_and_one_at_raw():
    s, raw, iou, mask = _batch()
    per = lambda_ndcg_loss(s, iou, mask, gamma=10.0, k=10)
    at_raw = lambda_ndcg_loss(raw, iou, mask, gamma=10.0, k=10)
    assert at_raw[3] == 0 and bool((at_raw[:3] > 0).all())
    want = torch.cat([per[:3] / at_raw[:3], torch.zeros(1, dtype=per.dtype)]).mean()
    got = L.rank_loss(s, iou, mask, gamma=10.0, form="raw-normalised", raw_scores=raw)
    assert math.isclose(float(got), float(want), rel_tol=1e-14)
    # at Raw every sample with pairs weighs exactly 1, however wrong Raw is
    at = L.rank_loss(raw, iou, mask, gamma=10.0, form="raw-normalised", raw_scores=raw)
    assert math.isclose(float(at), 3 / 4, rel_tol=1e-14)
    # scale-free in how wrong Raw is: a sample's term does not grow with its Raw loss
    big = L.rank_loss(raw, iou, mask, gamma=1000.0, form="raw-normalised", raw_scores=raw)
    assert math.isclose(float(big), 3 / 4, rel_tol=1e-12)
    assert float(L.rank_loss(raw, iou, mask, gamma=1000.0)) > 10 * float(L.rank_loss(raw, iou, mask, gamma=10.0))


def test_raw_normalised_gradient_flows_through_scores_only():
    s, raw, iou, mask = _batch(1)
    s = s.clone().requires_grad_(True)
    raw = raw.clone().requires_grad_(True)
    L.rank_loss(s, iou, mask, gamma=10.0, form="raw-normalised", raw_scores=raw).backward()
    assert s.grad is not None and float(s.grad.abs().sum()) > 0
    assert raw.grad is None


def test_bad_forms_refused():
    s, raw, iou, mask = _batch()
    with pytest.raises(ValueError, match="`--loss` must be one of paper, raw-normalised"):
        L.rank_loss(s, iou, mask, gamma=1.0, form="lambda")
    with pytest.raises(ValueError, match="needs `raw_scores`"):
        L.rank_loss(s, iou, mask, gamma=1.0, form="raw-normalised")
    with pytest.raises(ValueError, match="`--loss` must be one of"):
        TrainConfig(loss="ndcg")
    assert TrainConfig(loss="raw-normalised").loss == "raw-normalised"


def test_cli_loss_option_recorded_and_changes_training(tmp_path):
    import json

    import numpy as np
    from safetensors.torch import load_file

    from qmsr_oracle.cli import main
    from qmsr_oracle.oracle import distillation_targets
    from qmsr_oracle.targets import write_targets
    from tests.cachegen import build_arrays, write_h5_cache

    cache = write_h5_cache(tmp_path / "c.h5", build_arrays(np.random.default_rng(3), n_images=24, K=2, dim=8,
                                                           samples_per_image=3))
    t = write_targets(distillation_targets(cache, space="single", split="train"), tmp_path / "t.h5")
    w = {}
    for loss in ("paper", "raw-normalised"):
        out = tmp_path / loss
        assert main(["train", "--cache", str(cache), "--targets", str(t), "--out", str(out), "--epochs", "1",
                     "--loss", loss, "--quiet"]) == 0
        assert json.loads((out / "config.json").read_text())["training"]["loss"] == loss
        w[loss] = load_file(str(out / "router.safetensors"))
    assert not all(bool((w["paper"][k] == w["raw-normalised"][k]).all()) for k in w["paper"])


def test_cli_gamma_option_recorded_changes_training_and_refuses_bad_values(tmp_path, capsys):
    import json

    import numpy as np
    from safetensors.torch import load_file

    from qmsr_oracle.cli import main
    from qmsr_oracle.oracle import distillation_targets
    from qmsr_oracle.router import DEFAULT_GAMMA
    from qmsr_oracle.targets import write_targets
    from tests.cachegen import build_arrays, write_h5_cache

    cache = write_h5_cache(tmp_path / "c.h5", build_arrays(np.random.default_rng(3), n_images=24, K=2, dim=8,
                                                           samples_per_image=3))
    t = write_targets(distillation_targets(cache, space="single", split="train"), tmp_path / "t.h5")
    base = ["train", "--cache", str(cache), "--targets", str(t), "--epochs", "1", "--quiet"]
    w = {}
    assert DEFAULT_GAMMA == 10.0
    for name, extra in (("default", []), ("g10", ["--gamma", "10"]), ("g100", ["--gamma", "100"])):
        out = tmp_path / name
        assert main(base + ["--out", str(out)] + extra) == 0
        gamma = json.loads((out / "config.json").read_text())["training"]["gamma"]
        assert gamma == (100.0 if name == "g100" else 10.0)
        w[name] = load_file(str(out / "router.safetensors"))
    # the default is gamma 10 bit for bit; gamma 100 (the default before) trains other weights
    assert all(bool((w["default"][k] == w["g10"][k]).all()) for k in w["default"])
    assert not all(bool((w["default"][k] == w["g100"][k]).all()) for k in w["default"])
    for bad in ("0", "-1", "nan", "inf", "x"):
        with pytest.raises(SystemExit) as e:
            main(base + ["--out", str(tmp_path / "bad"), "--gamma", bad])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "`--gamma` must be a finite number > 0" in err and "Traceback" not in err
    assert not (tmp_path / "bad").exists()
