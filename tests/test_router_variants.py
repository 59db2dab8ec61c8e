"""Router variants (issue 11 §1-2): ``--no-soft-rank``, the shared and analysis routers, unseen categories."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from qmsr_oracle import synth
from qmsr_oracle.cli import main
from qmsr_oracle.synth.presets import cells
from qmsr_oracle.router import TrainConfig, load_router, train_router
from qmsr_oracle.router.data import batch, load_split
from qmsr_oracle.router.train import _soft_state, step_losses
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.targets import read_targets, write_targets
from tests.test_router_train import FAST, PRESET

torch.set_num_threads(1)

# sha256 of the state dict (sorted keys, raw bytes) of the router that main's code (commit cb0f11f, before
# the variants existed) trains with `_train(cache, targets)` below at gamma 100 (that code's only scale);
# torch 2.13.0+cpu, one thread
MAIN_WEIGHTS_SHA256 = "67e78ccc3b9eaf9fb83ede2ca5402ab4caaa808c309dcba80ef669b6c714f548"
# the same at today's default scale, gamma 10, recorded when the default moved from 100 to 10
DEFAULT_WEIGHTS_SHA256 = "c0f91252b6d65c03a4114a17877c813dd4d303f7989bec2e9a0e8a75af701aa1"
MAIN_TORCH = "2.13.0+cpu"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("variants")
    # generator version 1: the data the reference weights were trained on
    cache = synth.generate(PRESET, seed=0, out=d / "cache.h5", generator_version=1)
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
    """The router (variant mask, soft rank on) at gamma 100 has the very weights main's code trained before,
    and the default (gamma 10) the weights recorded when the default moved."""
    if torch.__version__ != MAIN_TORCH:
        pytest.skip(f"reference weights recorded with torch {MAIN_TORCH}; this is {torch.__version__}")
    _, cache, targets = data
    assert _sha(_train(cache, targets, gamma=100.0).router) == MAIN_WEIGHTS_SHA256
    assert _sha(_train(cache, targets).router) == DEFAULT_WEIGHTS_SHA256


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


# ---------------------------------------------------------------------------
# the variants' shapes, masking, routing
# ---------------------------------------------------------------------------

F32_ORDER_TOL = 1e-5       # float32 rows reduced in another order (padding, permutation): ~100 ulps


def _router(variant, D=12, K=3, seed=0):
    from qmsr_oracle.router import Router, RouterConfig

    torch.manual_seed(seed)
    return Router(RouterConfig(dim=D, experts=tuple(f"E{i}" for i in range(K)), hidden=16, perspectives=4,
                               variant=variant)).eval()


def _inputs(B=3, C=6, D=12, seed=1):
    g = torch.Generator().manual_seed(seed)
    raw, text = torch.randn(B, C, D, generator=g), torch.randn(B, D, generator=g)
    mask = torch.ones(B, C, dtype=torch.bool)
    mask[0, 4:] = False
    mask[2, 1:] = False
    return raw, text, mask


@pytest.mark.parametrize("variant", ["mask", "shared", "analysis"])
def test_variant_shapes_padding_and_routing(variant):
    r = _router(variant)
    raw, text, mask = _inputs()
    with torch.no_grad():
        out = r(raw, text, mask)
    assert out.p.shape == (3, 6, 3) and out.rho.shape == (3, 6)
    for t in (out.z, out.p, out.dz):
        assert bool((t[~mask] == 0).all())
    q, rho = r.routing({"raw": raw, "text": text, "mask": mask})
    assert q.shape == (3, 6, 3) and rho.shape == (3, 6)
    assert bool((q[~mask] == 0).all()) and bool((rho[~mask] == 0).all())
    torch.testing.assert_close(q[mask].sum(-1), torch.ones(int(mask.sum())), atol=1e-6, rtol=0)
    assert bool((q >= 0).all()) and bool(((rho[mask] > 0) & (rho[mask] < 1)).all())
    if variant == "analysis":
        torch.testing.assert_close(q, out.p)                          # soft, no Top-1
        assert bool((q[mask].amax(-1) < 1).all())
    else:
        assert set(q[mask].unique().tolist()) <= {0.0, 1.0}          # one-hot of argmax p
        assert torch.equal(q[mask].argmax(-1), out.p[mask].argmax(-1))
    # the Raw fallback: tau above every strength zeroes rho; tau 0 keeps it
    assert bool((r.routing({"raw": raw, "text": text, "mask": mask}, tau_rho=1.0)[1] == 0).all())
    r.meta = {"tau_rho": float(out.rho[mask].median())}
    _, rho_m = r.routing({"raw": raw, "text": text, "mask": mask})
    keep = out.rho >= r.meta["tau_rho"]
    assert torch.equal(rho_m, torch.where(keep, out.rho, torch.zeros_like(out.rho)))
    # garbage padding (NaN, huge) and extra padded columns change no valid output
    raw2 = torch.cat([raw, torch.full((3, 2, 12), float("nan"))], dim=1)
    raw2[0, 4:6] = 1e30
    mask2 = torch.cat([mask, torch.zeros(3, 2, dtype=torch.bool)], dim=1)
    q2, rho2 = r.routing({"raw": raw2, "text": text, "mask": mask2}, tau_rho=0.0)
    q0, rho0 = r.routing({"raw": raw, "text": text, "mask": mask}, tau_rho=0.0)
    torch.testing.assert_close(q2[:, :6][mask], q0[mask], atol=F32_ORDER_TOL, rtol=0)
    torch.testing.assert_close(rho2[:, :6][mask], rho0[mask], atol=F32_ORDER_TOL, rtol=0)
    assert bool(torch.isfinite(q2).all()) and bool(torch.isfinite(rho2).all())
    # a sample alone gives what it gives in a batch
    q1, rho1 = r.routing({"raw": raw[1:2], "text": text[1:2], "mask": mask[1:2]}, tau_rho=0.0)
    torch.testing.assert_close(rho1[0], rho0[1], atol=F32_ORDER_TOL, rtol=0)


def test_shared_one_expert_and_rho_per_sample():
    r = _router("shared")
    raw, text, mask = _inputs()
    out = r(raw, text, mask)
    for b in range(3):
        m = mask[b]
        assert bool((out.z[b, m] == out.z[b, m][0]).all()) and bool((out.rho[b, m] == out.rho[b, m][0]).all())
    q, _ = r.routing({"raw": raw, "text": text, "mask": mask}, tau_rho=0.0)
    for b in range(3):
        assert bool((q[b, mask[b]] == q[b, mask[b]][0]).all())
    # the shared state is pooled: invariant to the candidates' order, but every candidate counts
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    full = torch.ones_like(mask)
    o1, o2 = r(raw, text, full), r(raw[:, perm], text, full)
    torch.testing.assert_close(o2.rho, o1.rho, atol=F32_ORDER_TOL, rtol=0)
    raw3 = raw.clone()
    raw3[1, 5] = torch.randn(12)
    assert not torch.allclose(r(raw3, text, full).rho[1], o1.rho[1])
    # the mask router, same weights, routes candidates of one sample differently
    rm = _router("mask")
    assert set(rm.state_dict()) == set(r.state_dict())
    om = rm(raw, text, full)
    assert not torch.allclose(om.rho[1], om.rho[1, 0].expand(6))


def test_mixing_is_ste_for_hard_variants_and_p_for_analysis():
    from qmsr_oracle.router.scoring import fused_scores

    g = np.random.default_rng(0)
    V = g.normal(size=(3, 6, 4, 12)) + g.normal(size=(3, 6, 1, 12))
    V /= np.linalg.norm(V, axis=-1, keepdims=True)
    T = g.normal(size=(3, 12))
    T /= np.linalg.norm(T, axis=-1, keepdims=True)
    G = torch.from_numpy(np.einsum("bcid,bcjd->bcij", V, V)).float()
    a = torch.from_numpy(np.einsum("bcid,bd->bci", V, T)).float()
    raw, text, mask = torch.from_numpy(V[:, :, 0]).float(), torch.from_numpy(T).float(), torch.ones(3, 6, dtype=torch.bool)
    grads = {}
    for variant in ("mask", "analysis"):
        r = _router(variant).train()
        out = r(raw, text, mask)
        mix = r.mixing(out)
        if variant == "analysis":
            assert torch.equal(mix, out.p)
        else:
            assert set(mix.detach().unique().tolist()) <= {0.0, 1.0}
        s = fused_scores(G, a, out.rho, mix)
        s.sum().backward()
        grads[variant] = r.f_dz.weight.grad.clone()
        assert float(grads[variant].abs().sum()) > 0              # the gradient reaches the logits either way
    assert not torch.allclose(grads["mask"], grads["analysis"])


# ---------------------------------------------------------------------------
# training, saving and evaluating the variants end to end
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def unrestricted(data):
    d, cache, _ = data
    return write_targets(distillation_targets(cache, space="unrestricted", split="train"), d / "train-unr.h5")


def _direct_scores(cache, samples, q, rho):
    """cos((1 - rho) R + rho sum_e q_e E_e, T) from the cache's D-dimensional unit features, float64."""
    import h5py

    with h5py.File(cache, "r") as f:
        img, qry = f["samples/image"][()], f["samples/query"][()]
        coff, ioff = f["images/candidate_offsets"][()], f["samples/iou_offsets"][()]
        R, E = f["candidates/raw"][()].astype(np.float64), f["candidates/experts"][()].astype(np.float64)
        T, iou_all = f["queries/text"][()].astype(np.float64), f["samples/iou"][()]
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    out, iou, offsets, p = [], [], [0], 0
    for s in samples:
        c0, c1 = coff[img[s]], coff[img[s] + 1]
        n = c1 - c0
        F = (1 - rho[p:p + n, None]) * unit(R[c0:c1]) + rho[p:p + n, None] * np.einsum(
            "ce,ced->cd", q[p:p + n], unit(E[c0:c1]))
        out.append(unit(F) @ unit(T[qry[s]]))
        iou.append(iou_all[ioff[s]:ioff[s + 1]])
        offsets.append(offsets[-1] + n)
        p += n
    return np.concatenate(out), np.concatenate(iou), np.array(offsets)


