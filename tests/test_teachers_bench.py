"""The lambda search and the teacher study (benchmarks/router_lambdas.py, benchmarks/teachers.py) on a tiny cache."""

from __future__ import annotations

import json
import math
import re
import statistics

import numpy as np
import pytest
import torch

from benchmarks import router_lambdas, teachers
from benchmarks._students import run_student, seed_spread, subset_targets, with_val_subset
from qmsr_oracle import load_stats, metrics, synth
from qmsr_oracle.router import LossWeights, TrainConfig, train_router
from qmsr_oracle.router.data import check_targets, fingerprint
from qmsr_oracle.synth.presets import cells
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.targets import read_targets, write_targets

torch.set_num_threads(1)

_CELLS = cells({
    "train": {"COU": (3, 0), "TrashCan": (3, 0), "UIIS10K": (3, 0)},
    "val": {"COU": (2, 0), "UIIS10K": (2, 0)},
    "test": {"COU": (2, 0), "USIS10K": (2, 0)},
})
PRESET = synth.Preset("teachers-test", 32, "float32", _CELLS, "teacher-study tests")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("teachers")
    cache = synth.generate(PRESET, seed=0, out=d / "cache.h5")
    for space in ("single", "unrestricted"):
        for solver in ("exact", "surrogate"):
            write_targets(distillation_targets(cache, space=space, solver=solver, split="train"),
                          d / f"targets-{space}-{solver}-train.h5")
    return d, cache, load_stats(cache)


def test_subset_targets_is_the_first_samples_and_still_checks(world):
    d, cache, st = world
    full = read_targets(d / "targets-unrestricted-exact-train.h5")
    m = full.index.size
    assert m >= 8
    for n in (1, 5, m - 1):
        sub = subset_targets(full, n)
        assert np.array_equal(sub.index, full.index[:n])
        p1 = full.offsets[n]
        assert sub.offsets[-1] == p1 and np.array_equal(sub.offsets, full.offsets[:n + 1])
        for f in ("weights", "rho", "q", "score"):
            assert np.array_equal(getattr(sub, f), getattr(full, f)[:p1])
        assert np.array_equal(sub.certified, full.certified[:n]) and np.array_equal(sub.bound, full.bound[:n])
        # the trainer's own refusal checks (scores recomputed from the statistics) accept it
        assert np.array_equal(check_targets(sub, st), full.index[:n])
    assert subset_targets(full, m) is full and subset_targets(full, m + 10) is full
    with pytest.raises(ValueError, match="n-train"):
        subset_targets(full, 0)


def test_seed_spread_against_statistics():
    v = [0.47, 0.4731, 0.4688]
    s = seed_spread(v)
    assert s["mean"] == statistics.fmean(v) and s["sd"] == statistics.stdev(v)
    assert math.isclose(s["sd"], float(np.std(v, ddof=1)), rel_tol=1e-12)
    assert s["range"] == max(v) - min(v) and s["values"] == v
    assert math.isnan(seed_spread([0.5])["sd"])


def test_compare_claims_only_beyond_the_spread():
    summ = {"a": {"test_ndcg@10": seed_spread([0.50, 0.51, 0.52])},      # sd 0.01
            "b": {"test_ndcg@10": seed_spread([0.49, 0.495, 0.50])},     # sd 0.005
            "c": {"test_ndcg@10": seed_spread([0.525, 0.53, 0.535])}}
    ab = teachers.compare(summ, "a", "b")
    assert math.isclose(ab["diff"], 0.015) and math.isclose(ab["spread"], 0.01) and ab["claimed"]
    ac = teachers.compare(summ, "a", "c")                                # gap 0.02 > sd 0.01
    assert ac["claimed"] and ac["diff"] < 0
    near = {"a": summ["a"], "d": {"test_ndcg@10": seed_spread([0.505, 0.512, 0.519])}}
    assert not teachers.compare(near, "a", "d")["claimed"]               # gap 0.004 < sd 0.01


def test_combine_keeps_the_better_winning_move_per_lambda():
    rec = lambda v: {"val_ndcg@10": v}  # noqa: E731
    stage_a = [("default", {}, rec(0.50)), ("distill 0", {"distill": 0.0}, rec(0.51)),
               ("distill 1", {"distill": 1.0}, rec(0.52)), ("rho 5", {"rho": 5.0}, rec(0.49)),
               ("prior 0", {"prior": 0.0}, rec(0.505)), ("center 0", {"center": 0.0}, rec(0.50))]
    assert router_lambdas._combine(stage_a, 0.50) == {"distill": 1.0, "prior": 0.0}
    assert router_lambdas._combine(stage_a, 0.60) == {}
    # the search's moves each change one lambda, never the scale-setting `hard`
    assert all(len(o) == 1 and "hard" not in o for n, o in router_lambdas.STAGE_A[1:])
    assert router_lambdas.STAGE_A[0] == ("default", {})


