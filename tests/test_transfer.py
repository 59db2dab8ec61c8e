"""Routing transfer (issue 11 §3, paper Table 3): ``qmsr_oracle.router.transfer`` and ``analyze transfer``.

References are independent of the kernel: scores re-computed from the
D-dimensional features (fused vector, cosine by numpy), ranks by Python's
``sorted`` with the (-score, index) key, the bootstrap re-drawn in a loop.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from qmsr_oracle import load_stats
from qmsr_oracle.router.transfer import (PARTS, cross_mask_events, cross_query_events, grouped_bootstrap,
                                         routing_transfer, stable_ranks, target_candidates, transfer_events)
from qmsr_oracle.cli import main
from tests.cachegen import build_arrays, write_h5_cache


# ----------------------------------------------------------------------------
# targets


@pytest.mark.parametrize("iou, expected", [
    ([0.0, 0.9, 0.5, 0.7, 0.0], [1]),             # positives .9 .5 .7: median .7, only .9 above
    ([0.0, 0.6], []),                              # one positive: nothing above its median
    ([0.4, 0.4, 0.4], []),                         # every positive tied at the median
    ([0.2, 0.8], [1]),                             # two positives: median .5, the better one
    ([0.1, 0.3, 0.3, 0.9], [3]),                   # median (.3 + .3) / 2: the tied .3 are not above
    ([0.0, 0.0], []),                              # no positive
    ([0.5, 0.1, 0.5, 0.2], [0, 2]),                # median (.2 + .5) / 2 = .35: both tied .5 are above
    ([], []),                                      # no candidate
])
def test_target_rule(iou, expected):
    assert target_candidates(np.array(iou)).tolist() == expected


def test_stable_ranks_tie_break():
    assert stable_ranks(np.array([0.5, 0.5, 0.7, 0.5])).tolist() == [2, 3, 1, 4]
    assert stable_ranks(np.zeros(0)).tolist() == []


# ----------------------------------------------------------------------------
# a hand-built case with known ranks (K = 2, Raw and experts orthonormal: G = I)


def _hand_case():
    G = np.broadcast_to(np.eye(3), (3, 3, 3)).copy()
    a = np.array([[0.9, 0.0, 0.1],     # c0: rho 0 -> score 0.9
                  [0.5, 0.8, 0.0],     # c1: q (1, 0), rho .5 -> 0.65 / sqrt(.5) = 0.919
                  [0.7, 0.1, 0.6]])    # c2: q (0, 1), rho .2 -> 0.68 / sqrt(.68) = 0.825
    q = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    rho = np.array([0.0, 0.5, 0.2])
    iou = np.array([0.3, 0.9, 0.0])    # positives .3, .9: median .6, target c1
    return G, a, q, rho, iou


def test_cross_mask_hand_case_known_ranks():
    G, a, q, rho, iou = _hand_case()
    ev = cross_mask_events(G, a, q, rho, iou)
    # before: c1 (0.919) > c0 (0.9) > c2 (0.825): c1 is first
    assert ev.target.tolist() == [1, 1] and ev.rank_before.tolist() == [1, 1]
    # donor c0 (q (1,0), rho 0): rho -> score 0.5 (rank 3); q is c1's own -> unchanged; both -> 0.5
    # donor c2 (q (0,1), rho .2): rho -> (.4 + .16) / sqrt(.68) = 0.679 (rank 3);
    #   q -> .25 / sqrt(.5) = 0.354 (rank 3); both -> .4 / sqrt(.68) = 0.485 (rank 3)
    assert ev.delta["rho"].tolist() == [2, 2]
    assert ev.delta["q"].tolist() == [0, 2]
    assert ev.delta["rho+q"].tolist() == [2, 2]
    assert not any(ev.lost[p].any() for p in PARTS)     # three candidates: nobody leaves a top 10


def test_rank_tie_break_on_transfer():
    """A transferred score equal to another candidate's ranks after the lower index, before the higher."""
    G = np.broadcast_to(np.eye(2), (3, 2, 2)).copy()
    a = np.array([[0.6, 0.0], [0.6, 0.0], [0.0, 0.6]])
    q = np.ones((3, 1))
    rho = np.array([0.0, 0.0, 1.0])   # scores 0.6, 0.6, 0.6: ranks 1, 2, 3
    ev = transfer_events(G, a, q, rho, np.array([0, 2]), np.ones((2, 1)), np.array([0.0, 1.0]))
    # target 0 keeps 0.6 (rho 0 from the donor): rank 1 -> 1; target 2 keeps 0.6: rank 3 -> 3
    assert ev.rank_before.tolist() == [1, 3] and ev.delta["rho"].tolist() == [0, 0]
    ev = transfer_events(G, a, q, rho, np.array([2]), np.ones((1, 1)), np.array([0.0]))
    # target 2 at rho 0: score 0 -> still last
    assert ev.delta["rho"].tolist() == [0]


