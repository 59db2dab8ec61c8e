"""Generator version 2: a visible part of the experts' per-mask effects, one knob, version 1 reachable."""

from __future__ import annotations

import dataclasses
import hashlib

import h5py
import numpy as np
import pytest

from qmsr_oracle import load_stats, open_cache, synth
from qmsr_oracle.cache import CacheWriter
from qmsr_oracle.analyses.learnable import learnable_share, rule_scores, visible_rule
from qmsr_oracle.cli._main import main
from qmsr_oracle.metrics import ndcg_at_k
from qmsr_oracle.synth import EXPERTS, GENERATOR_VERSION, PRESETS, Cell, Preset, iter_synth_chunks
from qmsr_oracle.synth.model import (
    _MODEL, _VIS_FIDELITY, _VIS_RESTORE, _mask_degradation, _Model, _seed_rng, _visible_signal, base_model,
)

#: sha256 of the arrays of `tiny`, seed 0, as the generator wrote them before version 2 existed
TINY_V1_DIGEST = "2cd219eb2aacb05ad9814dc5a43d2dca4daca53fd9875ac2d36c7ea971a079e8"


def _digest(chunks) -> str:
    h = hashlib.sha256()
    for c in chunks:
        for a in (c.raw, c.experts, c.iou, c.sample_image, c.sample_query):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _arrays(chunks) -> dict:
    chunks = list(chunks)
    keys = ("raw", "experts", "iou", "visible_expert", "visible_gain", "sample_image", "sample_query", "iou_offsets")
    out = {k: [getattr(c, k) for c in chunks] for k in keys}
    return out, chunks


def test_version_1_is_reachable_bit_for_bit():
    assert GENERATOR_VERSION == 2
    assert _digest(iter_synth_chunks("tiny", seed=0, generator_version=1)) == TINY_V1_DIGEST
    assert _digest(iter_synth_chunks("tiny", seed=0)) != TINY_V1_DIGEST
    assert PRESETS["tiny"].latent_model(1) is _MODEL and base_model(1) is _MODEL
    assert all(c.visible_expert is None for c in iter_synth_chunks("tiny", seed=0, generator_version=1))


def test_version_2_at_share_zero_is_version_1():
    """The knob's zero (at version 1's signature strength) is the first calibration, bit for bit."""
    assert base_model(2).cast != _MODEL.cast
    p = dataclasses.replace(PRESETS["tiny"], model=(("visible_share", 0.0), ("cast", _MODEL.cast)))
    assert _digest(iter_synth_chunks(p, seed=0, generator_version=2)) == TINY_V1_DIGEST


def test_unknown_versions_and_bad_knobs_are_refused():
    for bad in (0, 3, "2", True):
        with pytest.raises(ValueError, match="generator_version"):
            base_model(bad)
    for field, value in [("visible_share", 1.0), ("visible_share", -0.1), ("visible_mask_weight", 0.9),
                         ("visible_ref", 0.0)]:
        with pytest.raises(ValueError, match=field.split("_")[1]):
            _Model(**{field: value, **({"visible_query_weight": 0.2} if field == "visible_mask_weight" else {})})


def test_the_visible_signal_is_zero_sum_and_favours_no_expert_on_average():
    model = base_model(2)
    # tables: zero-sum over the experts and over the types / categories
    for table in (_VIS_RESTORE, _VIS_FIDELITY):
        np.testing.assert_allclose(table.sum(axis=0), 0.0, atol=1e-12)
        np.testing.assert_allclose(table.sum(axis=1), 0.0, atol=1e-12)
    delta = _mask_degradation(_seed_rng(5, 1), 3000, 20, model)         # another draw than the scales
    groups = np.arange(_VIS_FIDELITY.shape[1])
    h = np.stack([_visible_signal(d, groups, model) for d in delta])    # [images, C, K, G]
    np.testing.assert_allclose(h.sum(axis=2), 0.0, atol=1e-12)           # zero-sum over experts, per mask
    assert abs(h.std() - 1.0) < 0.05                                      # unit variance over the population
    per_expert = h.mean(axis=(0, 1, 3))
    assert np.abs(per_expert).max() < 0.04                                # no expert gains on average (3,000 images: sd 0.01)
    # the mask term varies across the masks of one image: the best expert differs between masks
    best = h[..., 0].argmax(axis=2)                                       # [images, C] for one category
    assert np.mean([np.unique(b).size > 1 for b in best]) > 0.9