def test_teacher_profile_against_a_direct_computation(world):
    d, cache, st = world
    tg = read_targets(d / "targets-unrestricted-surrogate-train.h5")
    prof = teachers.teacher_profile(st, tg)
    rows, off = st.pairs_of(tg.index)
    ent, onehot, act, act_rel, n_rel = [], [], 0, 0, 0
    for p in range(tg.rho.size):
        rel = st.iou[rows[p]] > 0
        n_rel += rel
        if tg.rho[p] > 0:
            act += 1
            act_rel += rel
            q = tg.weights[p] / tg.weights[p].sum()
            ent.append(-sum(x * math.log(x) for x in q if x > 0))
            onehot.append(q.max() >= 1 - 1e-6)
    assert prof["active_share"] == act / tg.rho.size
    assert prof["active_share_relevant"] == act_rel / n_rel
    assert math.isclose(prof["q_entropy_mean_active"], float(np.mean(ent)), abs_tol=1e-6)
    assert prof["q_one_hot_share_active"] == float(np.mean(onehot))
    per = [metrics.evaluate(tg.score[off[i]:off[i + 1]], st.iou[rows[off[i]:off[i + 1]]],
                            np.array([0, off[i + 1] - off[i]])).metrics["ndcg@10"] for i in range(tg.index.size)]
    assert math.isclose(prof["train_ndcg@10"], float(np.mean(per)), abs_tol=1e-12)
    single = teachers.teacher_profile(st, read_targets(d / "targets-single-exact-train.h5"))
    assert single["q_one_hot_share_active"] == 1.0 and single["q_entropy_mean_active"] == 0.0


def test_soft_zero_is_the_no_soft_rank_student(world):
    """lambda_soft = 0 (what the study trains as "Soft Rank: No") gives the weights of the hard branch alone."""
    d, cache, st = world
    t = d / "targets-single-exact-train.h5"
    kw = dict(epochs=2, patience=2, hidden=16, perspectives=2)
    a = train_router(st, t, config=TrainConfig(lambdas=LossWeights(soft=0.0), **kw), cache_path=cache, log=None)
    b = train_router(st, t, config=TrainConfig(**kw), cache_path=cache, log=None)
    assert all("rank_soft" not in h for h in a.history) and "rank_soft" in b.history[0]
    sa, sb = a.router.state_dict(), b.router.state_dict()
    assert not all(torch.equal(sa[k], sb[k]) for k in sa)
    if "soft_rank" in TrainConfig.__dataclass_fields__:          # `train --no-soft-rank` (issue 11 §1)
        c = train_router(st, t, config=TrainConfig(soft_rank=False, **kw), cache_path=cache, log=None)
        sc = c.router.state_dict()
        assert all(torch.equal(sa[k], sc[k]) for k in sa)


def test_val_subset_keeps_the_first_val_samples_only(world):
    d, cache, st = world
    val = st.select("val")
    sub = with_val_subset(st, 2)
    assert np.array_equal(sub.select("val"), val[:2])
    for split in ("train", "test"):
        assert np.array_equal(sub.select(split), st.select(split))
    assert with_val_subset(st, None) is st and with_val_subset(st, val.size) is st
    assert np.array_equal(st.select("val"), val)                      # the original is untouched
    with pytest.raises(ValueError, match="n-val"):
        with_val_subset(st, 0)


def test_run_student_records_a_reproducible_student_and_reuses_it(world, tmp_path):
    d, cache, st = world
    kw = dict(cache=cache, stats=cache, targets=d / "targets-single-surrogate-train.h5", n_train=6, epochs=1,
              splits=("val", "test"), n_val=3)
    r0, r1 = run_student(seed=0, **kw), run_student(seed=1, **kw)
    assert r0["n_train"] == 6 and r0["n_val"] == 3 and r0["solver"] == "surrogate" and r0["space"] == "single"
    assert r0["fingerprint"] == fingerprint(st, read_targets(kw["targets"]).index[:6])
    assert r0["val"]["ndcg@10"] == r0["val_ndcg@10"]              # re-scored = recorded at tau_rho
    assert r0["history"][0]["val_ndcg@10"] == r0["val_ndcg@10_tau0"]
    assert r1["fingerprint"] == r0["fingerprint"] and r1["identity"] != r0["identity"]
    # the store: a first run trains and stores, an identical one reuses; both score the same
    store = tmp_path / "runs"
    a = run_student(seed=0, runs_dir=store, **kw)
    b = run_student(seed=0, runs_dir=store, **kw)
    assert not a["reused"] and b["reused"] and a["identity"] == b["identity"] == r0["identity"]
    for k in ("val", "test", "val_ndcg@10", "tau_rho"):
        assert a[k] == b[k] == r0[k]
    drop = lambda h: [{k: v for k, v in e.items() if k != "seconds"} for e in h]  # noqa: E731
    assert drop(a["history"]) == drop(b["history"]) == drop(r0["history"]) and a["history"] == b["history"]
    # another budget (lambdas, val subset, seed) is another identity: trained, not reused
    for change in (dict(lambdas={"soft": 0.0}), dict(n_val=2), dict(seed=1)):
        c = run_student(**{**kw, "seed": 0, "runs_dir": store, **change})
        assert not c["reused"] and c["identity"] != a["identity"]
    assert len(list(store.iterdir())) == 4


