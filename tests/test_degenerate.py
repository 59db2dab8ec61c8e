"""Degenerate and edge-case inputs, end to end (issue "Reliability", part 2).

Every case of ``docs/theory/edge-cases.md`` is written as a v1 cache with raw h5py,
reduced, solved for ``raw``, ``single`` and ``unrestricted``, written as a
targets file and re-verified from the features. The certificate is compared
with an independent brute force: the reachable scores of every candidate are
computed from the float64 features (``scipy.optimize.nnls`` on the feature
matrix: the largest cosine over the cone of the features is the norm of the
projection of the text onto it, paper Eqs. 9-10; a union of points where the
features lie on a line through the origin), and every ranking of the
candidates is tested for reachability by a greedy top-down assignment with
infinitesimal steps (ties broken by candidate order).
"""

from __future__ import annotations

import itertools
import json
import math

import h5py
import numpy as np
import pytest
from scipy.optimize import nnls

from qmsr_oracle import metrics
from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.cli import main
from qmsr_oracle.oracle import CERTIFY_TOL, SEPARATION_TOL, solve_space
from qmsr_oracle.oracle._degenerate import DEGENERATE_TOL
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import targets_of_run, write_targets
from qmsr_oracle.verify import verify_targets
from tests.cachegen import write_h5_cache

SPACES = ("single", "unrestricted")

# NDCG values are ratios of sums of at most 10 products of numbers <= 1:
# two computations of the same list agree to ~1e-15.
NDCG_TOL = 1e-12
# The oracle divides a sample's gains by its largest before the search: its
# bound and the NDCG of the same list from the stored IoUs are one or two
# roundings (~2.2e-16 each) apart.
NORM_ULP = 5e-16


# --------------------------------------------------------------------------
# cache builders (raw h5py through tests.cachegen)
# --------------------------------------------------------------------------


def _write(path, images, text, samples, *, dtype="float32"):
    """A v1 cache of ``images`` [(raw [c, D], experts [c, K, D])], ``text``
    [q, D] and ``samples`` [(image, query, iou)]."""
    counts = [r.shape[0] for r, _ in images]
    K = images[0][1].shape[1]
    ious = [np.asarray(s[2], dtype=np.float32) for s in samples]
    arrays = dict(
        experts=[f"E{e}" for e in range(K)],
        candidate_offsets=np.concatenate([[0], np.cumsum(counts)]),
        raw=np.concatenate([r for r, _ in images]),
        expert_features=np.concatenate([e for _, e in images]),
        text=np.asarray(text, dtype=np.float64),
        labels=[f"q{i}" for i in range(len(text))],
        sample_image=np.array([s[0] for s in samples]),
        sample_query=np.array([s[1] for s in samples]),
        iou=np.concatenate(ious),
        iou_offsets=np.concatenate([[0], np.cumsum([v.size for v in ious])]),
    )
    return write_h5_cache(path, arrays, dtype=dtype)


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _with_cos(cos, D, rng, *, text_axis=0):
    """Unit vectors with the given cosines to the basis vector ``e_text_axis``."""
    cos = np.atleast_1d(np.asarray(cos, dtype=np.float64))
    u = rng.standard_normal((cos.size, D))
    u[:, text_axis] = 0.0
    u = _unit(u)
    out = np.sqrt(1.0 - cos**2)[:, None] * u
    out[:, text_axis] = cos
    return out


def _near(x, rng, spread):
    return x + spread * rng.standard_normal(x.shape)


def _case_one_expert(rng):
    D = 8
    raw = rng.standard_normal((6, D))
    ex = _near(raw[:, None], rng, 0.5)
    text = rng.standard_normal((2, D))
    ex[2, 0], ex[4, 0] = _near(text, rng, 0.3)  # the relevant candidates' expert turns them to the text
    return [(raw, ex)], text, [(0, 0, [0, 0.2, 0.9, 0, 0.5, 0]), (0, 1, [0.3, 0, 0, 0, 0.8, 0.1])], "float32"


def _case_one_candidate(rng):
    D = 6
    raw = rng.standard_normal((1, D))
    ex = _near(raw[:, None].repeat(3, 1), rng, 0.5)
    raw2 = rng.standard_normal((2, D))
    ex2 = _near(raw2[:, None].repeat(3, 1), rng, 0.5)
    text = rng.standard_normal((2, D))
    return [(raw, ex), (raw2, ex2)], text, [(0, 0, [0.7]), (0, 1, [0.0]), (1, 0, [0.0, 0.4])], "float32"


def _case_fewer_than_k(rng):
    D = 8
    raw = rng.standard_normal((4, D))
    ex = _near(raw[:, None].repeat(3, 1), rng, 0.6)
    raw6 = rng.standard_normal((6, D))
    ex6 = _near(raw6[:, None].repeat(3, 1), rng, 0.6)
    text = rng.standard_normal((1, D)) + raw[2]
    return [(raw, ex), (raw6, ex6)], text, [(0, 0, [0.1, 0.0, 0.8, 0.3]), (1, 0, [0, 0.5, 0, 0.7, 0.2, 0.9])], "float32"


def _case_iou_all_zero(rng):
    D = 8
    raw = rng.standard_normal((5, D))
    ex = _near(raw[:, None].repeat(3, 1), rng, 0.5)
    text = rng.standard_normal((2, D))
    return [(raw, ex)], text, [(0, 0, np.zeros(5)), (0, 1, [0, 0.4, 0, 0, 0.2]), (0, 1, np.zeros(5))], "float32"


def _case_identical_candidates(rng):
    D = 8
    raw = rng.standard_normal((1, D))
    ex = _near(raw[:, None].repeat(3, 1), rng, 0.5)
    text = rng.standard_normal((1, D)) + raw[0]
    return [(raw.repeat(6, 0), ex.repeat(6, 0))], text, [(0, 0, [0, 0.1, 0.5, 0, 0.9, 0.3])], "float32"


def _case_identical_all_raw(rng):
    D = 8
    raw = rng.standard_normal((1, D)).repeat(6, 0)
    text = rng.standard_normal((1, D)) + raw[0]
    return [(raw, raw[:, None].repeat(3, 1))], text, [(0, 0, [0, 0.1, 0.5, 0, 0.9, 0.3])], "float32"


def _case_expert_equal_raw(rng):
    D = 8
    raw = rng.standard_normal((6, D))
    ex = _near(raw[:, None].repeat(3, 1), rng, 0.5)
    ex[:, 1] = raw
    text = rng.standard_normal((1, D)) + raw[1]
    return [(raw, ex)], text, [(0, 0, [0, 0.6, 0, 0.2, 0.9, 0])], "float32"


def _case_all_experts_raw(rng):
    D = 8
    raw = rng.standard_normal((6, D))
    text = rng.standard_normal((1, D)) + raw[1]
    return [(raw, raw[:, None].repeat(3, 1))], text, [(0, 0, [0, 0.6, 0, 0.2, 0.9, 0])], "float32"


