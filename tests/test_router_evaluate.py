"""``evaluate`` says what it compares (issue 19 §4): rows of the requested split, baselines and oracle over
the router's experts, paired standard errors, non-finite weights refused, the weights file's permissions."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from qmsr_oracle import load_stats, metrics, parse_space, solve_space
from qmsr_oracle.cli import main
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.router import TrainConfig, evaluate_router, load_router, save_router, train_router
from qmsr_oracle.router.data import load_split
from qmsr_oracle.router.evaluate import PAIRED_KEYS, paired_difference
from qmsr_oracle.router.train import routed_scores
from qmsr_oracle.targets import write_targets
from tests.cachegen import build_arrays, write_h5_cache

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Three experts in the cache; the router routes two of them (E0, E2)."""
    d = tmp_path_factory.mktemp("evaluate")
    rng = np.random.default_rng(4)
    a = build_arrays(rng, n_images=45, K=3, dim=16, n_queries=6, samples_per_image=3, text_align=0.8)
    cache = write_h5_cache(d / "c.h5", a)
    t = write_targets(distillation_targets(cache, space="single", split="train", experts=["E0", "E2"]), d / "t.h5")
    res = train_router(cache, t, config=TrainConfig(epochs=2, hidden=16, perspectives=4), log=None)
    save_router(res.router, res.meta, d / "router")
    return d, cache, d / "router"


def _separate_rows(cache, router_dir, split, experts):
    """Every Table 1 row of ``split`` computed apart from ``evaluate_router``."""
    st = load_stats(cache)
    router = load_router(router_dir)
    samples = st.select(split)
    cols = np.array([0] + [st.experts.index(e) + 1 for e in router.meta["experts"]])
    data = load_split(st, samples, cols=cols, cache_path=cache)
    s, iou, _, _ = routed_scores(router, data, float(router.meta["tau_rho"]))
    rows = {"router": metrics.evaluate(s, iou, data.pair_offsets)}
    for name in ["raw", "uniform"] + [f"fixed:{e}" for e in experts]:
        rows[name] = solve_space(st, parse_space(name, st.experts, experts=experts), split=split).summary
    rows["oracle"] = solve_space(st, parse_space("unrestricted", st.experts, experts=experts), split=split).summary
    return rows


@pytest.mark.parametrize("split", ["val", "train", "all", "test"])
def test_every_row_is_of_the_split_and_of_the_routers_experts(world, split):
    _, cache, rdir = world
    ev = evaluate_router(cache, load_router(rdir), split=split)
    sep = _separate_rows(cache, rdir, split, ["E0", "E2"])
    assert ev.split == split and ev.n_samples == load_stats(cache).select(split).size
    assert ev.rows["router"] == dict(sep["router"].metrics)
    assert ev.rows["raw"] == dict(sep["raw"].metrics)
    assert ev.rows["uniform"] == dict(sep["uniform"].metrics)
    assert ev.rows["oracle"] == dict(sep["oracle"].metrics)
    best = ev.rows["best_fixed"]["name"]
    assert best in ("E0", "E2")
    assert {k: v for k, v in ev.rows["best_fixed"].items() if k != "name"} == dict(sep[f"fixed:{best}"].metrics)
    other = "E2" if best == "E0" else "E0"
    assert sep[f"fixed:{best}"].metrics["ndcg@10"] >= sep[f"fixed:{other}"].metrics["ndcg@10"]
    assert ev.restricted and ev.baseline_experts == ("E0", "E2")
    # the unrestricted rows (all three experts) differ: the restriction is not a no-op here
    st = load_stats(cache)
    full = solve_space(st, parse_space("uniform", st.experts), split=split).summary.metrics["ndcg@10"]
    assert full != ev.rows["uniform"]["ndcg@10"]
    # paired differences: the per-sample means of the differences, with their SE
    for key, base in (("router-raw", sep["raw"]), ("router-uniform", sep["uniform"]),
                      ("router-best_fixed", sep[f"fixed:{best}"])):
        want = paired_difference(sep["router"].per_sample["ndcg@10"], base.per_sample["ndcg@10"])
        assert ev.paired[key] == want
        assert math.isclose(want["mean"], ev.rows["router"]["ndcg@10"] - base.metrics["ndcg@10"], abs_tol=1e-12)