def test_a_changed_training_default_is_another_identity(world, tmp_path, monkeypatch):
    """A stored student of another default (gamma 100 before the switch to 10) is never reused."""
    import functools
    import qmsr_oracle.router as rpkg
    d, cache, st = world
    kw = dict(cache=cache, stats=cache, targets=d / "targets-single-surrogate-train.h5", n_train=6, epochs=1,
              splits=("val",), n_val=3, seed=0, runs_dir=tmp_path / "runs")
    a = run_student(**kw)
    assert not a["reused"] and run_student(**kw)["reused"]
    monkeypatch.setattr(rpkg, "TrainConfig", functools.partial(rpkg.TrainConfig, gamma=100.0))
    b = run_student(**kw)
    assert not b["reused"] and b["identity"] != a["identity"]
    assert len(list((tmp_path / "runs").iterdir())) == 2


def test_teachers_main_end_to_end(world, tmp_path, capsys):
    d, cache, st = world
    out = tmp_path / "teachers"
    tdir = tmp_path / "targets"
    tdir.mkdir()
    for f in d.glob("targets-*-train.h5"):
        if f.name != "targets-unrestricted-surrogate-train.h5":
            (tdir / f.name).write_bytes(f.read_bytes())
    rc = teachers.main(["--cache", str(cache), "--stats", str(cache), "--targets-dir", str(tdir), "--n-train", "5",
                        "--n-val", "3", "--epochs", "1", "--jobs", "1", "--seeds", "0,1", "--out", str(out),
                        "--solve-missing"])
    assert rc == 0
    # the missing teacher was solved on the first 5 train samples only, as `solve` would (seed 0)
    part = read_targets(tdir / "targets-unrestricted-surrogate-train-first5.h5")
    whole = read_targets(d / "targets-unrestricted-surrogate-train.h5")
    assert np.array_equal(part.index, st.select("train")[:5]) and (part.space, part.solver) == ("unrestricted", "surrogate")
    assert np.array_equal(part.offsets, whole.offsets[:6])
    rows, _ = st.pairs_of(part.index)
    assert np.all(part.ndcg <= 1.0) and np.array_equal(check_targets(part, st), part.index)
    res = json.loads(out.with_suffix(".json").read_text())
    md = out.with_suffix(".md").read_text()
    assert len(res["runs"]) == 4 * 2 * 2 and len(res["summary"]) == 8
    assert all(r["n_val"] == 3 and r["n_train"] == 5 for r in res["runs"]) and res["budget"]["reused"] == 0
    assert len({r["fingerprint"] for r in res["runs"]}) == 1          # the same data for every student
    for key, s in res["summary"].items():
        space, solver, soft = key.split("/")
        vals = [r["test"]["ndcg@10"] for r in res["runs"]
                if (r["space"], r["solver"], r["soft_rank"]) == (space, solver, soft == "soft")]
        assert s["test_ndcg@10"]["values"] == vals
        assert f"{s['test_ndcg@10']['mean']:.4f} | {s['test_ndcg@10']['sd']:.4f}" in md
    for r in res["runs"]:
        assert (r["lambdas"]["soft"] == 0.0) == (not r["soft_rank"])
    raw = res["baselines"]["test"]["raw"]
    assert f"Raw NDCG@10 {raw:.4f}" in md
    # the paper's three rows appear beside their students
    assert "0.57857" in md and "0.57253" in md and "0.57336" in md


def test_teachers_refuses_a_missing_teacher_and_bad_seeds(world, tmp_path, capsys):
    d, cache, st = world
    rc = teachers.main(["--cache", str(cache), "--targets-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "targets-single-surrogate-train.h5" in err
    rc = teachers.main(["--cache", str(cache), "--targets-dir", str(d), "--seeds", "3"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and re.search(r"`--seeds`.*`3`", err)
