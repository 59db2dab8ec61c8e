"""The ``stress`` preset (a hard world for the surrogate) and the surrogate's vertex starts."""

from __future__ import annotations

import re

import numpy as np
import pytest

from qmsr_oracle.synth import PRESETS
from qmsr_oracle.synth.generator import synth_stats
from qmsr_oracle.synth.model import base_model
from qmsr_oracle.synth.presets import STRESS_MODEL, Cell, Preset
from solvers.surrogate import solve_surrogate
from tests.test_surrogate import realistic, ref_ndcg, ref_scores


def _few(model):
    """A few test samples of a world, at the stress preset's dimension (its geometry needs D > 122)."""
    cells = (Cell("test", "COU", 6, 0), Cell("test", "UIIS10K", 6, 0))
    return synth_stats(Preset("few", PRESETS["stress"].dim, "float32", cells, model=model), seed=0)


@pytest.fixture(scope="module")
def worlds():
    return {"calibrated": _few(()), "stress": _few(STRESS_MODEL)}


def test_calibrated_presets_use_the_calibrated_model_unchanged():
    # their output must not change: the generator gets the very same parameters object
    for name, preset in PRESETS.items():
        if name not in ("stress", "misrank"):          # the two worlds not calibrated to the paper
            assert preset.model == () and preset.latent_model() is base_model()
    assert PRESETS["stress"].latent_model() != base_model()
    assert PRESETS["misrank"].latent_model() != base_model()


def test_stress_world_has_far_experts_and_negative_cosines(worlds):
    cal, st = worlds["calibrated"], worlds["stress"]
    # raw--expert cosines: about 0.97 calibrated (module docstring of synth.model), far lower under stress
    assert np.median(cal.gram[:, 0, 1:]) > 0.9
    assert np.median(st.gram[:, 0, 1:]) < 0.7
    # raw image--text cosines: CLIP-like positive calibrated, about half negative under stress
    assert np.mean(cal.a[:, 0] < 0) < 0.05
    assert 0.25 < np.mean(st.a[:, 0] < 0) < 0.75
    # wider score intervals relative to the scores (their range over the Raw--expert segments against
    # |raw score|), and more segments along which the score is not monotone (the norm's dip)
    width = {}
    nonmono = {}
    for name, s in worlds.items():
        G, a = s.gram[s.pair_candidate], s.a
        rho = np.linspace(0.0, 1.0, 11)[:, None, None]
        num = (1 - rho) * a[None, :, :1] + rho * a[None, :, 1:]
        den2 = ((1 - rho) ** 2 * G[None, :, 0, :1] + 2 * rho * (1 - rho) * G[None, :, 0, 1:]
                + rho ** 2 * np.diagonal(G, axis1=1, axis2=2)[None, :, 1:])
        seg = num / np.sqrt(den2)                                   # [11, pairs, K]
        width[name] = np.median(np.ptp(seg, axis=(0, 2))) / np.median(np.abs(a[:, 0]))
        d = np.diff(seg, axis=0)
        nonmono[name] = np.mean(np.any(d[:-1] * d[1:] < 0, axis=0))
    assert width["stress"] > 2 * width["calibrated"]
    assert nonmono["stress"] > nonmono["calibrated"] + 0.05


def test_unknown_model_override_is_refused():
    with pytest.raises(ValueError, match=re.escape("preset `x`: `model` overrides unknown parameter `nope`")):
        Preset("x", 256, "float32", (), model=(("nope", 1.0),))


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_vertex_starts_evaluate_every_vertex(space):
    # with no step, the result is the best of Raw and the K vertices, NDCG by the loop reference
    G, a, y, mask = realistic(5, c_lo=10, c_hi=14, k=4, seed=31)
    res = solve_surrogate(G, a, y, mask, space=space, max_iter=0, vertex_starts=True, restarts=0)
    Gn, an = G.numpy(), a.numpy()
    for b in range(5):
        m = mask[b].numpy()
        vals = []
        for e in range(-1, 4):
            W = np.zeros(an.shape[1:2] + (4,))
            if e >= 0:
                W[:, e] = 1.0
            vals.append(ref_ndcg(ref_scores(Gn[b], an[b], W)[m], y[b].numpy()[m]))
        # NDCG of one ranking computed two ways: rounding only
        assert res.value[b] == pytest.approx(max(vals), abs=1e-12)
    assert res.history["ndcg"].shape[0] == 5   # Raw and four vertices


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_vertex_starts_never_worse_than_the_run_from_raw(space):
    G, a, y, mask = realistic(8, seed=32)
    opts = dict(space=space, max_iter=30, lr=0.05, restarts=0)
    base = solve_surrogate(G, a, y, mask, **opts)
    multi = solve_surrogate(G, a, y, mask, vertex_starts=True, **opts)
    ok = np.isfinite(base.value)
    assert np.all(multi.value[ok] >= base.value[ok])   # run 0 is the same run from Raw, bit for bit
    np.testing.assert_array_equal(multi.history["ndcg"][0], base.history["ndcg"][0])