# ----------------------------------------------------------------------------
# against a direct computation from the D-dimensional features


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _direct_rank(R, E, T, q, rho, c):
    """Rank (1-based) of candidate c from the features: fused vectors, cosines, Python sort."""
    F = (1 - rho)[:, None] * _unit(R) + rho[:, None] * np.einsum("ck,ckd->cd", q, _unit(E))
    s = (F @ _unit(T)) / np.linalg.norm(F, axis=1)
    order = sorted(range(len(s)), key=lambda j: (-s[j], j))
    return order.index(c) + 1


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A cache of 6 images (3 queries each, C up to 15) plus a duplicate sample, and random routing."""
    rng = np.random.default_rng(1103)
    arr = build_arrays(rng, n_images=6, K=3, dim=10, n_queries=5, samples_per_image=3,
                       counts=rng.integers(9, 16, 6), split=False)
    # a duplicate sample: image 0 under the query of its first sample (same image, same query: never a donor)
    first = int(np.flatnonzero(arr["sample_image"] == 0)[0])
    i0, i1 = arr["iou_offsets"][first], arr["iou_offsets"][first + 1]
    arr["sample_image"] = np.append(arr["sample_image"], 0)
    arr["sample_query"] = np.append(arr["sample_query"], arr["sample_query"][first])
    arr["iou"] = np.concatenate([arr["iou"], arr["iou"][i0:i1][::-1]])
    arr["iou_offsets"] = np.append(arr["iou_offsets"], arr["iou_offsets"][-1] + (i1 - i0))
    path = write_h5_cache(tmp_path_factory.mktemp("transfer") / "cache.h5", arr)
    stats = load_stats(path)
    n_pairs = stats.iou.size
    q = rng.dirichlet(np.ones(3), size=n_pairs)
    rho = rng.random(n_pairs)
    return arr, stats, q, rho


def test_routing_transfer_against_direct_computation(world):
    arr, stats, q, rho = world
    samples = np.arange(stats.n_samples)
    res = routing_transfer(stats, samples, q, rho, n_boot=20, seed=0)
    rows, off = stats.pairs_of(samples)
    co = arr["candidate_offsets"]
    ref = {"cross_mask": [], "cross_query": []}     # (sample, target, part) -> delta, lost
    change = {"cross_mask": [], "cross_query": []}  # (|rho_d - rho_c|, total variation of q)
    for s in samples:
        img = arr["sample_image"][s]
        R, E = arr["raw"][co[img]:co[img + 1]], arr["expert_features"][co[img]:co[img + 1]]
        T = arr["text"][arr["sample_query"][s]]
        p0, p1 = off[s], off[s + 1]
        qs, rs, iou = q[p0:p1], rho[p0:p1], stats.iou[rows[p0:p1]]
        pos = np.sort(iou[iou > 0])
        targets = [c for c in range(iou.size) if pos.size and iou[c] > np.median(pos)]
        donors = {"cross_mask": [(qs[d], rs[d], d) for d in range(iou.size)],
                  "cross_query": []}
        for s2 in samples:
            if s2 != s and arr["sample_image"][s2] == img and arr["sample_query"][s2] != arr["sample_query"][s]:
                donors["cross_query"].append((q[off[s2]:off[s2 + 1]], rho[off[s2]:off[s2 + 1]], None))
        for c in targets:
            before = _direct_rank(R, E, T, qs, rs, c)
            for setting, ds in donors.items():
                for dq, dr, d in ds:
                    if setting == "cross_mask":
                        if d == c:
                            continue
                        dq, dr = dq, dr
                    else:
                        dq, dr = dq[c], dr[c]
                    change[setting].append((abs(dr - rs[c]), 0.5 * np.abs(dq - qs[c]).sum()))
                    for part in PARTS:
                        q2, r2 = qs.copy(), rs.copy()
                        if part in ("q", "rho+q"):
                            q2[c] = dq
                        if part in ("rho", "rho+q"):
                            r2[c] = dr
                        after = _direct_rank(R, E, T, q2, r2, c)
                        ref[setting].append((s, c, part, after - before, before <= 10 < after))
    for setting in ("cross_mask", "cross_query"):
        ev, es = res.events[setting], res.event_sample[setting]
        got = sorted((int(es[i]), int(ev.target[i]), part, int(ev.delta[part][i]), bool(ev.lost[part][i]))
                     for i in range(ev.n) for part in PARTS)
        assert got == sorted(ref[setting])
        n = len(ref[setting]) // 3
        assert res.settings[setting]["events"] == n > 0
        for part in PARTS:
            d = [r[3] for r in ref[setting] if r[2] == part]
            lost = [r[4] for r in ref[setting] if r[2] == part]
            assert res.settings[setting][part]["delta_rank"] == pytest.approx(sum(d) / n, rel=1e-15)
            assert res.settings[setting][part]["top10_loss"] == pytest.approx(sum(lost) / n, rel=1e-15)
        assert res.settings[setting]["mean_rho_change"] == pytest.approx(np.mean([c[0] for c in change[setting]]),
                                                                         rel=1e-12)
        assert res.settings[setting]["mean_q_change"] == pytest.approx(np.mean([c[1] for c in change[setting]]),
                                                                       rel=1e-12)
    # some events leave the top 10 and some do not (C up to 15): the loss column is exercised
    assert 0 < sum(r[4] for r in ref["cross_mask"]) < len(ref["cross_mask"])
    # groups: images with an event; the duplicate sample gives no cross-query event with its twin
    img = arr["sample_image"]
    assert res.settings["cross_mask"]["groups"] == np.unique(img[res.event_sample["cross_mask"]]).size
    dup = stats.n_samples - 1
    n_dup = int(np.sum(res.event_sample["cross_query"] == dup))
    other_queries = int(np.sum((img == 0) & (arr["sample_query"] != arr["sample_query"][dup])))
    assert other_queries == 2 and n_dup == 2 * target_candidates(stats.iou[rows[off[dup]:off[dup + 1]]]).size > 0


def test_identical_routing_transfers_nothing(world):
    """Every candidate with the same (q, rho): every transfer leaves every rank unchanged (bitwise scores)."""
    _, stats, q, rho = world
    q1 = np.broadcast_to(q[0], q.shape).copy()
    r1 = np.full_like(rho, rho[0])
    res = routing_transfer(stats, np.arange(stats.n_samples), q1, r1, n_boot=10, seed=0)
    for setting in ("cross_mask", "cross_query"):
        for part in PARTS:
            assert res.settings[setting][part]["delta_rank"] == 0.0
            assert res.settings[setting][part]["delta_rank_ci"] == [0.0, 0.0]
            assert res.settings[setting][part]["top10_loss"] == 0.0


def test_kernel_rejects_bad_routing():
    G, a, q, rho, iou = _hand_case()
    with pytest.raises(ValueError, match=re.escape("`rho` must lie in [0, 1]")):
        cross_mask_events(G, a, q, np.array([0.0, 1.5, 0.2]), iou)
    with pytest.raises(ValueError, match=re.escape("`q` must have shape (3, 2)")):
        cross_mask_events(G, a, q[:, :1], rho, iou)
    with pytest.raises(ValueError, match=re.escape("`q` must be finite")):
        cross_mask_events(G, a, np.where(q > 0, np.nan, q), rho, iou)
    with pytest.raises(ValueError, match=re.escape("the donor's routing must have the shapes")):
        cross_query_events(G, a, q, rho, iou, q[:2], rho[:2])


# ----------------------------------------------------------------------------
# the image-grouped bootstrap


def _ordinary_bootstrap(x, n_boot, seed):
    """Percentile interval of the event mean, events resampled (one per group), by a loop."""
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, x.size, size=(n_boot, x.size))
    means = [float(np.mean(x[d])) for d in draws]
    return np.quantile(means, [0.025, 0.975])


def test_bootstrap_one_event_per_image_is_the_ordinary_one(tmp_path):
    """C = 2 and one sample per image: one cross-mask event per image, so the grouped bootstrap is the plain one."""
    rng = np.random.default_rng(77)
    arr = build_arrays(rng, n_images=40, K=2, dim=8, n_queries=40, samples_per_image=1, counts=np.full(40, 2),
                       split=False, spread=1.5, text_align=0.0)
    arr["iou"] = np.tile(np.array([0.9, 0.3], dtype=np.float32), 40)   # target: the first candidate
    stats = load_stats(write_h5_cache(tmp_path / "c.h5", arr))
    q = rng.dirichlet(np.ones(2), size=80)
    rho = rng.random(80)
    res = routing_transfer(stats, np.arange(40), q, rho, n_boot=500, seed=11)
    cm = res.settings["cross_mask"]
    assert cm["events"] == 40 and cm["groups"] == 40
    order = np.argsort(stats.sample_image[res.event_sample["cross_mask"]], kind="stable")
    for part in PARTS:
        d = res.events["cross_mask"].delta[part][order]   # events in image order (the groups' sorted order)
        lost = res.events["cross_mask"].lost[part][order].astype(float)
        assert cm[part]["delta_rank_ci"] == _ordinary_bootstrap(d.astype(float), 500, 11).tolist()
        assert cm[part]["top10_loss_ci"] == _ordinary_bootstrap(lost, 500, 11).tolist()
    assert any(np.any(res.events["cross_mask"].delta[p] != 0) for p in PARTS)   # not a trivial case


def test_bootstrap_resamples_images_not_events():
    """Image A has 9 events of +4, images B and C one event of 0 each: drawing images differs from drawing events."""
    values = np.array([4] * 9 + [0, 0])
    groups = np.array([7] * 9 + [3, 5])
    ci = grouped_bootstrap(values[:, None], groups, n_boot=2000, seed=5)[0]
    # by hand: groups in sorted order 3, 5, 7 (sums 0, 0, 36; counts 1, 1, 9)
    rng = np.random.default_rng(5)
    draws = rng.integers(0, 3, size=(2000, 3))
    sums, counts = np.array([0, 0, 36]), np.array([1, 1, 9])
    means = [sums[d].sum() / counts[d].sum() for d in draws]
    assert ci.tolist() == np.quantile(means, [0.025, 0.975]).tolist()
    # the event bootstrap of the same 11 events gives another interval: a draw of 3 images can hold no A
    # (mean 0) with probability (2/3)^3, while 11 events drawn almost never miss every +4 one
    event = _ordinary_bootstrap(values.astype(float), 2000, 5)
    assert ci[0] == 0.0 and event[0] > 1.5
    assert not np.allclose(ci, event)


def test_bootstrap_deterministic_and_seeded():
    rng = np.random.default_rng(0)
    v = rng.integers(-3, 9, size=(50, 2))
    g = rng.integers(0, 12, size=50)
    a = grouped_bootstrap(v, g, n_boot=300, seed=4)
    assert np.array_equal(a, grouped_bootstrap(v, g, n_boot=300, seed=4))
    assert not np.array_equal(a, grouped_bootstrap(v, g, n_boot=300, seed=5))
    # relabelling the groups (same partition, same sorted order) changes nothing
    assert np.array_equal(a, grouped_bootstrap(v, g * 10 + 3, n_boot=300, seed=4))
    assert np.all(np.isnan(grouped_bootstrap(np.zeros((0, 2), int), np.zeros(0, int), n_boot=5)))
    with pytest.raises(TypeError, match="must be integers"):
        grouped_bootstrap(v.astype(float), g)
    with pytest.raises(ValueError, match=re.escape("`--bootstrap` must be a positive integer")):
        grouped_bootstrap(v, g, n_boot=0)


# ----------------------------------------------------------------------------
# the command (a tiny analysis router)


@pytest.fixture(scope="module")
def routers(tmp_path_factory):
    """(cache, analysis router, mask router) trained for one epoch on the router tests' preset."""
    import torch

    from qmsr_oracle import synth
    from qmsr_oracle.router import TrainConfig, save_router, train_router
    from qmsr_oracle.oracle import distillation_targets
    from qmsr_oracle.targets import write_targets
    from tests.test_router_train import FAST, PRESET

    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("transfer-cli")
    cache = synth.generate(PRESET, seed=0, out=d / "cache.h5")
    targets = write_targets(distillation_targets(cache, space="single", split="train"), d / "train.h5")
    out = {}
    for variant in ("analysis", "mask"):
        res = train_router(cache, targets, config=TrainConfig(epochs=1, patience=1, variant=variant, **FAST), log=None)
        out[variant] = save_router(res.router, res.meta, d / variant)
    return cache, out["analysis"], out["mask"]