def _case_duplicates(rng):
    D = 8
    raw = rng.standard_normal((6, D))
    ex = _near(raw[:, None].repeat(3, 1), rng, 0.5)
    raw[3], ex[3] = raw[1], ex[1]
    text = rng.standard_normal((1, D)) + raw[1]
    return [(raw, ex)], text, [(0, 0, [0, 0.3, 0, 0.8, 0.1, 0])], "float32"


def _case_duplicates_all_raw(rng):
    D = 8
    raw = rng.standard_normal((6, D))
    raw[3] = raw[1]
    text = rng.standard_normal((1, D)) + raw[1]
    return [(raw, raw[:, None].repeat(2, 1))], text, [(0, 0, [0, 0.3, 0, 0.8, 0.1, 0])], "float32"


def _case_text_orthogonal(rng):
    D = 8
    raw = rng.standard_normal((6, D))
    ex = _near(raw[:, None].repeat(3, 1), rng, 0.5)
    raw[:, 0] = 0.0
    ex[:, :, 0] = 0.0
    text = np.eye(D)[:1]  # e_0: every dot product is exactly 0
    return [(raw, ex)], text, [(0, 0, [0, 0.3, 0, 0.8, 0.1, 0])], "float32"


def _case_negative_cosines(rng):
    D = 8
    raw = _with_cos(rng.uniform(-0.9, -0.2, 6), D, rng)
    ex = np.stack([_with_cos(rng.uniform(-0.9, -0.1, 3), D, rng) for _ in range(6)])
    text = np.eye(D)[:1]
    return [(raw, ex)], text, [(0, 0, [0, 0.3, 0, 0.8, 0.1, 0.6])], "float32"


def _case_singular_gram(rng):
    D = 2  # D < K + 1: every Gram is singular
    raw = rng.standard_normal((6, D))
    ex = _near(raw[:, None].repeat(3, 1), rng, 0.6)
    text = rng.standard_normal((1, D))
    return [(raw, ex)], text, [(0, 0, [0, 0.3, 0, 0.8, 0.1, 0])], "float32"


def _case_anti_raw_sinks(rng):
    """An irrelevant candidate that Raw ranks first has an expert equal to -Raw."""
    D = 8
    raw = _with_cos([0.8, 0.3, 0.25, 0.35, 0.2], D, rng)
    ex = _near(raw[:, None].repeat(2, 1), rng, 0.15)
    ex[0, 0] = -raw[0]
    return [(raw, ex)], np.eye(D)[:1], [(0, 0, [0.0, 0.5, 0.9, 0.2, 0.0])], "float32"


def _case_anti_raw_top_gain(rng):
    """The most relevant candidate reaches its -Raw vertex, above the others."""
    D = 8
    raw = _with_cos([-0.5, 0.45, 0.3], D, rng)
    ex = raw[:, None].repeat(2, 1).copy()
    ex[0, 0] = -raw[0]
    ex[0, 1] = _near(raw[0], rng, 0.05)
    return [(raw, ex)], np.eye(D)[:1], [(0, 0, [0.9, 0.4, 0.0])], "float32"


def _case_anti_raw_rises(rng):
    """A relevant candidate (not the most relevant) needs its -Raw vertex: left out."""
    D = 8
    raw = _with_cos([-0.5, 0.6, 0.3], D, rng)
    ex = raw[:, None].repeat(2, 1).copy()
    ex[0, 0] = -raw[0]
    ex[0, 1] = _near(raw[0], rng, 0.05)
    return [(raw, ex)], np.eye(D)[:1], [(0, 0, [0.5, 0.9, 0.0])], "float32"


def _case_many_anti_raw(rng):
    """Seven candidates, each with an expert equal to -Raw, positive unequal gains."""
    D = 8
    raw = _with_cos(rng.uniform(-0.8, 0.8, 7), D, rng)
    ex = raw[:, None].repeat(2, 1).copy()
    ex[:, 0] = -raw
    ex[:, 1] = _near(raw, rng, 0.1)
    return [(raw, ex)], np.eye(D)[:1], [(0, 0, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])], "float32"


def _case_origin_in_hull(rng):
    """Raw and two experts at 120 degrees in a plane: the origin is the hull's centroid."""
    D = 8
    raw = rng.standard_normal((5, D))
    ex = _near(raw[:, None].repeat(2, 1), rng, 0.4)
    u, v = _unit(rng.standard_normal((2, D)))
    v = _unit(v - (v @ u) * u)
    ang = np.array([0.0, 2.0, 4.0]) * np.pi / 3.0
    tri = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v
    raw[2], ex[2, 0], ex[2, 1] = tri
    text = rng.standard_normal((2, D)) + np.stack([raw[1], tri[0] + tri[1]])
    return [(raw, ex)], text, [(0, 0, [0.2, 0.8, 0.0, 0.3, 0]), (0, 1, [0, 0.1, 0.9, 0, 0.4])], "float32"


def _case_float16_subnormal(rng):
    """Features and text whose entries are float16 subnormals (|x| < 2**-14)."""
    D = 8
    q = 2.0**-24  # the smallest float16 subnormal; k * q is exact for |k| < 1024
    raw = rng.integers(-40, 41, (6, D)).astype(np.float64)
    raw[:, 0] = rng.integers(1, 41, 6)  # no zero vector
    ex = raw[:, None].repeat(3, 1) + rng.integers(-12, 13, (6, 3, D))
    text = raw[3:4] + rng.integers(-30, 31, (1, D))
    raw[5] *= 2.0**14  # one candidate with normal float16 values, to mix scales
    ex[5] *= 2.0**14
    return [(raw * q, ex * q)], text * q, [(0, 0, [0, 0.3, 0, 0.8, 0.1, 0.5])], "float16"


def _case_d1(rng):
    """D = 1: every feature is +-1 after normalisation; two experts flip the sign of Raw."""
    raw = np.array([[0.7], [-1.3], [2.0], [0.4], [-0.9]])
    ex = np.abs(raw)[:, None].repeat(2, 1) * np.sign(raw)[:, None]
    ex[1, 0] *= -1.0  # -Raw
    ex[3, 1] *= -1.0  # -Raw
    return [(raw, ex * 1.5)], np.array([[2.0]]), [(0, 0, [0.0, 0.6, 0.2, 0.0, 0.9])], "float32"


def _case_zero_candidates(rng):
    """A sample on an image without candidates, next to an ordinary one."""
    D = 6
    raw = rng.standard_normal((4, D))
    ex = _near(raw[:, None].repeat(2, 1), rng, 0.5)
    empty = (np.zeros((0, D)), np.zeros((0, 2, D)))
    return [empty, (raw, ex)], rng.standard_normal((2, D)), [(0, 0, []), (1, 1, [0, 0.7, 0.2, 0]), (0, 1, [])], "float32"


