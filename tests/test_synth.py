"""Tests of the calibrated synthetic benchmark (``qmsr_oracle.synth``)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from qmsr_oracle import open_cache, parse_space, reduce_cache, solve_space, synth
from qmsr_oracle.synth import (EXPERTS, HELD_OUT, LABEL_MERGES, LABELS, PRESETS, SOURCE_LABELS, SOURCES, SPLITS,
                               Cell, Preset, generate, iter_synth_chunks, synth_queries, synth_stats)
from qmsr_oracle.synth.generator import _plan_cell
from qmsr_oracle.synth.model import _MODEL, _zero_sum

PAPER_EXPERTS = ("FUnIE-GAN", "U-Shape Transformer", "UColor", "Semi-UIR", "PUGAN", "WF-Diff", "WaterMamba",
                 "SS-UIE", "SLURPP")
PAPER_HELD_OUT = {"arthropoda", "Lure", "Plastic Cup", "robots", "ruins", "Scissors", "Soda Can", "Spoon"}


def concat(chunks) -> dict:
    """All arrays of a chunk stream, concatenated (image indices are already global)."""
    chunks = list(chunks)
    out = {key: np.concatenate([getattr(c, key) for c in chunks])
           for key in ("raw", "experts", "counts", "sample_image", "sample_query", "iou", "split", "source")}
    out["image_ids"] = sum((c.image_ids for c in chunks), ())
    out["text"] = chunks[0].queries.text
    out["labels"] = np.array(chunks[0].queries.labels)[out["sample_query"]]
    out["n_chunks"] = len(chunks)
    return out


def counts_by_cell(split, source) -> dict:
    out: dict[str, dict[str, int]] = {}
    for sp, so in zip(split, source):
        out.setdefault(str(sp), {}).setdefault(str(so), 0)
        out[str(sp)][str(so)] += 1
    return out


@pytest.fixture(scope="module")
def tiny():
    return concat(iter_synth_chunks("tiny", seed=0))


# ----------------------------------------------------------------------------
# labels, experts, presets
# ----------------------------------------------------------------------------


def test_labels_are_59_unique_with_the_held_out_ones():
    assert len(LABELS) == 59 and len(set(LABELS)) == 59
    assert set(HELD_OUT) == PAPER_HELD_OUT and set(HELD_OUT) <= set(LABELS)
    assert set().union(*SOURCE_LABELS.values()) == set(LABELS)
    # class names per source: COU 24, TrashCan-Instance 22, UIIS10K 10, USIS10K 7 = 63
    assert {s: len(SOURCE_LABELS[s]) for s in SOURCES} == {"COU": 24, "TrashCan": 22, "UIIS10K": 10, "USIS10K": 7}
    # 63 names, 4 merged pairs -> 59 labels; the labels of two sources are exactly the merged ones
    shared = {label for label in LABELS if sum(label in SOURCE_LABELS[s] for s in SOURCES) > 1}
    assert shared == set(LABEL_MERGES.values()) == {"fish", "robots", "ruins", "human"}
    assert sum(len(v) for v in SOURCE_LABELS.values()) - len(shared) == len(LABELS)
    for (source, _name), label in LABEL_MERGES.items():
        assert label in SOURCE_LABELS[source]


def test_experts_are_the_papers_nine_in_order():
    assert EXPERTS == PAPER_EXPERTS


def test_paper_presets_plan_the_papers_counts():
    paper = PRESETS["paper"]
    totals = {s: paper.total(s) for s in SPLITS}
    assert totals == {"train": 39_390, "val": 6_835, "test": 6_377}
    assert paper.n_samples["test"] == {"COU": 1_382, "UIIS10K": 3_115, "USIS10K": 1_880}
    disjoint = {s: paper.total(s, split_mode="category-disjoint") for s in SPLITS}
    assert disjoint == {"train": 34_571, "val": 5_768, "test": 6_377}
    unseen = sum(paper.n_held_out["test"].values())
    assert unseen == 774 and disjoint["test"] - unseen == 5_603
    assert "TrashCan" not in paper.n_samples["test"]
    # paper-test is the test split of paper, cell by cell
    assert PRESETS["paper-test"].cells == tuple(c for c in paper.cells if c.split == "test")
    assert PRESETS["paper-test"].dim == paper.dim == 1024 and paper.dtype == "float16"


def test_the_paper_plan_has_exactly_the_planned_samples():
    # the plan (objects and labels of every image) of all 52,602 samples, without features
    names = np.array(LABELS)
    for cell in PRESETS["paper"].cells:
        plan = _plan_cell(cell, 0, _MODEL)
        labels = np.concatenate(plan.labels)
        assert labels.size == cell.n_samples
        assert np.isin(names[labels], HELD_OUT).sum() == cell.n_held_out
        assert set(names[labels]) <= set(SOURCE_LABELS[cell.source])
        assert all(np.unique(lab).size == lab.size and 1 <= lab.size <= 5 for lab in plan.labels)
    n_random = synth.count_images("paper")
    assert 52_602 / 5 < n_random < 52_602 / 2  # 1 to 5 objects per image, 3 on average
    assert synth.count_images("paper", split_mode="category-disjoint") < n_random


def test_preset_sizes():
    for name in ("small", "medium", "paper-test", "paper"):
        assert PRESETS[name].dim == 1024 and PRESETS[name].dtype == "float16"
    small = PRESETS["small"]
    assert small.total("test") >= 300 and small.total("train") > 0 and small.total("val") > 0
    medium = {s: PRESETS["medium"].total(s) for s in SPLITS}
    # "about 8,000 / 1,500 / 1,500"
    assert abs(medium["train"] - 8000) <= 100 and abs(medium["val"] - 1500) <= 50 and abs(medium["test"] - 1500) <= 50


# ----------------------------------------------------------------------------
# the generated arrays
# ----------------------------------------------------------------------------


def test_tiny_has_the_planned_samples_of_every_split_and_source(tiny):
    assert counts_by_cell(tiny["split"], tiny["source"]) == PRESETS["tiny"].n_samples
    assert set(tiny["split"]) == set(SPLITS)
    # held-out samples as planned, per cell
    held = counts_by_cell(tiny["split"][np.isin(tiny["labels"], HELD_OUT)],
                          tiny["source"][np.isin(tiny["labels"], HELD_OUT)])
    planned = {s: {k: v for k, v in d.items() if v} for s, d in PRESETS["tiny"].n_held_out.items()}
    assert held == {s: d for s, d in planned.items() if d}
    # every sample's label belongs to its source; one sample per (image, label)
    for label, source in zip(tiny["labels"], tiny["source"]):
        assert label in SOURCE_LABELS[source]
    pairs = set(zip(tiny["sample_image"].tolist(), tiny["sample_query"].tolist()))
    assert len(pairs) == tiny["sample_image"].size
    # one query per label, in LABELS order
    assert tiny["text"].shape == (59, PRESETS["tiny"].dim)


def test_category_disjoint_keeps_held_out_labels_out_of_train_and_val(tiny):
    cd = concat(iter_synth_chunks("tiny", seed=0, split_mode="category-disjoint"))
    trainval = np.isin(cd["split"], ["train", "val"])
    assert not np.isin(cd["labels"][trainval], HELD_OUT).any()
    assert counts_by_cell(cd["split"], cd["source"]) == {
        s: {k: v for k, v in d.items() if v} for s, d in PRESETS["tiny"].planned_counts("category-disjoint").items()}
    # the test split is the same in both modes
    t_rand, t_cd = tiny["split"] == "test", cd["split"] == "test"
    assert np.isin(cd["labels"][t_cd], HELD_OUT).sum() == sum(PRESETS["tiny"].n_held_out["test"].values()) > 0
    np.testing.assert_array_equal(tiny["iou"][np.repeat(t_rand, tiny["counts"][tiny["sample_image"]])],
                                  cd["iou"][np.repeat(t_cd, cd["counts"][cd["sample_image"]])])
    np.testing.assert_array_equal(tiny["labels"][t_rand], cd["labels"][t_cd])


def test_same_seed_gives_the_same_arrays_whatever_the_chunking(tiny):
    for per_chunk in (1, 5):
        other = concat(iter_synth_chunks("tiny", seed=0, images_per_chunk=per_chunk))
        assert other["n_chunks"] > tiny["n_chunks"]
        for key in ("raw", "experts", "counts", "sample_image", "sample_query", "iou", "split", "source", "text"):
            assert other[key].dtype == tiny[key].dtype
            assert other[key].tobytes() == tiny[key].tobytes(), key
        assert other["image_ids"] == tiny["image_ids"]


def test_another_seed_gives_other_arrays(tiny):
    other = concat(iter_synth_chunks("tiny", seed=1))
    assert not np.array_equal(other["text"], tiny["text"])
    n = min(other["raw"].shape[0], tiny["raw"].shape[0])
    assert not np.array_equal(other["raw"][:n], tiny["raw"][:n])
    assert not np.array_equal(synth_queries("tiny", seed=1).text, synth_queries("tiny", seed=0).text)
    np.testing.assert_array_equal(synth_queries("tiny", seed=0).text, tiny["text"])


def test_a_cell_does_not_depend_on_the_other_cells(tiny):
    base = PRESETS["tiny"]
    test_only = Preset("tiny-test", base.dim, base.dtype, tuple(c for c in base.cells if c.split == "test"))
    alone = concat(iter_synth_chunks(test_only, seed=0))
    filtered = concat(iter_synth_chunks("tiny", seed=0, splits=("test",)))
    sel = tiny["split"] == "test"
    rows = np.repeat(np.isin(np.arange(tiny["counts"].size), np.unique(tiny["sample_image"][sel])), tiny["counts"])
    for got in (alone, filtered):
        np.testing.assert_array_equal(got["raw"], tiny["raw"][rows])
        np.testing.assert_array_equal(got["sample_query"], tiny["sample_query"][sel])
        assert got["image_ids"] == tuple(i for i in tiny["image_ids"] if i.startswith("test/"))


def test_generate_writes_what_the_generator_yields(tmp_path, tiny, capsys, monkeypatch):
    import qmsr_oracle._util.progress as progress_mod

    monkeypatch.setattr(progress_mod, "interactive", lambda stream=None: True)  # a bar is drawn only on a terminal
    path = generate("tiny", seed=0, out=tmp_path / "tiny.h5", progress=True)
    assert path == tmp_path / "tiny.h5" and path.exists()
    with open_cache(path) as cache:
        assert tuple(cache.experts) == EXPERTS and cache.D == PRESETS["tiny"].dim
        raw, experts = cache.read_candidates(0, cache.n_candidates)
        np.testing.assert_array_equal(raw, tiny["raw"])
        np.testing.assert_array_equal(experts, tiny["experts"])
        np.testing.assert_array_equal(cache.read_text(np.arange(59)), tiny["text"])
        np.testing.assert_array_equal(cache.iou, tiny["iou"])
        np.testing.assert_array_equal(np.diff(cache.candidate_offsets), tiny["counts"])
        assert list(cache.query_labels) == list(LABELS)
        assert list(cache.split) == list(tiny["split"]) and list(cache.source) == list(tiny["source"])
        assert tuple(cache.image_ids) == tiny["image_ids"]
    # the in-memory statistics are the file's
    from_file, in_memory = reduce_cache(path), synth_stats("tiny", seed=0)
    for key in ("gram", "a", "iou", "candidate_offsets", "sample_image", "sample_query", "iou_offsets"):
        np.testing.assert_array_equal(getattr(in_memory, key), getattr(from_file, key))
    assert "synth tiny" in capsys.readouterr().err  # the bar, as a terminal shows it


# ----------------------------------------------------------------------------
# candidate sets (the shape does not depend on D: a D = 8 world)
# ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def shapes():
    preset = Preset("shape", 8, "float32", (Cell("test", "UIIS10K", 500, 0), Cell("test", "COU", 300, 0),
                                             Cell("test", "USIS10K", 200, 0)))
    return concat(iter_synth_chunks(preset, seed=3))


def test_candidate_counts_are_sam_like(shapes):
    c = shapes["counts"]
    assert c.size >= 300
    # model: round(lognormal(4.32, 0.5)) clipped to [15, 200], mean 84.0 (computed by
    # simulation); the standard deviation is about 38, so over >= 300 images the mean is
    # within 84 +- 8 with 3.5 standard errors to spare
    assert abs(c.mean() - 84.0) < 8.0
    assert c.min() >= 15 and c.max() <= 200
    # heavy right tail: the log-normal's 95%/50% quantile ratio is exp(1.645 * 0.5) = 2.28
    assert np.percentile(c, 95) / np.median(c) > 1.8 and c.mean() > np.median(c)


def test_each_query_has_one_or_two_near_matches_and_partials(shapes):
    off = np.concatenate([[0], np.cumsum(shapes["counts"][shapes["sample_image"]])])
    near, partial, zero, tiny_ = [], [], 0, 0
    for s in range(off.size - 1):
        iou = shapes["iou"][off[s]:off[s + 1]]
        near.append(int(np.sum(iou >= 0.7)))
        partial.append(int(np.sum((iou >= 0.1) & (iou <= 0.6))))
        zero += int(np.sum(iou == 0))
        tiny_ += int(np.sum((iou > 0) & (iou < 0.05)))
        assert iou.max() <= 0.95
    near, partial = np.array(near), np.array(partial)
    assert set(near.tolist()) == {1, 2}
    assert np.mean(partial >= 1) > 0.9 and 1.5 < partial.mean() < 5.0
    assert zero > 0.8 * shapes["iou"].size and tiny_ > 0


# ----------------------------------------------------------------------------
# calibration to the paper (Table 1, Table 4) on one seed of `small`
# ----------------------------------------------------------------------------


@pytest.fixture(scope="module", params=synth.GENERATOR_VERSIONS, ids=lambda v: f"v{v}")
def small_test_stats(request):
    # the test split of `small`, seed 0: the same images as the file (cells are independent);
    # every generator version keeps the calibration of Tables 1 and 4
    return synth_stats("small", seed=0, splits=("test",), generator_version=request.param)


def test_small_test_split_reproduces_table_1(small_test_stats):
    stats = small_test_stats
    assert stats.n_samples == PRESETS["small"].total("test")
    ndcg = {name: solve_space(stats, parse_space(name, EXPERTS)).summary.metrics["ndcg@10"]
            for name in ["raw", "uniform"] + [f"fixed:{e}" for e in EXPERTS]}
    raw = ndcg["raw"]
    fixed = [ndcg[f"fixed:{e}"] for e in EXPERTS]
    # the contracts of the issue (paper Table 1: Raw 0.4655, SLURPP 0.4578, Uniform-9 0.4666)
    assert 0.44 <= raw <= 0.49
    assert max(fixed) < raw
    assert max(fixed) >= 0.97 * raw
    assert abs(ndcg["uniform"] / raw - 1.0) <= 0.01


def test_small_test_split_reproduces_the_oracle_table(small_test_stats):
    stats = small_test_stats
    raw = solve_space(stats, parse_space("raw", EXPERTS)).summary.metrics["ndcg@10"]
    single = solve_space(stats, parse_space("single", EXPERTS), solver="exact")
    unrestricted = solve_space(stats, parse_space("unrestricted", EXPERTS), solver="exact")
    assert single.status == unrestricted.status == "optimal"
    # paper Table 4: 0.7548 unrestricted, 98.3 % coverage; the ranges
    assert 0.75 <= unrestricted.mean_bound <= 0.90
    assert (single.mean_bound - raw) / (unrestricted.mean_bound - raw) >= 0.95
    assert single.mean_bound <= unrestricted.mean_bound + 1e-12  # the single space is a subset


def test_feature_geometry_is_clip_like(small_test_stats):
    stats = small_test_stats
    rows, _ = stats.pairs_of(np.arange(stats.n_samples))
    gram = stats.gram
    cos_re = gram[:, 0, 1:]
    # raw-enhanced cosines about 0.90-0.97, text cosines in the CLIP range
    assert 0.90 <= np.median(cos_re) <= 0.97 and np.percentile(cos_re, 1) > 0.85
    text = stats.a[rows, 0]
    assert 0.15 <= np.median(text) <= 0.40 and np.percentile(text, 99.9) < 0.5


# ----------------------------------------------------------------------------
# internals with a closed form
# ----------------------------------------------------------------------------


def test_zero_sum_is_the_conditional_law_given_a_zero_sum():
    rng = np.random.default_rng(7)
    y = _zero_sum(rng.standard_normal((200_000, len(EXPERTS))), axis=1)
    np.testing.assert_allclose(y.sum(axis=1), 0.0, atol=1e-12)
    s2 = synth.NOISE ** 2
    # var(x_e | sum x = 0) = s_e^2 (1 - s_e^2 / sum s^2); 200,000 draws: relative error of a
    # variance estimate ~ sqrt(2 / 200000) = 0.3 %, 2 % leaves > 6 standard errors
    np.testing.assert_allclose(y.var(axis=0), s2 * (1 - s2 / s2.sum()), rtol=0.02)


# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------


def test_errors_name_the_argument(tmp_path):
    names = ", ".join(sorted(PRESETS))
    with pytest.raises(ValueError, match=re.escape(f"`preset`: unknown preset `huge`; choose one of {names}")):
        next(iter_synth_chunks("huge"))
    with pytest.raises(TypeError, match=re.escape("`preset` must be a preset name or a Preset; found int")):
        next(iter_synth_chunks(3))
    with pytest.raises(ValueError, match=re.escape(
            "`split_mode` must be one of random, category-disjoint; found 'disjoint'")):
        next(iter_synth_chunks("tiny", split_mode="disjoint"))
    with pytest.raises(ValueError, match=re.escape("`seed` must be >= 0; found -1")):
        next(iter_synth_chunks("tiny", seed=-1))
    with pytest.raises(TypeError, match=re.escape("`seed` must be an integer; found float")):
        next(iter_synth_chunks("tiny", seed=1.5))
    with pytest.raises(ValueError, match=re.escape("`splits`: unknown split 'dev'; choose from train, val, test")):
        next(iter_synth_chunks("tiny", splits=("dev",)))
    with pytest.raises(ValueError, match=re.escape("`images_per_chunk` must be >= 1; found 0")):
        next(iter_synth_chunks("tiny", images_per_chunk=0))
    with pytest.raises(TypeError, match=re.escape("`out` is required: the path of the cache to write")):
        generate("tiny", out=None)
    with pytest.raises(ValueError, match=re.escape(f"`out` must be a file path, found the folder `{tmp_path}`")):
        generate("tiny", out=tmp_path)
    with pytest.raises(ValueError, match=re.escape(
            "preset cell (test, USIS10K): `n_held_out` 9 exceeds `n_samples` 4")):
        Cell("test", "USIS10K", 4, 9)
    with pytest.raises(ValueError, match=re.escape(
            "preset cell (train, TrashCan): `n_held_out` must be 0, TrashCan has no held-out label")):
        Cell("train", "TrashCan", 4, 1)
    with pytest.raises(ValueError, match=re.escape("preset `bad`: `dtype` must be float16 or float32; found 'int8'")):
        Preset("bad", 8, "int8", ())
    # USIS10K has two held-out labels (robots, ruins): at most two per image, fewer than
    # 40 slots in the about 14 images of 40 samples
    with pytest.raises(ValueError, match=r"preset cell \(test, USIS10K\): 40 held-out samples do not fit in "
                                         r"\d+ held-out slots"):
        next(iter_synth_chunks(Preset("bad", 8, "float32", (Cell("test", "USIS10K", 40, 40),)), seed=0))