def test_analysis_router_scores_equal_the_fused_features(data, unrestricted):
    """Trained on unrestricted (soft) targets; its evaluated scores are the cosines of the fused D-dim features."""
    from qmsr_oracle import load_stats, metrics
    from qmsr_oracle.router.train import action_scores, route_pairs

    _, cache, _ = data
    tg = read_targets(unrestricted)
    on = tg.rho > 0
    assert np.any(tg.q[on].max(axis=1) < 1 - 1e-6)        # the targets really mix experts
    res = _train(cache, unrestricted, variant="analysis")
    router = res.router
    assert router.config.variant == "analysis" and res.meta["variant"] == "analysis"
    stats = load_stats(cache)
    test = stats.select("test")
    sp = load_split(stats, test, cols=np.arange(len(stats.experts) + 1), cache_path=cache)
    q, rho = route_pairs(router, sp, tau_rho=0.0)
    assert np.all(q >= 0) and np.allclose(q.sum(1), 1.0, atol=1e-6, rtol=0)
    assert np.any(q.max(axis=1) < 0.999)                   # soft, no Top-1
    for tau in (0.0, float(np.median(rho))):
        s, iou = action_scores(sp, q, rho, tau)
        ref, iou_ref, off = _direct_scores(cache, test, q, np.where(rho < tau, 0.0, rho))
        np.testing.assert_allclose(s, ref, rtol=0, atol=1e-12)
        assert np.array_equal(iou, iou_ref)
    # evaluate reports exactly the metrics of the direct scores at the calibrated tau_rho
    ev = evaluate_router_cached(cache, router)
    tau = float(res.meta["tau_rho"])
    ref, iou_ref, off = _direct_scores(cache, test, q, np.where(rho < tau, 0.0, rho))
    direct = metrics.evaluate(ref, iou_ref, off).metrics
    assert ev.variant == "analysis"
    for k, v in direct.items():
        assert ev.rows["router"][k] == pytest.approx(v, abs=1e-12)