CASES = {
    "one_expert": _case_one_expert,
    "one_candidate": _case_one_candidate,
    "fewer_than_k": _case_fewer_than_k,
    "iou_all_zero": _case_iou_all_zero,
    "identical_candidates": _case_identical_candidates,
    "identical_all_raw": _case_identical_all_raw,
    "expert_equal_raw": _case_expert_equal_raw,
    "all_experts_raw": _case_all_experts_raw,
    "duplicates": _case_duplicates,
    "duplicates_all_raw": _case_duplicates_all_raw,
    "text_orthogonal": _case_text_orthogonal,
    "negative_cosines": _case_negative_cosines,
    "singular_gram": _case_singular_gram,
    "anti_raw_sinks": _case_anti_raw_sinks,
    "anti_raw_top_gain": _case_anti_raw_top_gain,
    "anti_raw_rises": _case_anti_raw_rises,
    "origin_in_hull": _case_origin_in_hull,
    "float16_subnormal": _case_float16_subnormal,
    "d1": _case_d1,
    "many_anti_raw": _case_many_anti_raw,
    "zero_candidates": _case_zero_candidates,
}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """name -> (path, stats); each case with its own seed."""
    root = tmp_path_factory.mktemp("degenerate")
    out = {}
    for i, (name, make) in enumerate(CASES.items()):
        images, text, samples, dtype = make(np.random.default_rng(1000 + i))
        path = _write(root / f"{name}.h5", images, text, samples, dtype=dtype)
        out[name] = (path, reduce_cache(path))
    return out


# --------------------------------------------------------------------------
# the independent reference
# --------------------------------------------------------------------------


def _features(path):
    """Unit float64 features straight from the file: per sample (V [c, K+1, D], t [D], iou [c])."""
    with h5py.File(path, "r") as f:
        raw = f["candidates/raw"][()].astype(np.float64)
        ex = f["candidates/experts"][()].astype(np.float64)
        text = _unit(f["queries/text"][()].astype(np.float64))
        off = f["images/candidate_offsets"][()]
        img, qry = f["samples/image"][()], f["samples/query"][()]
        ioff, iou = f["samples/iou_offsets"][()], f["samples/iou"][()].astype(np.float64)
    V = _unit(np.concatenate([raw[:, None], ex], axis=1))
    return [(V[off[i]:off[i + 1]], text[q], iou[ioff[s]:ioff[s + 1]]) for s, (i, q) in enumerate(zip(img, qry))]


def _cone_pieces(V, t):
    """Reachable cosines with ``t`` over the convex hull of the rows of ``V``.

    The directions of the hull's non-zero points are those of the cone of
    the rows; without a line through the origin the cosines over it form the
    closed interval ``[lo, hi]``, ``hi`` the norm of the projection of ``t``
    onto the cone (NNLS residual ``r``: ``hi = sqrt(1 - r^2)``) when a vertex
    cosine is positive, else the best vertex (``-cos`` is quasi-concave).
    Rows all on one line: the set of the vertex cosines (points).
    """
    c = V @ t
    along = V @ V[0]
    if np.all(np.abs(np.abs(along) - 1.0) <= 1e-12):
        # one dot product for all (a matrix product may round equal rows differently)
        c0 = float(V[0] @ t)
        return [(x, x) for x in np.unique(np.sign(along) * c0)]
    hi = math.sqrt(max(0.0, 1.0 - nnls(V.T, t)[1] ** 2)) if c.max() > 0 else c.max()
    lo = -math.sqrt(max(0.0, 1.0 - nnls(V.T, -t)[1] ** 2)) if c.min() < 0 else c.min()
    return [(lo, hi)]


def _pieces(V, t, space):
    """Reachable scores of one candidate (``V`` [K+1, D]) as a list of closed pieces."""
    if space == "raw":
        c = float(V[0] @ t)
        return [(c, c)]
    if space == "single":  # the union of the Raw-expert segments
        return [p for k in range(1, V.shape[0]) for p in _cone_pieces(V[[0, k]], t)]
    return _cone_pieces(V, t)


def _best_ndcg(pieces, gain, k=10):
    """Brute force: the best NDCG@k over every reachable full ranking (n <= 7).

    A ranking is reachable iff the greedy top-down assignment of the largest
    allowed score succeeds: an item may tie the previous one only when its
    index is larger (candidate order breaks ties), else it must be strictly
    below; a score ``(v, s)`` stands for ``v - s * eps`` with an
    infinitesimal ``eps``. Keeping every score as high as possible never
    hurts the items below, so the greedy decides feasibility exactly.
    """
    n = len(pieces)
    m = min(k, n)
    disc = 1.0 / np.log2(np.arange(m) + 2.0)
    idcg = np.sort(gain)[::-1][:m] @ disc
    if idcg == 0:
        return float("nan")
    best = -np.inf
    for perm in itertools.permutations(range(n)):
        v, lev, prev = math.inf, 0, -1
        for i in perm:
            cap = lev if i > prev else lev + 1
            pick = None
            for lo, hi in pieces[i]:
                if hi < v:
                    c = (hi, 0)
                elif (cap == 0 and v >= lo) or (cap > 0 and v > lo):
                    c = (v, cap)
                else:
                    continue
                if pick is None or c[0] > pick[0] or (c[0] == pick[0] and c[1] < pick[1]):
                    pick = c
            if pick is None:
                break
            v, lev, prev = pick[0], pick[1], i
        else:
            best = max(best, float(gain[list(perm[:m])] @ disc))
    return best / idcg


def _reference(path, space):
    return np.array([_best_ndcg([_pieces(V[c], t, space) for c in range(V.shape[0])], y)
                     for V, t, y in _features(path)])


