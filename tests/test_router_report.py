"""``qmsr-oracle report router`` (issue 11 §5): Tables 1-3, expert use and rho; Markdown numbers equal the JSON.

The JSON's numbers are checked against the commands that compute each piece
on their own (``evaluate_router``, with ``by_category`` for Table 2, on each
router; ``analyze transfer``'s library function for Table 3); every number
of the Markdown is parsed back and compared with the JSON.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from qmsr_oracle import synth
from qmsr_oracle.cli import main
from qmsr_oracle.synth.presets import cells as preset_cells
from tests.test_router_train import FAST, PRESET

torch.set_num_threads(1)

# the router tests' preset with held-out labels in test only (train and val carry none)
_DISJOINT = synth.Preset("router-report-test", 32, "float32", preset_cells({
    "train": {"COU": (5, 0), "TrashCan": (5, 0), "UIIS10K": (5, 0), "USIS10K": (5, 0)},
    "val": {"COU": (2, 0), "TrashCan": (2, 0), "UIIS10K": (2, 0), "USIS10K": (2, 0)},
    "test": {"COU": (4, 2), "UIIS10K": (4, 2), "USIS10K": (4, 1)},
}), "router report tests")


def _routers(d, cache, variants):
    from qmsr_oracle.router import TrainConfig, save_router, train_router
    from qmsr_oracle.oracle import distillation_targets
    from qmsr_oracle.targets import write_targets

    targets = write_targets(distillation_targets(cache, space="single", split="train"), d / "train.h5")
    out = {}
    for v in variants:
        res = train_router(cache, targets, config=TrainConfig(epochs=1, patience=1, variant=v, **FAST), log=None)
        out[v] = save_router(res.router, res.meta, d / v)
    return out


@pytest.fixture(scope="module")
def disjoint(tmp_path_factory):
    d = tmp_path_factory.mktemp("router-report")
    cache = synth.generate(_DISJOINT, seed=0, split_mode="category-disjoint", out=d / "cache.h5")
    return cache, _routers(d, cache, ("mask", "shared", "analysis"))


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    d = tmp_path_factory.mktemp("router-report-plain")
    cache = synth.generate(PRESET, seed=0, out=d / "cache.h5")
    return cache, _routers(d, cache, ("mask",))


def _md_rows(md: str, first: str) -> list[list[str]]:
    """Cells of the Markdown table rows whose first cell starts with ``first``."""
    rows = []
    for line in md.splitlines():
        if line.startswith("| ") and line.endswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if cells[0].startswith(first):
                rows.append(cells)
    return rows


def _num(cell: str) -> float:
    return float(cell.rstrip("%")) / (100 if cell.endswith("%") else 1)


def _close(md_cell: str, value: float, decimals: int):
    """A formatted cell equals the JSON value to its printed precision (half a unit of the last digit)."""
    scale = 100 if md_cell.endswith("%") else 1
    assert abs(_num(md_cell) - value) <= 0.5 * 10 ** -decimals / scale + 1e-15, (md_cell, value)


METRICS = ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")


def test_full_report_numbers(disjoint, tmp_path, capsys):
    from qmsr_oracle.router.transfer import transfer_of_router
    from qmsr_oracle.router import evaluate_router

    cache, r = disjoint
    out = tmp_path / "rep"
    rc = main(["report", "router", "--cache", str(cache), "--router", str(r["mask"]), "--shared", str(r["shared"]),
               "--analysis", str(r["analysis"]), "--bootstrap", "60", "--seed", "2", "--out", str(out), "--quiet"])
    assert rc == 0
    printed = capsys.readouterr().out
    md = (out / "router.md").read_text()
    assert printed == md
    data = json.loads((out / "router.json").read_text())
    png = (out / "router.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert data["missing"] == [] and "Not in this report" not in md

    # JSON against the pieces computed on their own
    ev = evaluate_router(cache, r["mask"], by_category=True).as_json()
    for key in ("raw", "best_fixed", "uniform", "router", "oracle"):
        assert data["table1"]["rows"][key] == ev[key]
    assert data["table1"]["oracle_gain_share"] == ev["oracle_gain_share"]
    assert data["expert_use"] == ev["expert_use"] and data["raw_share"] == ev["raw_share"]
    assert data["table1"]["rows"]["shared"] == evaluate_router(cache, r["shared"]).as_json()["router"]
    for part in ("seen", "unseen"):
        assert data["table2"][part] == json.loads(json.dumps(ev[part]))
    t3 = json.loads(json.dumps(transfer_of_router(cache, r["analysis"], n_boot=60, seed=2).as_json()))
    assert data["table3"] == t3
    assert sum(data["rho"]["counts"]) == data["rho"]["n"] == sum(data["expert_use"].values()) + round(
        data["raw_share"] * data["rho"]["n"])

    # Markdown numbers equal the JSON
    t1 = data["table1"]["rows"]
    labels = {"Raw": "raw", f"{t1['best_fixed']['name']} (best fixed)": "best_fixed", "Uniform": "uniform",
              "Image-Query Shared": "shared", "Router (ours)": "router", "Oracle (exact unrestricted)": "oracle",
              "Visible rule (generator's ground truth)": "visible_rule"}
    seen_labels = set()
    for cells in _md_rows(md.split("## Table 2")[0], ""):
        if cells[0] in labels:
            seen_labels.add(cells[0])
            for cell, k in zip(cells[1:], METRICS):
                _close(cell, t1[labels[cells[0]]][k], 4)
    assert seen_labels == set(labels)
    share = re.search(r"Oracle gain share \(router − Raw\) / \(oracle − Raw\): ([-0-9.]+)\.", md).group(1)
    _close(share, data["table1"]["oracle_gain_share"], 4)
    # the visible rule (a v2 cache's ground truth), recomputed from the cache's pairs: rho chosen on val
    from qmsr_oracle import load_stats
    from qmsr_oracle.analyses.learnable import GRID, rule_scores
    from qmsr_oracle.metrics import ndcg_at_k
    from qmsr_oracle.cache import open_cache
    st = load_stats(cache)
    with open_cache(cache) as c:
        expert = c.visible_ground_truth()[0]

    def rule_ndcg(split, rho):
        rows, offsets = st.pairs_of(st.select(split))
        return float(np.nanmean(ndcg_at_k(rule_scores(st, rows, expert, rho), st.iou[rows], offsets, k=10)))
    rho = max(GRID, key=lambda g: (rule_ndcg("val", g), -g))
    lr = data["learnable"]
    assert lr["rho"] == rho
    assert t1["visible_rule"]["ndcg@10"] == pytest.approx(rule_ndcg("test", rho), abs=1e-12)
    assert lr["visible_part"] == pytest.approx((t1["visible_rule"]["ndcg@10"] - t1["raw"]["ndcg@10"])
                                               / (t1["oracle"]["ndcg@10"] - t1["raw"]["ndcg@10"]), abs=1e-12)
    m = re.search(r"takes ([-0-9.]+)% of the oracle's gain, .* the router takes ([-0-9.]+)% of that visible gain", md)
    _close(m.group(1) + "%", lr["visible_part"], 2)
    _close(m.group(2) + "%", lr["router_share_of_visible_gain"], 2)
    n2 = 0
    for part in ("seen", "unseen"):
        p = data["table2"][part]
        for cells in _md_rows(md, f"{part} ("):
            assert cells[0] == f"{part} ({p['n_scored']})"
            if cells[1] == "oracle gain share":
                _close(cells[2], p["oracle_gain_share"], 4)
                continue
            # the best fixed row names the expert chosen on the seen val split (not Table 1's best on test)
            part_labels = {lab: k for lab, k in labels.items() if k != "best_fixed"}
            part_labels[f"{p['best_fixed']['name']} (best fixed)"] = "best_fixed"
            key = part_labels[cells[1]]
            for cell, k in zip(cells[2:], METRICS):
                _close(cell, p[key][k], 4)
            n2 += 1
    assert n2 == 2 * 5
    sym = {"ρ": "rho", "q": "q", "ρ+q": "rho+q"}
    rows3 = _md_rows(md, "Cross-")
    assert len(rows3) == 6
    for cells in rows3:
        s = data["table3"]["cross_mask" if cells[0] == "Cross-mask" else "cross_query"]
        p = s[sym[cells[1]]]
        _close(cells[2], p["delta_rank"], 3)
        lo, hi = cells[3].strip("[]").split(", ")
        _close(lo, p["delta_rank_ci"][0], 3)
        _close(hi, p["delta_rank_ci"][1], 3)
        _close(cells[4], p["top10_loss"], 2)
        lo, hi = cells[5].strip("[]").split(", ")
        _close(lo, p["top10_loss_ci"][0], 2)
        _close(hi, p["top10_loss_ci"][1], 2)
        assert int(cells[6]) == s["events"] and int(cells[7]) == s["groups"]
    total = sum(data["expert_use"].values())
    use_rows = [c for c in _md_rows(md, "") if c[0] in data["expert_use"]]
    assert len(use_rows) == len(data["expert_use"])
    for cells in use_rows:
        assert int(cells[1]) == data["expert_use"][cells[0]]
        _close(cells[2], data["expert_use"][cells[0]] / total, 2)
    m = re.search(r"mean ([0-9.]+), 10th percentile ([0-9.]+), median ([0-9.]+), 90th percentile ([0-9.]+)", md)
    for got, key in zip(m.groups(), ("mean", "p10", "median", "p90")):
        _close(got, data["rho"][key], 4)


def test_rho_distribution_is_the_routers(disjoint):
    """The histogram counts are those of the router's rho on the split (re-routed independently)."""
    from qmsr_oracle import load_stats
    from qmsr_oracle.reports.router import router_report_data
    from qmsr_oracle.router import load_router
    from qmsr_oracle.router.data import load_split
    from qmsr_oracle.router.train import route_split

    cache, r = disjoint
    data, rho = router_report_data(cache, r["mask"])
    stats = load_stats(cache)
    router = load_router(r["mask"])
    cols = np.array([0] + [stats.experts.index(e) + 1 for e in router.meta["experts"]])
    _, ref = route_split(router, load_split(stats, stats.select("test"), cols=cols, cache_path=cache))
    assert np.array_equal(rho, ref)
    assert data["rho"]["counts"] == np.histogram(ref, bins=20, range=(0, 1))[0].tolist()
    assert data["rho"]["median"] == float(np.median(ref))