def test_the_ground_truth_is_a_function_of_what_a_router_sees():
    """Within an image, two queries of one super-category get the same best expert per mask; the masks differ."""
    chunks = list(iter_synth_chunks("tiny", seed=1))
    from qmsr_oracle.synth.labels import _LABEL_GROUP
    same, seen = 0, 0
    varies = []
    for c in chunks:
        for i in np.unique(c.sample_image):
            s = np.flatnonzero(c.sample_image == i)
            best = [c.visible_expert[c.iou_offsets[j]:c.iou_offsets[j + 1]] for j in s]
            gain = [c.visible_gain[c.iou_offsets[j]:c.iou_offsets[j + 1]] for j in s]
            varies.append(np.unique(best[0][gain[0] > 0]).size > 1 if (gain[0] > 0).sum() > 1 else None)
            for a in range(len(s)):
                for b in range(a + 1, len(s)):
                    if _LABEL_GROUP[c.sample_query[s[a]]] == _LABEL_GROUP[c.sample_query[s[b]]]:
                        seen += 1
                        same += np.array_equal(best[a], best[b])
            for g in gain:
                assert np.all(g >= 0) and not np.signbit(g).any()        # the best effect, no signed zeros
    assert seen == 0 or same == seen
    v = [x for x in varies if x is not None]
    assert v and np.mean(v) > 0.5


def test_the_knob_sets_how_much_a_visible_rule_gains(tmp_path):
    """On a v2 world the visible rule beats Raw clearly; with the knob at 0 it does not."""

    cells = (Cell("test", "COU", 150, 0), Cell("test", "UIIS10K", 150, 0))
    gains = {}
    for v in (0.0, 0.8):
        preset = Preset("v2", 128, "float32", cells, model=(("visible_share", v),))
        path = synth.generate(preset, seed=0, out=tmp_path / f"v{v}.h5")
        with open_cache(path) as c:
            expert, _ = c.visible_ground_truth()
        st = load_stats(path)
        samples = st.select("test")
        rows, _ = st.pairs_of(samples)
        _, offsets = st.pairs_of(samples)
        raw = ndcg_at_k(st.a[rows, 0], st.iou[rows], offsets, k=10)
        rule = ndcg_at_k(rule_scores(st, rows, expert, 1.0), st.iou[rows], offsets, k=10)
        d = rule - raw
        gains[v] = (float(np.nanmean(d)), float(np.nanstd(d) / np.sqrt(d.size)))
    assert gains[0.8][0] > 4 * gains[0.8][1] and gains[0.8][0] > 0.03
    assert gains[0.0][0] < gains[0.8][0] / 3


def test_rule_scores_are_the_cosines_of_the_fused_features():
    """The study's Gram-based score equals cos((1 - rho) R + rho E, T) from the features."""
    chunks = list(iter_synth_chunks("tiny", seed=2))
    st = synth.synth_stats("tiny", seed=2)
    expert = np.concatenate([c.visible_expert for c in chunks])
    raw = np.concatenate([c.raw for c in chunks]).astype(np.float64)
    exp = np.concatenate([c.experts for c in chunks]).astype(np.float64)
    text = chunks[0].queries.text.astype(np.float64)
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    rows = np.arange(st.iou.size)
    cand = st.pair_candidate
    q = np.repeat(st.sample_query, np.diff(st.iou_offsets))
    for rho in (0.0, 0.3, 1.0):
        f = (1 - rho) * unit(raw[cand]) + rho * unit(exp[cand, expert])
        want = np.einsum("nd,nd->n", unit(f), unit(text[q]))
        np.testing.assert_allclose(rule_scores(st, rows, expert, rho), want, atol=2e-6)