def _stable_ndcg(scores, iou, k=10):
    """NDCG@k with ties by candidate order, from the definition (closed form)."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))[:k]
    disc = 1.0 / np.log2(np.arange(len(order)) + 2.0)
    idcg = np.sort(iou)[::-1][:k] @ disc
    return float(np.asarray(iou)[order] @ disc / idcg) if idcg > 0 else float("nan")


# --------------------------------------------------------------------------
# the generic end-to-end check
# --------------------------------------------------------------------------


def _solve_and_check(path, stats, space, tmp_path):
    """Solve, write, verify, and check every invariant; returns (run, raw run, reference)."""
    run = solve_space(stats, parse_space(space, stats.experts), split="all")
    raw = solve_space(stats, parse_space("raw", stats.experts), split="all")
    ref = _reference(path, space)
    scored = np.isfinite(raw.ndcg)
    cert = run.certified
    # unscored samples: NaN everywhere, counted in n_samples only
    assert run.summary.n_samples == raw.summary.n_samples == len(ref)
    assert run.summary.n_scored == int(scored.sum())
    assert np.all(np.isnan(run.ndcg[~scored])) and not np.any(cert & ~scored)
    assert np.all(np.isnan(run.bound[~scored]))
    # every scored sample is certified or bounded, and the status says which
    assert run.n_certified == int(cert.sum()) and run.n_bounded == int(scored.sum() - cert.sum())
    assert run.n_degenerate + run.n_uncertified <= run.n_bounded
    assert run.status == ("degenerate" if run.n_degenerate else "uncertified" if run.n_uncertified
                          else "bounded" if run.n_bounded else "optimal")
    # the certificate: realised reaches certified, >= Raw, == the brute force
    assert np.all(run.ndcg[cert] >= run.bound[cert] - CERTIFY_TOL)
    np.testing.assert_allclose(run.ndcg[cert], run.bound[cert], rtol=0, atol=NDCG_TOL)
    assert np.all(run.bound[cert] >= raw.ndcg[cert] - NDCG_TOL)
    np.testing.assert_allclose(run.bound[cert], ref[cert], rtol=0, atol=NDCG_TOL)
    # bounded: the bound (where proven) is above the optimum, the realised value below it
    fin = scored & np.isfinite(run.bound)
    assert np.all(run.bound[fin] >= ref[fin] - NDCG_TOL)
    assert np.all(run.ndcg[scored] <= ref[scored] + NDCG_TOL)
    # a bounded sample is never below Raw (issue 20 §4: a degenerate one gets the best weights known, not Raw),
    # and the brute force is never below Raw
    out = scored & ~cert
    assert np.all(run.ndcg[out] >= raw.ndcg[out] - NDCG_TOL)
    assert np.all(ref[scored] >= raw.ndcg[scored] - NDCG_TOL)
    # Raw's NDCG from the definition, ties by candidate order
    for s, (V, t, y) in enumerate(_features(path)):
        r0, r1 = raw.pair_offsets[s], raw.pair_offsets[s + 1]
        assert _stable_ndcg(raw.scores[r0:r1], y) == pytest.approx(raw.ndcg[s], abs=NDCG_TOL, nan_ok=True)
    # feasible weights, and the targets file re-scores from the features
    W = run.weights
    assert np.all(W >= 0) and np.all(W.sum(axis=1) <= 1 + 1e-12)  # 1e-12: rounding of a K-term sum
    if space == "single":
        assert np.all((W > 0).sum(axis=1) <= 1)
    report = verify_targets(path, write_targets(targets_of_run(run, cache_path=path), tmp_path / f"{space}.h5"))
    assert report.ok, report.verdict
    return run, raw, ref


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.parametrize("case", sorted(CASES))
def test_certificate_matches_realised_and_brute_force(built, tmp_path, case, space):
    path, stats = built[case]
    _solve_and_check(path, stats, space, tmp_path)


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.parametrize("case", sorted(CASES))
def test_sampled_actions_never_beat_the_certificate(built, case, space):
    """Random actions per candidate (dense sampling) stay at or below the bound and the brute force."""
    path, stats = built[case]
    run = solve_space(stats, parse_space(space, stats.experts), split="all")
    ref = _reference(path, space)
    rng = np.random.default_rng(7)
    feats = _features(path)
    V = np.concatenate([f[0] for f in feats])
    T = np.concatenate([np.repeat(f[1][None], f[0].shape[0], 0) for f in feats])
    n, K1 = V.shape[:2]
    cert = np.isfinite(run.bound)
    for _ in range(100):
        if space == "single":
            lam = np.zeros((n, K1))
            rho = rng.choice([0.0, 0.25, 0.5, 0.75, 1.0, rng.random()], size=n)
            k = rng.integers(1, K1, n)
            lam[:, 0] = 1.0 - rho
            lam[np.arange(n), k] += rho
        else:
            lam = rng.dirichlet(np.full(K1, 0.4), size=n)
        F = np.einsum("nk,nkd->nd", lam, V)
        norm = np.linalg.norm(F, axis=1)
        ok = norm > 1e-9  # skip the origin, where the cosine is undefined
        s = np.where(ok, np.einsum("nd,nd->n", F, T) / np.where(ok, norm, 1.0), -2.0)
        # equal features give scores 1 ulp apart here (summation order): round
        # that noise away, or it breaks ties the certificate rightly keeps
        s = np.round(s, 12)
        nd = metrics.ndcg_at_k(s, run.iou, run.pair_offsets, k=10)
        fin = np.isfinite(nd)
        # samples where no sampled action hit the origin
        keep = np.bincount(np.repeat(np.arange(run.samples.size), np.diff(run.pair_offsets)),
                           weights=~ok, minlength=run.samples.size) == 0
        assert np.all(nd[fin & keep] <= ref[fin & keep] + NDCG_TOL)
        assert np.all(nd[cert & keep] <= run.bound[cert & keep] + NDCG_TOL)


# --------------------------------------------------------------------------
# what each case must do (docs/theory/edge-cases.md)
# --------------------------------------------------------------------------


def _runs(built, case):
    path, stats = built[case]
    return {sp: solve_space(stats, parse_space(sp, stats.experts), split="all") for sp in ("raw", *SPACES)}


def test_one_expert_single_equals_unrestricted(built):
    """K = 1: the hull of Raw and one expert is the single segment."""
    r = _runs(built, "one_expert")
    assert r["single"].status == r["unrestricted"].status == "optimal"
    np.testing.assert_allclose(r["single"].bound, r["unrestricted"].bound, rtol=0, atol=NDCG_TOL)
    assert np.any(r["single"].bound > r["raw"].ndcg)  # the instance is not trivial


def test_one_candidate_is_perfect_or_unscored(built):
    r = _runs(built, "one_candidate")
    for sp in SPACES:
        np.testing.assert_array_equal(r[sp].bound[[0, 1]], [1.0, np.nan])
        np.testing.assert_array_equal(r[sp].ndcg[[0, 1]], [1.0, np.nan])
        assert r[sp].margin[0] == np.inf  # nothing to separate
        assert r[sp].summary.n_scored == 2 and r[sp].summary.n_samples == 3


def test_fewer_candidates_than_k_use_every_rank(built):
    """n < k: IDCG and DCG run over all n ranks (an ideal list scores 1)."""
    path, stats = built["fewer_than_k"]
    r = _runs(built, "fewer_than_k")
    for s, (V, t, y) in enumerate(_features(path)):
        n = y.size
        assert n < 10
        disc = 1.0 / np.log2(np.arange(n) + 2.0)
        order = np.lexsort((np.arange(n), -r["raw"].scores[r["raw"].pair_offsets[s]:r["raw"].pair_offsets[s + 1]]))
        assert r["raw"].ndcg[s] == pytest.approx(y[order] @ disc / (np.sort(y)[::-1] @ disc), abs=NDCG_TOL)


def test_all_zero_iou_is_unscored_and_counted(built, capsys):
    path, stats = built["iou_all_zero"]
    r = _runs(built, "iou_all_zero")
    for sp in ("raw", *SPACES):
        run = r[sp]
        assert run.summary.n_samples == 3 and run.summary.n_scored == 1
        assert np.isnan(run.ndcg[[0, 2]]).all() and np.isfinite(run.ndcg[1])
        for key, values in run.summary.per_sample.items():
            assert np.isnan(values[[0, 2]]).all(), key
            assert run.summary.metrics[key] == values[1]  # the mean runs over scored samples only
        if sp != "raw":
            assert np.isnan(run.bound[[0, 2]]).all() and run.mean_bound == run.bound[1]
            assert run.status == "optimal"  # an unscored sample is not "uncertified"
            # unscored samples keep Raw
            rows = np.r_[run.pair_offsets[0]:run.pair_offsets[1], run.pair_offsets[2]:run.pair_offsets[3]]
            assert np.all(run.weights[rows] == 0)
    code = main(["solve", "--cache", str(path), "--space", "single", "--split", "all", "--json", "--quiet"])
    obj = json.loads(capsys.readouterr().out)
    assert code == 0 and obj["n_samples"] == 3 and obj["n_scored"] == 1
    assert obj["bound@10"] == pytest.approx(r["single"].bound[1], abs=NDCG_TOL)


def test_all_samples_unscored_gives_null_metrics(tmp_path, capsys):
    rng = np.random.default_rng(3)
    raw = rng.standard_normal((4, 6))
    path = _write(tmp_path / "zero.h5", [(raw, _near(raw[:, None].repeat(2, 1), rng, 0.3))],
                  rng.standard_normal((1, 6)), [(0, 0, np.zeros(4))])
    stats = reduce_cache(path)
    run = solve_space(stats, parse_space("unrestricted", stats.experts), split="all")
    assert run.summary.n_scored == 0 and math.isnan(run.mean_bound) and run.status == "optimal"
    assert all(math.isnan(v) for v in run.summary.metrics.values())
    code = main(["solve", "--cache", str(path), "--space", "unrestricted", "--split", "all", "--json", "--quiet"])
    obj = json.loads(capsys.readouterr().out)
    assert code == 0 and obj["n_scored"] == 0 and obj["bound@10"] is None
    assert all(v is None for v in obj["metrics"].values())


def test_identical_candidates(built):
    """Identical candidates have identical intervals: with width any order is reachable;
    without (every expert = Raw) they all tie and candidate order decides."""
    r = _runs(built, "identical_candidates")
    for sp in SPACES:
        assert r[sp].bound[0] == 1.0 and r[sp].ndcg[0] == 1.0
    r = _runs(built, "identical_all_raw")
    y = np.array([0, 0.1, 0.5, 0, 0.9, 0.3], dtype=np.float32).astype(np.float64)  # as stored
    disc = 1.0 / np.log2(np.arange(6) + 2.0)
    index_order = y @ disc / (np.sort(y)[::-1] @ disc)
    for sp in ("raw", *SPACES):
        assert np.all(r[sp].scores == r[sp].scores[0])
        assert r[sp].ndcg[0] == pytest.approx(index_order, abs=NDCG_TOL)
        if sp != "raw":
            assert r[sp].bound[0] == pytest.approx(index_order, abs=NDCG_TOL)
            assert r[sp].margin[0] == 0.0 and r[sp].n_tight == 1  # forced ties: realised by the tie-break


def test_expert_equal_to_raw_adds_nothing(built):
    """An expert identical to Raw contributes a zero-width segment: the bound is that of the other experts."""
    path, stats = built["expert_equal_raw"]
    for sp in SPACES:
        full = solve_space(stats, parse_space(sp, stats.experts), split="all")
        rest = solve_space(stats, parse_space(sp, stats.experts, experts=["E0", "E2"]), split="all")
        np.testing.assert_allclose(full.bound, rest.bound, rtol=0, atol=NDCG_TOL)
        only = solve_space(stats, parse_space(sp, stats.experts, experts=["E1"]), split="all")
        raw = solve_space(stats, parse_space("raw", stats.experts), split="all")
        # gains are normalised per sample before the search: one rounding (NORM_ULP) apart
        np.testing.assert_allclose(only.bound, raw.ndcg, rtol=0, atol=NORM_ULP)
        assert np.all(only.weights == 0) and only.status == "optimal"  # nothing to move


def test_every_expert_equal_to_raw_is_a_zero_width_interval(built):
    path, stats = built["all_experts_raw"]
    from solvers.intervals import hull_intervals, segment_intervals

    G, a = stats.gram[stats.pair_candidate], stats.a
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    for f in (hull_intervals, segment_intervals):
        iv = f(G, a, tol=DEGENERATE_TOL)
        np.testing.assert_array_equal(iv.lo, raw)
        np.testing.assert_array_equal(iv.hi, raw)
    r = _runs(built, "all_experts_raw")
    for sp in SPACES:
        np.testing.assert_allclose(r[sp].bound, r["raw"].ndcg, rtol=0, atol=NORM_ULP)
        np.testing.assert_array_equal(r[sp].scores, r["raw"].scores)
        assert r[sp].status == "optimal"


def test_duplicate_candidates_tie_by_candidate_order(built):
    """Duplicates 1 and 3 (IoU 0.3 < 0.8): with zero width the earlier one ranks first
    wherever they tie; with width either order is reachable."""
    y = np.array([0, 0.3, 0, 0.8, 0.1, 0], dtype=np.float32).astype(np.float64)  # as stored
    r = _runs(built, "duplicates_all_raw")
    s = r["raw"].scores
    assert s[1] == s[3]
    for sp in ("raw", *SPACES):
        assert r[sp].ndcg[0] == pytest.approx(_stable_ndcg(s, y), abs=NDCG_TOL)
        order = metrics.ranking(r[sp].scores, r[sp].pair_offsets)
        assert order[1] < order[3]
    swapped = s.copy()
    swapped[[1, 3]] = s[1] + np.array([0.0, 1e-6])  # what the tie-break forbids
    assert r["single"].bound[0] < _stable_ndcg(swapped, y)
    r = _runs(built, "duplicates")
    for sp in SPACES:
        order = metrics.ranking(r[sp].scores, r[sp].pair_offsets)
        assert order[3] < order[1]  # the more relevant duplicate rises above its twin
        assert r[sp].bound[0] == 1.0


def test_text_orthogonal_to_every_feature(built):
    """cos = 0 for every action: all candidates tie at 0 and candidate order decides."""
    r = _runs(built, "text_orthogonal")
    y = np.array([0, 0.3, 0, 0.8, 0.1, 0], dtype=np.float32).astype(np.float64)  # as stored
    for sp in ("raw", *SPACES):
        assert np.all(r[sp].scores == 0.0)
        assert r[sp].ndcg[0] == pytest.approx(_stable_ndcg(np.zeros(6), y), abs=NDCG_TOL)
    for sp in SPACES:
        assert r[sp].bound[0] == pytest.approx(r[sp].ndcg[0], abs=NORM_ULP) and r[sp].n_tight == 1
        assert np.all(r[sp].weights == 0) and r[sp].certified[0]


def test_negative_cosines(built):
    r = _runs(built, "negative_cosines")
    for sp in SPACES:
        assert np.all(r[sp].scores < 0)
        assert r[sp].bound[0] > r["raw"].ndcg[0]
    assert r["single"].bound[0] <= r["unrestricted"].bound[0] + NDCG_TOL


def test_singular_gram(built):
    """D = 2 < K + 1 = 4: the NNLS handles dependent columns; nothing is degenerate."""
    path, stats = built["singular_gram"]
    assert np.all(np.linalg.matrix_rank(stats.gram) == 2)
    r = _runs(built, "singular_gram")
    for sp in SPACES:
        assert r[sp].status == "optimal" and r[sp].bound[0] > r["raw"].ndcg[0]


def test_anti_raw_expert_that_sinks_is_certified(built):
    """Expert 0 of candidate 0 is -Raw: its segment passes through the origin and
    its scores are {cos Raw, -cos Raw} there. Candidate 0 has IoU 0, so its -Raw
    vertex may stand in for the segment below Raw: certified exactly."""
    r = _runs(built, "anti_raw_sinks")
    for sp in SPACES:
        run = r[sp]
        assert run.status == "optimal" and run.n_degenerate == 0
        assert run.bound[0] == 1.0 and run.ndcg[0] == 1.0 > r["raw"].ndcg[0]
    # the realisation sank candidate 0 to its -Raw vertex (W = 1 on expert 0)
    assert r["single"].weights[0].tolist() == [1.0, 0.0]
    assert r["single"].scores[0] == pytest.approx(-r["raw"].scores[0], abs=1e-12)


def test_anti_raw_expert_of_the_most_relevant_candidate_is_certified(built):
    r = _runs(built, "anti_raw_top_gain")
    for sp in SPACES:
        assert r[sp].status == "optimal" and r[sp].bound[0] == 1.0 == r[sp].ndcg[0]
        assert r[sp].weights[0].tolist() == [1.0, 0.0]


def test_anti_raw_expert_that_must_rise_is_certified_by_its_point(built):
    """Candidate 0 (IoU 0.5, not the most relevant) reaches only {-0.5, 0.5} on its
    -Raw segment: the exact optimum needs the isolated point 0.5, found by the
    search over the points and confirmed by the [-1, 1] check."""
    path, stats = built["anti_raw_rises"]
    r = _runs(built, "anti_raw_rises")
    ref = _reference(path, "single")
    for sp in SPACES:
        run = r[sp]
        assert run.status == "optimal" and run.bound[0] == 1.0 == ref[0] > r["raw"].ndcg[0]
        assert run.weights[0].tolist() == [1.0, 0.0]  # the -Raw vertex itself
        assert run.scores[0] == pytest.approx(-r["raw"].scores[0], abs=1e-12)


def test_many_anti_raw_candidates_beyond_the_combination_cap(built):
    """Seven candidates with a -Raw expert and positive, unequal gains: more point
    combinations (2^6 + ...) than `_MAX_COMBOS`, so the points are not searched;
    the sample is certified only if [-1, 1] confirms, else left out and counted.
    Here [-1, 1] does not confirm (its bound is 1.0, the optimum is below for
    ``single``): left out and bounded, with the best weights known (here the
    optimum itself, above Raw). ``unrestricted``: the best weights known (the
    surrogate's, issue 20 §4) reach the [-1, 1] bound 1.0, so the sample is
    proven optimal after all and certified."""
    from qmsr_oracle.oracle._degenerate import MAX_COMBOS

    path, stats = built["many_anti_raw"]
    assert 2 ** 7 > MAX_COMBOS
    r = _runs(built, "many_anti_raw")
    ref = _reference(path, "single")
    run = r["single"]
    assert run.status == "degenerate" and run.n_degenerate == 1 and not run.certified[0]
    assert r["raw"].ndcg[0] < run.ndcg[0] <= ref[0] + NDCG_TOL and ref[0] < run.bound[0] == 1.0
    ref = _reference(path, "unrestricted")
    run = r["unrestricted"]
    assert run.status == "optimal" and run.n_degenerate == 0 and run.certified[0]
    assert run.ndcg[0] >= run.bound[0] - CERTIFY_TOL and run.bound[0] == 1.0 == pytest.approx(ref[0], abs=NDCG_TOL)


def test_origin_in_the_hull(built, tmp_path, capsys):
    """Candidate 2's Raw and experts sum to 0: its segments are clear (single is
    exact), its hull holds the origin (degenerate for unrestricted). Sample 0:
    candidate 2 (IoU 0) sinks along a segment: certified. Sample 1: candidate 2
    (IoU 0.9) might do better inside the hull than on its segments and [-1, 1]
    cannot rule it out: bounded (the best weights known) (the [-1, 1] search's bound),
    counted; the JSON says so."""
    path, stats = built["origin_in_hull"]
    from solvers.intervals import hull_intervals, segment_intervals

    G, a = stats.gram[stats.pair_candidate], stats.a
    assert not segment_intervals(G, a, tol=DEGENERATE_TOL).degenerate.any()
    deg = hull_intervals(G, a, tol=DEGENERATE_TOL).degenerate
    np.testing.assert_array_equal(np.flatnonzero(deg), [2, 7])  # candidate 2 in both samples
    r = _runs(built, "origin_in_hull")
    assert r["single"].status == "optimal"
    hull = r["unrestricted"]
    assert hull.certified.tolist() == [True, False] and np.isfinite(hull.bound).all()
    assert hull.status == "degenerate" and hull.n_degenerate == 1 and hull.n_uncertified == 0
    assert hull.n_certified == 1 and hull.n_bounded == 1
    assert hull.mean_gap == hull.bound[1] - hull.ndcg[1] > 0
    assert hull.ndcg[1] >= r["raw"].ndcg[1]  # the best weights known, not Raw
    assert hull.mean_bound == hull.bound[0]  # the mean runs over certified samples
    ref = _reference(path, "unrestricted")
    # not proven, so bounded, never misreported; its best weights known reach the optimum here (Raw does not)
    assert hull.bound[1] > ref[1] + NDCG_TOL and ref[1] == pytest.approx(hull.ndcg[1], abs=NDCG_TOL)
    assert hull.ndcg[1] > r["raw"].ndcg[1]
    out = tmp_path / "t.h5"
    code = main(["solve", "--cache", str(path), "--space", "unrestricted", "--split", "all", "--json", "--quiet",
                 "--out", str(out)])
    obj = json.loads(capsys.readouterr().out)
    assert code == 0 and obj["status"] == "degenerate" and obj["n_degenerate"] == 1
    assert obj["bound@10"] == pytest.approx(hull.bound[0], abs=NDCG_TOL)
    assert obj["n_certified"] == 1 and obj["n_bounded"] == 1
    assert obj["mean_gap"] == pytest.approx(hull.mean_gap, abs=NDCG_TOL)
    with h5py.File(out, "r") as f:
        assert f.attrs["n_degenerate"] == 1 and f["samples/certified"][()].tolist() == [True, False]
        assert f["samples/bound@10"][1] == hull.bound[1]
    assert main(["verify", "--cache", str(path), "--targets", str(out)]) == 0
    assert "verify: OK" in capsys.readouterr().out
    code = main(["solve", "--cache", str(path), "--space", "unrestricted", "--split", "all", "--quiet"])
    text = capsys.readouterr().out
    assert code == 0 and "warning: 1 degenerate samples not proven optimal (bounded" in text


def test_d1_features_are_signs(built):
    """D = 1: every unit feature is +-1, every cosine +-1; experts equal to -Raw are degenerate."""
    path, stats = built["d1"]
    assert np.all(np.abs(stats.a) == 1.0) and np.all(np.abs(stats.gram) == 1.0)
    r = _runs(built, "d1")
    ref = _reference(path, "single")
    for sp in SPACES:
        assert set(np.unique(r[sp].scores)) <= {-1.0, 1.0}
        # the -Raw experts' vertices are isolated points, searched exactly: certified
        assert r[sp].status == "optimal" and r[sp].certified[0]
        assert r[sp].bound[0] == pytest.approx(ref[0], abs=NORM_ULP)


def test_float16_subnormal_features(built):
    path, stats = built["float16_subnormal"]
    with h5py.File(path, "r") as f:
        x = f["candidates/raw"][()]
        assert x.dtype == np.float16
        sub = (x != 0) & (np.abs(x) < np.finfo(np.float16).tiny)
        assert sub[:5].any(axis=1).all() and not np.any((x[:5] != 0) & ~sub[:5])  # rows 0-4: all subnormal
    G = stats.gram
    np.testing.assert_allclose(np.diagonal(G, axis1=1, axis2=2), 1.0, rtol=0, atol=1e-15)  # normalised in float64
    r = _runs(built, "float16_subnormal")
    for sp in SPACES:
        assert r[sp].status == "optimal" and r[sp].bound[0] > r["raw"].ndcg[0]


# --------------------------------------------------------------------------
# regressions: what broke before this issue
# --------------------------------------------------------------------------


@pytest.mark.parametrize("delta", [4e-3, 1e-4, 1e-5])
def test_near_anti_raw_expert_scores_reproduce_in_verify(tmp_path, delta):
    """An expert at distance delta from -Raw puts the segment's midpoint delta/2 from
    the origin. With the former degeneracy tolerance 1e-6 the realised point near it
    was scored from the Gram with errors up to ~1e-16 / (delta/2)^2, and `verify`
    failed for delta <= 1e-4; now such rows are degenerate (left out, counted) and
    rows clear of the origin re-score within 1e-9."""
    rng = np.random.default_rng(17)
    D = 64
    rn = _unit(rng.standard_normal(D))
    w = rng.standard_normal(D)
    w = _unit(w - (w @ rn) * rn)
    # text = w, the midpoint direction: candidate 0 tops candidate 1 (cos 0.9995) only near rho = 1/2
    raw = np.stack([rn, 0.9995 * w + math.sqrt(1 - 0.9995**2) * rn])
    ex = np.stack([(-rn + delta * w)[None], raw[1][None]])
    path = _write(tmp_path / "c.h5", [(raw, ex)], w[None], [(0, 0, [0.9, 0.0])])
    stats = reduce_cache(path)
    run, raw_run, ref = _solve_and_check(path, stats, "single", tmp_path)
    if delta / 2 > DEGENERATE_TOL:
        assert run.status == "optimal" and run.bound[0] == 1.0 == ref[0]
    else:
        # left out and bounded: the [-1, 1] search's bound, above the optimum
        assert run.status == "degenerate" and run.n_degenerate == 1 and not run.certified[0]
        assert run.bound[0] >= ref[0] - NDCG_TOL and raw_run.ndcg[0] <= run.ndcg[0] <= ref[0] + NDCG_TOL


def test_sample_on_an_image_without_candidates(built, tmp_path, capsys):
    """`reduce_cache` crashed on an image with 0 candidates (a reshape with -1 of an
    empty array); such a sample is unscored (no candidate, IDCG = 0) and counted."""
    path, stats = built["zero_candidates"]
    assert stats.a.shape == (4, 3) and np.diff(stats.iou_offsets).tolist() == [0, 4, 0]
    for sp in ("raw", *SPACES):
        run = solve_space(stats, parse_space(sp, stats.experts), split="all")
        assert run.summary.n_samples == 3 and run.summary.n_scored == 1
        assert np.isnan(run.ndcg[[0, 2]]).all() and np.isfinite(run.ndcg[1])
    code = main(["solve", "--cache", str(path), "--space", "unrestricted", "--split", "all", "--json", "--quiet"])
    obj = json.loads(capsys.readouterr().out)
    assert code == 0 and obj["n_samples"] == 3 and obj["n_scored"] == 1 and obj["status"] == "optimal"


def _oracle_cache(tmp_path):
    from tests.cachegen import build_arrays

    arrays = build_arrays(np.random.default_rng(12), n_images=6, K=3, dim=12, spread=0.8, n_queries=4,
                          samples_per_image=3)
    path = write_h5_cache(tmp_path / "c.h5", arrays)
    return path, reduce_cache(path)


@pytest.mark.parametrize("max_nodes", [1, 3])
def test_node_limit_is_not_reported_as_certified(tmp_path, monkeypatch, max_nodes):
    """A search stopped at its node limit returned a reachable list whose value went
    into `bound` as if certified; now it is NaN and counted in `n_uncertified`."""
    import solvers.topk as topk

    path, stats = _oracle_cache(tmp_path)
    space = parse_space("unrestricted", stats.experts)
    full = solve_space(stats, space, split="all")
    assert full.status == "optimal"
    real = topk.solve_top_k_batch
    monkeypatch.setattr(topk, "solve_top_k_batch", lambda *a, **kw: real(*a, **dict(kw, max_nodes=max_nodes)))
    cut = solve_space(stats, space, split="all")
    scored = np.isfinite(full.bound)
    lost = scored & ~cut.certified
    assert lost.any() and cut.n_uncertified == int(lost.sum()) and cut.status == "uncertified"
    assert np.all(np.isnan(cut.bound[lost]))  # a search stopped early proves no bound
    np.testing.assert_array_equal(cut.bound[scored & ~lost], full.bound[scored & ~lost])
    assert np.all(cut.ndcg[scored] <= full.bound[scored] + NDCG_TOL)


def test_nnls_iteration_limit_is_not_reported_as_certified(tmp_path, monkeypatch):
    """An interval whose NNLS stopped at `max_iter` is only a lower estimate of the
    reachable one; its sample is certified only when [-1, 1] for that candidate
    changes nothing."""
    import solvers.intervals as oracle  # the kernel the space's kind names (spaces.KINDS), looked up per call

    path, stats = _oracle_cache(tmp_path)
    space = parse_space("unrestricted", stats.experts)
    full = solve_space(stats, space, split="all")
    real = oracle.hull_intervals
    monkeypatch.setattr(oracle, "hull_intervals", lambda *a, **kw: real(*a, **dict(kw, max_iter=1)))
    cut = solve_space(stats, space, split="all")
    scored = np.isfinite(full.bound)
    lost = scored & ~cut.certified
    assert lost.any() and (scored & ~lost).any() and cut.n_uncertified == int(lost.sum())
    # bounded: the [-1, 1] search's bound (where it finished) is above the optimum
    fin = lost & np.isfinite(cut.bound)
    assert np.all(cut.bound[fin] >= full.bound[fin] - NDCG_TOL)
    np.testing.assert_allclose(cut.bound[scored & ~lost], full.bound[scored & ~lost], rtol=0, atol=NDCG_TOL)
    np.testing.assert_allclose(cut.ndcg[scored & ~lost], full.bound[scored & ~lost], rtol=0, atol=NDCG_TOL)
    assert np.all(cut.ndcg[scored] <= full.bound[scored] + NDCG_TOL)
    report = verify_targets(path, write_targets(targets_of_run(cut, cache_path=path), tmp_path / "t.h5"))
    assert report.ok, report.verdict


@pytest.mark.parametrize("case", ["duplicates_all_raw", "float16_subnormal", "d1", "anti_raw_sinks"])
def test_cli_solve_and_verify(built, tmp_path, capsys, case):
    path, stats = built[case]
    for sp in SPACES:
        out = tmp_path / f"{sp}.h5"
        code = main(["solve", "--cache", str(path), "--space", sp, "--split", "all", "--json", "--quiet",
                     "--out", str(out)])
        obj = json.loads(capsys.readouterr().out)
        run = solve_space(stats, parse_space(sp, stats.experts), split="all")
        assert code == 0 and obj["status"] == run.status and obj["n_degenerate"] == run.n_degenerate
        assert obj["n_scored"] == run.summary.n_scored
        assert obj["metrics"]["ndcg@10"] == pytest.approx(run.summary.metrics["ndcg@10"], abs=NDCG_TOL)
        if math.isnan(run.mean_bound):
            assert obj["bound@10"] is None
        else:
            assert obj["bound@10"] == pytest.approx(run.mean_bound, abs=NDCG_TOL)
        assert main(["verify", "--cache", str(path), "--targets", str(out)]) == 0
        assert capsys.readouterr().out.startswith("verify: OK")


def test_margins_report(built, record_property):
    """Where the certificate rests on separations below SEPARATION_TOL (forced ties)."""
    tight = []
    for case in sorted(CASES):
        path, stats = built[case]
        for sp in SPACES:
            run = solve_space(stats, parse_space(sp, stats.experts), split="all")
            cert = run.certified
            small = cert & (run.margin <= SEPARATION_TOL)
            if small.any():
                tight.append(f"{case}/{sp}:{int(small.sum())}")
                # forced ties are realised exactly by the tie-break: equal there too
                np.testing.assert_allclose(run.ndcg[small], run.bound[small], rtol=0, atol=NDCG_TOL)
    record_property("tight", ", ".join(tight))
    assert tight  # the tie cases above do produce forced ties


# --------------------------------------------------------------------------
# issue 8, section 4: the degenerate path against brute force
# --------------------------------------------------------------------------


def test_positive_gain_vertex_below_its_clear_interval_is_a_point(tmp_path):
    """x (gain 0.5, Raw score 0.5) has one expert equal to -Raw: it reaches only
    {0.5, -0.5}. Extending its interval down to its -Raw vertex (the mutation
    ``g == 0`` -> ``g >= 0`` in ``inner_intervals``) would let it sit between y
    (gain 0.9, 0.3) and z (gain 0.2, -0.1) and certify 1.0; the optimum puts x
    at -0.5 below z: (0.9 + 0.2 / log2 3 + 0.5 / 2) / (0.9 + 0.5 / log2 3 + 0.2 / 2)."""
    rng = np.random.default_rng(41)
    D = 8
    raw = _with_cos([0.3, 0.5, -0.1], D, rng)  # y, x, z
    ex = raw[:, None].copy()  # y and z: zero width
    ex[1, 0] = -raw[1]
    path = _write(tmp_path / "c.h5", [(raw, ex)], np.eye(D)[:1], [(0, 0, [0.9, 0.5, 0.2])])
    stats = reduce_cache(path)
    expected = (0.9 + 0.2 / math.log2(3) + 0.5 / 2) / (0.9 + 0.5 / math.log2(3) + 0.2 / 2)
    ref = _reference(path, "single")
    assert ref[0] == pytest.approx(expected, abs=1e-7)  # the IoUs are stored as float32
    for sp in SPACES:
        run, raw_run, ref = _solve_and_check(path, stats, sp, tmp_path)
        # the point list (0.970) is reachable, but [-1, 1] for x reaches 1.0 and
        # cannot confirm it: left out, bounded by 1.0, never certified
        assert run.status == "degenerate" and run.n_degenerate == 1 and not run.certified[0]
        assert run.bound[0] == 1.0 > ref[0] and raw_run.ndcg[0] <= run.ndcg[0] <= ref[0] + NDCG_TOL


def _random_anti_raw_world(seed, D):
    """Small samples (3-5 candidates, K = 2) where about half the candidates have
    an expert at or near -Raw (exactly, within DEGENERATE_TOL, or just outside)."""
    rng = np.random.default_rng(seed)
    images, samples = [], []
    text = _unit(rng.standard_normal((10, D)))
    for s in range(10):
        c = int(rng.integers(3, 6))
        raw = _unit(rng.standard_normal((c, D)) + 0.8 * text[s])
        ex = np.stack([_near(raw, rng, 0.4), _near(raw, rng, 0.4)], axis=1)
        for j in range(c):
            if rng.random() < 0.5:
                delta = rng.choice([0.0, 0.0, 1e-6, 1e-4, 3e-2])
                ex[j, 0] = -raw[j] + delta * _unit(rng.standard_normal(D))
            if rng.random() < 0.3:
                ex[j, 1] = raw[j]
        y = np.where(rng.random(c) < 0.75, rng.choice([0.1, 0.3, 0.5, 0.9], c), 0.0)
        images.append((raw, ex))
        samples.append((s, s, y))
    return images, text, samples


@pytest.mark.parametrize("D", [2, 3, 5, 8])
def test_degenerate_path_matches_brute_force_on_random_samples(tmp_path, D):
    """Random small samples with experts at or near -Raw: whenever a sample is
    certified its bound is the brute-force optimum over the D-dimensional
    features; otherwise the bound (where proven) is above it and the realised
    NDCG below it (all inside `_solve_and_check`). Certified here includes the
    degenerate samples the point search and the [-1, 1] check settle."""
    n_deg = n_cert_deg = 0
    for seed in range(3):
        images, text, samples = _random_anti_raw_world(100 * D + seed, D)
        path = _write(tmp_path / f"r{seed}.h5", images, text, samples)
        stats = reduce_cache(path)
        from solvers.intervals import segment_intervals

        deg = segment_intervals(stats.gram[stats.pair_candidate], stats.a, tol=DEGENERATE_TOL).degenerate
        per_sample = np.add.reduceat(deg, stats.iou_offsets[:-1]) > 0
        for sp in SPACES:
            run, _, ref = _solve_and_check(path, stats, sp, tmp_path)
            if sp == "single":
                n_deg += int(per_sample.sum())
                n_cert_deg += int((per_sample & run.certified).sum())
    # the family exercises the degenerate path, and most of it gets certified
    assert n_deg >= 10 and n_cert_deg >= n_deg // 2