def evaluate_router_cached(cache, router, **kw):
    from qmsr_oracle.router import evaluate_router

    return evaluate_router(cache, router, **kw)


@pytest.mark.parametrize("variant", ["shared", "analysis"])
def test_variant_cli_round_trip_and_evaluate(data, tmp_path, capsys, variant):
    _, cache, targets = data
    out = tmp_path / variant
    rc = main(["train", "--cache", str(cache), "--targets", str(targets), "--out", str(out), "--epochs", "1",
               "--variant", variant, "--quiet"])
    assert rc == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["architecture"]["variant"] == variant and cfg["variant"] == variant
    back = load_router(out)
    assert back.config.variant == variant
    # the same seed in the library gives the same weights as the command line
    lib = train_router(cache, targets, config=TrainConfig(epochs=1, variant=variant), log=None).router
    assert _sha(lib) == _sha(back)
    capsys.readouterr()
    rc = main(["evaluate", "--cache", str(cache), "--router", str(out), "--json", "--quiet"])
    obj = json.loads(capsys.readouterr().out)
    keys = {"ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3"}
    assert rc == 0 and obj["variant"] == variant
    assert all(set(obj[k]) == keys for k in ("router", "raw", "uniform")) and set(obj["best_fixed"]) == keys | {"name"}
    ev = evaluate_router_cached(cache, back)
    assert obj["router"] == pytest.approx(ev.rows["router"])