CONTRACT = {"cross_mask", "cross_query"}
PART_KEYS = {"delta_rank", "delta_rank_ci", "top10_loss", "top10_loss_ci"}


def test_cli_json_contract_and_library(routers, capsys, tmp_path):
    from qmsr_oracle.router import load_router
    from qmsr_oracle.router.data import load_split
    from qmsr_oracle.router.train import route_pairs

    cache, analysis, _ = routers
    out = tmp_path / "rep"
    rc = main(["analyze", "transfer", "--cache", str(cache), "--router", str(analysis), "--split", "all",
               "--bootstrap", "200", "--seed", "3", "--json", "--out", str(out), "--quiet"])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    assert CONTRACT <= set(data)
    for setting in CONTRACT:
        s = data[setting]
        assert set(s) == {"rho", "q", "rho+q", "events", "groups", "mean_rho_change", "mean_q_change"}
        for part in PARTS:
            assert set(s[part]) == PART_KEYS
            lo, hi = s[part]["delta_rank_ci"]
            assert lo <= hi
        assert isinstance(s["events"], int) and isinstance(s["groups"], int)
    assert data["cross_mask"]["events"] > 0 and data["cross_query"]["events"] > 0
    assert json.loads((out / "transfer.json").read_text()) == data
    md = (out / "transfer.md").read_text()
    assert "| Cross-query | q |" in md
    # the same numbers from the library, with the router's (q, rho) and the kernel
    stats = load_stats(cache)
    router = load_router(analysis)
    samples = stats.select("all")
    cols = np.array([0] + [stats.experts.index(e) + 1 for e in router.meta["experts"]])
    q, rho = route_pairs(router, load_split(stats, samples, cols=cols, cache_path=cache), tau_rho=0.0)
    res = routing_transfer(stats, samples, q, rho, cols=cols, n_boot=200, seed=3)
    for setting in CONTRACT:
        assert res.settings[setting] == data[setting] or json.loads(json.dumps(res.settings[setting])) == data[setting]
    # the soft preference is soft (not one-hot), as the analysis router's should be
    assert np.all(q.max(axis=1) < 1.0) and np.allclose(q.sum(axis=1), 1.0)