def test_paired_difference_by_hand():
    a = np.array([0.2, 0.6, 0.9, np.nan, 0.5])
    b = np.array([0.1, 0.6, 0.3, 0.4, np.nan])
    d = np.array([0.1, 0.0, 0.6])
    got = paired_difference(a, b)
    assert got["n"] == 3 and math.isclose(got["mean"], d.mean())
    assert math.isclose(got["se"], math.sqrt(((d - d.mean()) ** 2).sum() / 2) / math.sqrt(3))
    one = paired_difference(np.array([0.3]), np.array([0.1]))
    assert one["n"] == 1 and math.isnan(one["se"])
    assert paired_difference(np.array([np.nan]), np.array([0.1]))["n"] == 0
    assert paired_difference(a, a)["se"] == 0.0


def test_cli_says_restricted_and_json_holds_paired(world, capsys):
    _, cache, rdir = world
    assert main(["evaluate", "--cache", str(cache), "--router", str(rdir), "--split", "val", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.count("use the router's 2 experts only (E0, E2)") == 1
    assert "router - baseline, NDCG@10 (mean +- paired SE" in out
    assert main(["evaluate", "--cache", str(cache), "--router", str(rdir), "--split", "val", "--json", "--quiet"]) == 0
    cap = capsys.readouterr()
    obj = json.loads(cap.out)
    assert set(obj["paired"]) == set(PAIRED_KEYS) and obj["restricted"] is True
    assert obj["baseline_experts"] == ["E0", "E2"]
    assert cap.err.strip().count("\n") == 0 and "experts only" in cap.err


def test_not_restricted_when_the_router_routes_every_expert(tmp_path):
    rng = np.random.default_rng(5)
    cache = write_h5_cache(tmp_path / "c.h5", build_arrays(rng, n_images=24, K=2, dim=8, samples_per_image=3))
    t = write_targets(distillation_targets(cache, space="single", split="train"), tmp_path / "t.h5")
    res = train_router(cache, t, config=TrainConfig(epochs=1, hidden=8, perspectives=2), log=None)
    ev = evaluate_router(cache, res.router, split="val")
    assert not ev.restricted and ev.baseline_experts == ("E0", "E1")
    from qmsr_oracle.router.evaluate import format_table
    assert "experts only" not in format_table(ev)


def test_non_finite_weights_one_line_naming_the_file(world, tmp_path, capsys):
    d, cache, rdir = world
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text((rdir / "config.json").read_text())
    tensors = load_file(str(rdir / "router.safetensors"))
    name = sorted(tensors)[0]
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = float("nan")
    save_file(tensors, str(bad / "router.safetensors"))
    with pytest.raises(ValueError, match="the weights are not finite") as exc:
        load_router(bad)
    assert str(bad / "router.safetensors") in str(exc.value) and name in str(exc.value)
    assert main(["evaluate", "--cache", str(cache), "--router", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "not finite" in err and "Traceback" not in err
    tensors[name].view(-1)[0] = float("inf")
    save_file(tensors, str(bad / "router.safetensors"))
    with pytest.raises(ValueError, match="not finite"):
        load_router(bad)


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_weights_written_with_the_users_umask(world, tmp_path, umask):
    _, _, rdir = world
    router = load_router(rdir)
    old = os.umask(umask)
    try:
        out = save_router(router, router.meta, tmp_path / f"r{umask:o}")
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    for name in ("router.safetensors", "config.json"):
        assert stat.S_IMODE((out / name).stat().st_mode) == want, name
    again = load_router(out)
    assert all(torch.equal(a, b) for a, b in zip(router.state_dict().values(), again.state_dict().values()))