def test_the_cache_records_the_version_and_the_ground_truth(tmp_path, capsys):
    assert main(["synth", "--preset", "tiny", "--out", str(tmp_path / "v2.h5"), "--quiet"]) == 0
    assert main(["synth", "--preset", "tiny", "--generator-version", "1", "--out", str(tmp_path / "v1.h5"),
                 "--quiet"]) == 0
    assert main(["synth", "--preset", "tiny", "--visible-share", "0.3", "--out", str(tmp_path / "v03.h5"),
                 "--quiet"]) == 0
    with h5py.File(tmp_path / "v2.h5") as f:
        assert f.attrs["generator_version"] == 2 and f.attrs["visible_share"] == base_model(2).visible_share
        n_pairs = f["samples/iou"].shape[0]
        assert f["samples/visible_expert"].shape == f["samples/visible_gain"].shape == (n_pairs,)
    with h5py.File(tmp_path / "v03.h5") as f:
        assert f.attrs["visible_share"] == 0.3
    with open_cache(tmp_path / "v1.h5") as c:
        assert c.generator_version == 1 and c.visible_ground_truth() is None
    with open_cache(tmp_path / "v2.h5") as c:
        e, g = c.visible_ground_truth()
        assert e.dtype == np.int64 and g.dtype == np.float32 and e.max() < len(EXPERTS)
        chunks = list(iter_synth_chunks("tiny", seed=0))
        np.testing.assert_array_equal(e, np.concatenate([ch.visible_expert for ch in chunks]))
        np.testing.assert_array_equal(g, np.concatenate([ch.visible_gain for ch in chunks]))
    # the cache's other readers do not care
    assert load_stats(tmp_path / "v2.h5").n_samples == load_stats(tmp_path / "v1.h5").n_samples


@pytest.mark.parametrize("argv, message", [
    (["--visible-share", "1"], "--visible-share: expected a number in [0, 1)"),
    (["--visible-share", "nan"], "--visible-share: expected a number in [0, 1)"),
    (["--visible-share", "x"], "--visible-share: expected a number in [0, 1)"),
    (["--generator-version", "3"], "--generator-version: invalid choice"),
    (["--generator-version", "1", "--visible-share", "0.5"], "`--visible-share` needs `--generator-version 2`"),
])
def test_bad_synth_arguments_get_one_line(tmp_path, capsys, argv, message):
    try:
        rc = main(["synth", "--preset", "tiny", "--out", str(tmp_path / "x.h5"), *argv])
    except SystemExit as exc:          # argparse's refusals
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "x.h5").exists()


def test_a_broken_ground_truth_names_its_dataset(tmp_path):
    path = tmp_path / "v2.h5"
    synth.generate("tiny", seed=0, out=path)
    with h5py.File(path, "r+") as f:
        f["samples/visible_expert"][3] = len(EXPERTS)
    with open_cache(path) as c, pytest.raises(ValueError, match=r"samples/visible_expert.*row 3"):
        c.visible_ground_truth()
    with h5py.File(path, "r+") as f:
        del f["samples/visible_gain"]
    with open_cache(path) as c, pytest.raises(ValueError, match="samples/visible_gain"):
        c.visible_ground_truth()


def test_the_writer_checks_the_ground_truth(tmp_path):
    with CacheWriter(tmp_path / "c.h5", experts=["a", "b"], dim=3) as w:
        w.add_images(np.ones((2, 3)), np.ones((2, 2, 3)), [2])
        w.add_queries(np.ones((1, 3)), ["crab"])
        with pytest.raises(ValueError, match="go together"):
            w.add_samples([0], [0], [0.5, 0.0], visible_expert=[0, 1])
        with pytest.raises(ValueError, match=r"`visible_expert` row 1"):
            w.add_samples([0], [0], [0.5, 0.0], visible_expert=[0, 2], visible_gain=[0.1, 0.0])
        with pytest.raises(ValueError, match="one value per IoU"):
            w.add_samples([0], [0], [0.5, 0.0], visible_expert=[0], visible_gain=[0.1])
        with pytest.raises(ValueError, match="required attribute"):
            w.set_attributes(version=2)
        w.set_attributes(generator_version=2)
        w.add_samples([0], [0], [0.5, 0.0], visible_expert=[1, 0], visible_gain=[0.1, 0.0])
    with open_cache(tmp_path / "c.h5") as c:
        assert c.generator_version == 2
        e, g = c.visible_ground_truth()
        assert e.tolist() == [1, 0] and g.tolist() == pytest.approx([0.1, 0.0])
