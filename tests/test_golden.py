"""What the code computes, pinned (issue 23): golden numbers, and certification re-derived inside the test.

* The statistics and the targets of two small fixed caches
  (``tests/data/golden/``) equal the committed golden arrays bit for bit
  (regenerated only by ``python -m tests.golden regenerate``, with the reason
  in the commit message; the surrogate's bits are compared where torch is the
  version that recorded them).
* Certification is recomputed here from the features: every realised weight
  row is fused and re-scored from the cache (raw h5py, this file's own
  NDCG@10), and a sample is certified exactly when that NDCG reaches its
  bound within ``CERTIFY_TOL``; samples are never chosen by the run's flag.
* ``CERTIFY_TOL`` on both sides: a realised NDCG made to fall short of the
  bound by 0.5e-12 still certifies; by 2e-12 it does not, and the sample
  is bounded with that gap.
"""

from __future__ import annotations

import types

import h5py
import numpy as np
import pytest

from qmsr_oracle.cli import main
from qmsr_oracle.oracle import CERTIFY_TOL
from tests import golden


def _torch_matches(recorded) -> bool:
    try:
        return golden.torch_version() == str(recorded)
    except ImportError:
        return False


@pytest.fixture(scope="module")
def computed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("golden")
    return {name: golden.compute(name, folder) for name in golden.CACHES}, folder


@pytest.mark.parametrize("name", sorted(golden.CACHES))
def test_statistics_and_targets_equal_the_goldens_bit_for_bit(computed, name):
    got, want = computed[0][name], golden.load(name)
    recorded_torch = want.pop("torch_version")
    if not _torch_matches(recorded_torch):
        got = {k: v for k, v in got.items() if not k.startswith("surrogate-")}
        want = {k: v for k, v in want.items() if not k.startswith("surrogate-")}
    assert sorted(got) == sorted(want)
    for key in want:
        assert got[key].dtype == want[key].dtype and got[key].shape == want[key].shape, key
        assert got[key].tobytes() == want[key].tobytes(), key  # bitwise, NaN and -0.0 included
    assert any(k.startswith("exact-unrestricted/") for k in want) and "stats/stats/gram" in want


def _unit(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.sqrt(np.sum(x * x, axis=-1, keepdims=True))


def _ndcg10(scores, iou):
    """This test's own NDCG@10: linear IoU gains, discount 1/log2(r + 2), ties kept in candidate order."""
    order = np.argsort(-scores, kind="stable")
    disc = 1.0 / np.log2(np.arange(2, 12))
    dcg = float(np.sum(iou[order][:10] * disc[:min(10, iou.size)]))
    ideal = np.sort(iou)[::-1][:10]
    idcg = float(np.sum(ideal * disc[:ideal.size]))
    return dcg / idcg if idcg > 0 else float("nan")


def recomputed_ndcg(cache_path, targets_path):
    """NDCG@10 of each sample's realised weights, fused and scored from the cache's features here."""
    with h5py.File(cache_path, "r") as c, h5py.File(targets_path, "r") as t:
        cand = c["images/candidate_offsets"][()]
        raw, experts = _unit(c["candidates/raw"][()]), _unit(c["candidates/experts"][()])
        text = _unit(c["queries/text"][()])
        s_img, s_q = c["samples/image"][()], c["samples/query"][()]
        iou, iou_off = c["samples/iou"][()].astype(np.float64), c["samples/iou_offsets"][()]
        index, off, w = t["samples/index"][()], t["pairs/offsets"][()], t["pairs/weights"][()]
        out = np.full(index.size, np.nan)
        for i, s in enumerate(index):
            r0, r1 = cand[s_img[s]], cand[s_img[s] + 1]
            ws = w[off[i]:off[i + 1]]
            fused = (1.0 - ws.sum(axis=1))[:, None] * raw[r0:r1] + np.einsum("ne,ned->nd", ws, experts[r0:r1])
            scores = _unit(fused) @ text[s_q[s]]
            out[i] = _ndcg10(scores, iou[iou_off[s]:iou_off[s + 1]])
    return out


@pytest.mark.parametrize("name", sorted(golden.CACHES))
@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_certified_exactly_when_the_rescored_weights_reach_the_bound(computed, name, space):
    folder = computed[1]
    path = folder / f"{name}-exact-{space}.h5"
    realised = recomputed_ndcg(golden.cache_path(name), path)
    with h5py.File(path, "r") as t:
        bound, certified = t["samples/bound@10"][()], t["samples/certified"][()]
        ndcg = t["samples/ndcg@10"][()]
    scored = np.isfinite(realised)
    assert scored.sum() >= 10
    # the file's own NDCG is the re-scored one (float order aside), and certification is the bound reached
    assert np.allclose(ndcg[scored], realised[scored], rtol=0, atol=1e-12)
    reached = realised[scored] >= bound[scored] - CERTIFY_TOL - 1e-14
    assert np.array_equal(certified[scored], reached)
    assert reached.sum() >= 10  # a real certificate on these caches, not a vacuous equality


class _ShortOf:
    """``metrics`` as the exact solver sees it, its realised NDCG made to fall ``delta`` short of ``ref``."""

    def __init__(self, metrics, ref, delta):
        self._m, self._ref, self._delta = metrics, ref, delta

    def __getattr__(self, name):
        return getattr(self._m, name)

    def dcg_at_k(self, scores, gain, offsets, **kw):
        d = self._m.dcg_at_k(scores, gain, offsets, **kw)
        ref = self._ref[: d.size]
        return np.where(np.isfinite(ref) & (ref > 0), d * (1.0 - self._delta / np.where(ref > 0, ref, 1.0)), d)


@pytest.mark.parametrize("delta,certified", [(5e-13, True), (2e-12, False)])
def test_certify_tol_on_both_sides(monkeypatch, delta, certified):
    import qmsr_oracle.oracle._exact as _exact
    from qmsr_oracle import load_stats, parse_space, solve_space

    assert CERTIFY_TOL == 1e-12
    stats = load_stats(golden.cache_path("k3"), split="all")
    space = parse_space("unrestricted", stats.experts)
    ref = solve_space(stats, space)
    base = np.asarray(ref.summary.per_sample["ndcg@10"], dtype=float)
    assert np.all(np.abs(base[ref.certified] - ref.bound[ref.certified]) < 1e-14)  # at the bound, to rounding
    monkeypatch.setattr(_exact, "metrics", _ShortOf(_exact.metrics, base, delta))
    run = solve_space(stats, space)
    scored = np.isfinite(run.bound)
    assert scored.sum() >= 5
    assert np.all(run.certified[scored] == certified), (delta, run.certified)
    if not certified:
        assert run.n_certified == 0 and run.n_bounded == int(scored.sum())