def test_missing_pieces_are_stated_not_faked(plain, tmp_path, capsys):
    cache, r = plain
    out = tmp_path / "rep"
    assert main(["report", "router", "--cache", str(cache), "--router", str(r["mask"]), "--out", str(out),
                 "--quiet"]) == 0
    capsys.readouterr()
    data = json.loads((out / "router.json").read_text())
    md = (out / "router.md").read_text()
    assert data["table2"] is None and data["table3"] is None and "shared" not in data["table1"]["rows"]
    assert len(data["missing"]) == 3
    assert any("no shared router given" in m for m in data["missing"])
    assert any(m.startswith("Table 2:") and "not category-disjoint" in m for m in data["missing"])
    assert any("no analysis router given" in m for m in data["missing"])
    assert "## Not in this report" in md and "| Image-Query Shared |" not in md and "## Table 3" not in md
    for m in data["missing"]:
        assert f"- {m}" in md


@pytest.mark.parametrize("argv, message", [
    (["report", "router", "--cache", "{cache}"], "`report router` needs `--router ROUTER`"),
    (["report", "router", "--cache", "{cache}", "--router", "{mask}", "--shared", "{mask}"],
     "`--shared` is a `mask` router; it must be a `shared` router"),
    (["report", "router", "--cache", "{cache}", "--router", "{mask}", "--analysis", "{mask}"],
     "`--analysis` is a `mask` router; it must be a `analysis` router"),
    (["report", "baselines", "--cache", "{cache}", "--analysis", "{mask}"], "`--analysis` applies to `report router` only"),
    (["report", "coverage", "--cache", "{cache}", "--bootstrap", "5"], "`--bootstrap` applies to `report router` only"),
    (["report", "router", "--cache", "{cache}", "--router", "{mask}", "--bootstrap", "0"],
     "the number of bootstrap replicates must be an integer >= 1"),
])
def test_bad_arguments_one_line_exit_2(plain, tmp_path, capsys, argv, message):
    cache, r = plain
    argv = [a.format(cache=cache, mask=r["mask"]) for a in argv] + ["--out", str(tmp_path / "rep"), "--quiet"]
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "rep").exists()


def test_a_version_1_cache_has_no_visible_rule(plain, tmp_path):
    """Only a cache with the generator's ground truth gets the visible rule's row (none is made up)."""
    from qmsr_oracle.reports.router import router_report_data

    _, r = plain
    v1 = synth.generate(PRESET, seed=0, out=tmp_path / "v1.h5", generator_version=1)
    data, _ = router_report_data(v1, r["mask"])
    assert data["learnable"] is None and "visible_rule" not in data["table1"]["rows"]