def test_cli_text_output(routers, capsys):
    cache, analysis, _ = routers
    assert main(["analyze", "transfer", "--cache", str(cache), "--router", str(analysis), "--split", "all",
                 "--bootstrap", "20", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("# Routing transfer (Table 3)")
    assert len(re.findall(r"^\| Cross-(mask|query) \| ", text, flags=re.M)) == 6


@pytest.mark.parametrize("extra, message", [
    (["--bootstrap", "0"], "the number of bootstrap replicates must be an integer >= 1; found 0"),
    (["--bootstrap", "many"], "the number of bootstrap replicates must be an integer >= 1; found `many`"),
    (["--seed", "-1"], "the seed must be an integer >= 0"),
    (["--split", "nope"], "invalid choice: 'nope'"),
    ("mask-router", "is a `mask` router; the transfer study needs the unrestricted analysis router"),
    ("no-router", "missing `config.json`"),
    ("no-router-flag", "the following arguments are required: --router"),
])
def test_cli_bad_arguments_one_line_exit_2(routers, capsys, tmp_path, extra, message):
    cache, analysis, mask = routers
    argv = ["analyze", "transfer", "--cache", str(cache), "--quiet"]
    if extra == "mask-router":
        argv += ["--router", str(mask)]
    elif extra == "no-router":
        argv += ["--router", str(tmp_path / "nothing")]
    elif extra == "no-router-flag":
        pass
    else:
        argv += ["--router", str(analysis)] + extra
    try:
        rc = main(argv)
    except SystemExit as exc:   # argparse's errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err


def test_cli_out_written_only_on_success(routers, tmp_path, capsys):
    cache, _, mask = routers
    out = tmp_path / "never"
    assert main(["analyze", "transfer", "--cache", str(cache), "--router", str(mask), "--out", str(out),
                 "--quiet"]) == 2
    assert not out.exists()
    capsys.readouterr()