def test_mask_config_without_variant_loads_as_mask(data, tmp_path):
    """Router folders written before the variants existed (no `variant` key) load as the mask router."""
    from qmsr_oracle.router import save_router

    _, cache, targets = data
    res = _train(cache, targets, epochs=1)
    out = save_router(res.router, res.meta, tmp_path / "old")
    cfg = json.loads((out / "config.json").read_text())
    del cfg["architecture"]["variant"]
    (out / "config.json").write_text(json.dumps(cfg))
    back = load_router(out)
    assert back.config.variant == "mask" and _sha(back) == _sha(res.router)
    cfg["architecture"]["variant"] = "bogus"
    (out / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="invalid `architecture`"):
        load_router(out)


# ---------------------------------------------------------------------------
# unseen categories (paper Table 2)
# ---------------------------------------------------------------------------

_CAT_CELLS = cells({
    "train": {"COU": (6, 2), "TrashCan": (4, 0), "UIIS10K": (6, 2), "USIS10K": (6, 2)},
    "val": {"COU": (3, 1), "UIIS10K": (3, 1), "USIS10K": (3, 1)},
    "test": {"COU": (5, 2), "UIIS10K": (5, 2), "USIS10K": (4, 2)},
})
CAT = synth.Preset("router-cat-test", 32, "float32", _CAT_CELLS, "category-disjoint router tests")


@pytest.fixture(scope="module")
def cat(tmp_path_factory):
    d = tmp_path_factory.mktemp("cat")
    disjoint = synth.generate(CAT, seed=0, split_mode="category-disjoint", out=d / "disjoint.h5")
    mixed = synth.generate(CAT, seed=0, out=d / "random.h5")
    t_dis = write_targets(distillation_targets(disjoint, space="single", split="train"), d / "t-disjoint.h5")
    t_mix = write_targets(distillation_targets(mixed, space="single", split="train"), d / "t-random.h5")
    return d, disjoint, mixed, t_dis, t_mix


def _labels(cache):
    import h5py

    with h5py.File(cache, "r") as f:
        lab = np.array([x.decode() if isinstance(x, bytes) else x for x in f["queries/label"][()]])
        split = np.array([x.decode() if isinstance(x, bytes) else x for x in f["samples/split"][()]])
        return lab[f["samples/query"][()]], split


def _one_line_error(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_category_disjoint_training_refuses_held_out_labels(cat, tmp_path, capsys):
    _, disjoint, mixed, t_dis, t_mix = cat
    lab, split = _labels(mixed)
    assert np.isin(lab[split == "train"], synth.HELD_OUT).any()      # the random split trains on them
    out = tmp_path / "r"
    err = _one_line_error(capsys, ["train", "--cache", str(mixed), "--targets", str(t_mix), "--out", str(out),
                                   "--category-disjoint", "--quiet"])
    assert err.startswith("qmsr-oracle: error: `--targets` row ") and "has the held-out label `" in err
    assert not out.exists()
    # the category-disjoint cache's train targets pass, and the router records that it saw none
    ok = train_router(disjoint, t_dis, config=_cfg(epochs=1, category_disjoint=True), log=None)
    assert ok.meta["targets"]["n_held_out"] == 0
    leaky = train_router(mixed, t_mix, config=_cfg(epochs=1), log=None)
    n = int(np.isin(lab[np.asarray(read_targets(t_mix).index)], synth.HELD_OUT).sum())
    assert leaky.meta["targets"]["n_held_out"] == n > 0
    # ...and a router that saw held-out labels gets no unseen-category numbers
    with pytest.raises(ValueError, match=f"trained on {n} samples with a held-out label"):
        evaluate_router_cached(disjoint, leaky.router, by_category=True)


def test_by_category_split_refuses_other_caches(cat, data, tmp_path, capsys):
    _, disjoint, mixed, t_dis, _ = cat
    res = train_router(disjoint, t_dis, config=_cfg(epochs=1), log=None)
    from qmsr_oracle.router import save_router

    rdir = save_router(res.router, res.meta, tmp_path / "r")
    err = _one_line_error(capsys, ["evaluate", "--cache", str(mixed), "--router", str(rdir), "--by-category-split",
                                   "--quiet"])
    assert "is not category-disjoint" in err and "train/val samples carry a held-out label" in err
    err = _one_line_error(capsys, ["evaluate", "--cache", str(data[1]), "--router", str(rdir), "--by-category-split",
                                   "--quiet"])
    assert "is not category-disjoint: no test sample has a held-out label" in err
    err = _one_line_error(capsys, ["evaluate", "--cache", str(disjoint), "--router", str(rdir), "--by-category-split",
                                   "--split", "val", "--quiet"])
    assert "`--by-category-split` reports the test split" in err


def test_by_category_split_against_a_direct_computation(cat, tmp_path, capsys):
    from qmsr_oracle import load_stats, metrics
    from qmsr_oracle.oracle import solve_space
    from qmsr_oracle.router import save_router
    from qmsr_oracle.router.train import route_pairs
    from qmsr_oracle.spaces import parse_space

    _, disjoint, _, t_dis, _ = cat
    res = train_router(disjoint, t_dis, config=_cfg(epochs=2, category_disjoint=True), log=None)
    router = res.router
    router.meta = dict(res.meta, tau_rho=0.0)      # every candidate routed: the expert mix matters below
    ev = evaluate_router_cached(disjoint, router, by_category=True)
    lab, split = _labels(disjoint)
    unseen_all = np.isin(lab, synth.HELD_OUT)
    assert not unseen_all[split != "test"].any()
    stats = load_stats(disjoint)
    K = len(stats.experts)
    val = np.flatnonzero(split == "val")
    # best fixed on seen val: the expert feature's own cosine, direct
    on_val = {}
    for e, name in enumerate(stats.experts):
        q = np.zeros((int(stats.iou_offsets[val + 1].sum() - stats.iou_offsets[val].sum()), K))
        q[:, e] = 1.0
        s, iou, off = _direct_scores(disjoint, val, q, np.ones(q.shape[0]))
        on_val[name] = metrics.evaluate(s, iou, off).metrics["ndcg@10"]
    best = max(on_val, key=lambda n: (on_val[n], n))
    assert ev.by_category["seen"]["best_fixed"]["name"] == ev.by_category["unseen"]["best_fixed"]["name"] == best
    for part_name, part in (("seen", ~unseen_all), ("unseen", unseen_all)):
        rows = np.flatnonzero(part & (split == "test"))
        got = ev.by_category[part_name]
        assert got["n_samples"] == rows.size > 0
        sp = load_split(stats, rows, cols=np.arange(K + 1), cache_path=disjoint)
        q, rho = route_pairs(router, sp)
        n = q.shape[0]
        checks = {"router": (q, rho), "raw": (np.zeros((n, K)), np.zeros(n))}
        bq = np.zeros((n, K))
        bq[:, stats.experts.index(best)] = 1.0
        checks["best_fixed"] = (bq, np.ones(n))
        for key, (qq, rr) in checks.items():
            s, iou, off = _direct_scores(disjoint, rows, qq, rr)
            m = metrics.evaluate(s, iou, off)
            assert got["n_scored"] == m.n_scored
            for k, v in m.metrics.items():
                assert got[key][k] == pytest.approx(v, abs=1e-9), (part_name, key, k)
        for key, space in (("oracle", "unrestricted"), ("uniform", "uniform")):
            ref = solve_space(stats, parse_space(space, stats.experts), samples=rows).summary.metrics
            assert got[key] == pytest.approx(ref, abs=1e-12)
        r_, w_, o_ = (got[k]["ndcg@10"] for k in ("router", "raw", "oracle"))
        assert got["oracle_gain_share"] == pytest.approx((r_ - w_) / (o_ - w_))
    # the command line: --json adds seen/unseen with the Table 1 keys, the same numbers
    rdir = save_router(router, router.meta, tmp_path / "r")
    capsys.readouterr()
    rc = main(["evaluate", "--cache", str(disjoint), "--router", str(rdir), "--by-category-split", "--json", "--quiet"])
    obj = json.loads(capsys.readouterr().out)
    assert rc == 0
    keys = {"ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3"}
    for part in ("seen", "unseen"):
        for k in ("router", "raw", "uniform", "oracle"):
            assert set(obj[part][k]) == keys and obj[part][k] == pytest.approx(ev.by_category[part][k])
        assert set(obj[part]["best_fixed"]) == keys | {"name"}
    assert obj["router"] == pytest.approx(ev.rows["router"])            # Table 1 keys unchanged
    rc = main(["evaluate", "--cache", str(disjoint), "--router", str(rdir), "--by-category-split", "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0 and "Table 2, unseen categories" in text and "unseen-test:" in text and "seen-test:" in text


def test_evaluation_json_round_trip(cat):
    """`evaluate --json` rebuilds the evaluation it printed (the Table 2 report files are made that way)."""
    from qmsr_oracle._util.jsonutil import clean_json
    from qmsr_oracle.router.evaluate import RouterEvaluation, format_table

    _, disjoint, _, t_dis, _ = cat
    res = train_router(disjoint, t_dis, config=_cfg(epochs=1, variant="shared"), log=None)
    ev = evaluate_router_cached(disjoint, res.router, by_category=True)
    obj = json.loads(json.dumps(clean_json(ev.as_json())))
    back = RouterEvaluation.from_json(obj)
    assert json.loads(json.dumps(clean_json(back.as_json()))) == obj
    assert format_table(back) == format_table(ev) and "variant shared" in format_table(ev)
