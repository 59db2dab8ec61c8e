"""Exact ties and tiny IoUs: certificates that are true by design (issue 8, section 0).

Worlds built from *shared Raw vectors*: several candidates of an image carry
bitwise the same stored Raw vector, and their experts either all equal Raw
(zero-width candidates: one reachable score), or only push the score up, or
only down, from that shared Raw score. Every sample's certified value is
compared with an independent tie-aware brute force: the reachable scores of
each candidate are computed here from the stored features (``math.fsum``
dot products, correctly rounded, so equal vectors give equal numbers; dense
sampling of each Raw-expert segment for ``single``, ``scipy.optimize.nnls``
on the features for ``unrestricted``), and every ranking of the candidates is
checked for reachability with the index tie-break (equal scores rank the
lower index first) by ``tests.test_degenerate._best_ndcg``.
"""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest
from scipy.optimize import nnls

from qmsr_oracle import metrics
from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.oracle import CERTIFY_TOL, solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import read_targets, targets_of_run, write_targets
from qmsr_oracle.verify import verify_targets
from tests.cachegen import write_h5_cache
from tests.test_degenerate import _best_ndcg

SPACES = ("single", "unrestricted")

# Two computations of the NDCG of one list agree to ~1e-15 (ratios of sums of
# at most 10 products of numbers <= 1); the reference's interval ends carry
# ~1e-12 of sampling/NNLS error, far from any gap between distinct values.
NDCG_TOL = 1e-12
#: Interval ends within this of the shared Raw score are that score (the
#: reference's own rounding; Raw is reachable, and the constructions make it
#: the end of up-only and down-only candidates).
SNAP = 1e-12


# --------------------------------------------------------------------------
# the worlds
# --------------------------------------------------------------------------


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _in_plane(t, u, angle):
    """Unit vector at ``angle`` from ``t`` in the plane of ``t`` and ``u`` (both unit, orthogonal)."""
    return math.cos(angle) * t + math.sin(angle) * u


def tie_world(seed, *, D, dtype, n_images=12, K=2):
    """Arrays of a cache whose images share Raw vectors between candidates.

    Candidate kinds: ``zero`` (every expert equals Raw, or 2 x Raw: exactly the
    same unit vector), ``up`` / ``down`` (experts rotated towards / away
    from the text in the plane of Raw and the text: along each segment the
    angle to the text only falls / rises), ``generic`` (random experts).
    """
    rng = np.random.default_rng(seed)
    np_dtype = np.dtype(dtype)
    raws, exps, texts, counts, kinds, ious = [], [], [], [], [], []
    for i in range(n_images):
        t = _unit(rng.standard_normal(D))
        n_c = int(rng.integers(4, 7))
        pool = []
        for _ in range(2):
            u = rng.standard_normal(D)
            u = _unit(u - (u @ t) * t)
            phi = rng.uniform(0.3, 0.7) * math.pi
            r = _in_plane(t, u, phi).astype(np_dtype).astype(np.float64)  # stored exactly
            pool.append((r, u, phi))
        for c in range(n_c):
            r, u, phi = pool[int(rng.integers(0, 2))]
            kind = rng.choice(["zero", "zero", "up", "down", "generic"])
            if kind == "zero":
                ex = np.stack([r, 2.0 * r] if rng.random() < 0.5 else [r, r])[:K]
            elif kind in ("up", "down"):
                sign = -1.0 if kind == "up" else 1.0
                room = phi if kind == "up" else math.pi - phi
                ex = np.stack([_in_plane(t, u, phi + sign * rng.uniform(0.05, 0.9) * room) for _ in range(K)])
            else:
                ex = r + 0.6 * rng.standard_normal((K, D))
            raws.append(r)
            exps.append(ex)
            kinds.append(kind)
        y = np.where(rng.random(n_c) < 0.7, rng.choice([0.2, 0.5, 0.5, 0.9, rng.random()], n_c), 0.0)
        ious.append(y.astype(np.float32))
        texts.append(t)
        counts.append(n_c)
    arrays = dict(
        experts=[f"E{e}" for e in range(K)],
        candidate_offsets=np.concatenate([[0], np.cumsum(counts)]),
        raw=np.stack(raws), expert_features=np.stack(exps), text=np.stack(texts),
        labels=[f"q{i}" for i in range(n_images)],
        sample_image=np.arange(n_images), sample_query=np.arange(n_images),
        iou=np.concatenate(ious), iou_offsets=np.concatenate([[0], np.cumsum(counts)]),
    )
    return arrays, kinds


WORLDS = [(3, 4, "float32"), (5, 16, "float16"), (7, 16, "float32"), (9, 64, "float16"), (13, 64, "float32")]


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    root = tmp_path_factory.mktemp("ties")
    out = {}
    for seed, D, dtype in WORLDS:
        arrays, kinds = tie_world(seed, D=D, dtype=dtype)
        path = write_h5_cache(root / f"w{seed}.h5", arrays, dtype=dtype)
        out[seed] = (path, arrays, kinds, reduce_cache(path))
    return out


# --------------------------------------------------------------------------
# the independent reference
# --------------------------------------------------------------------------


def _fdot(x, y):
    return math.fsum(float(p) for p in np.asarray(x, np.float64) * np.asarray(y, np.float64))


def _funit(x):
    return np.asarray(x, np.float64) / math.sqrt(_fdot(x, x))


def _cos(F, t):
    return _fdot(F, t) / math.sqrt(_fdot(F, F))


def _snap(v, c0):
    return c0 if abs(v - c0) <= SNAP else v


def _interval(V, t, space):
    """[lo, hi] of the cosines reachable by one candidate (``V`` [K+1, D] unit rows, ``t`` unit)."""
    c0 = _cos(V[0], t)
    same = [np.array_equal(V[k], V[0]) for k in range(V.shape[0])]
    if all(same):
        return c0, c0
    if space == "single":
        vals = [c0]
        rho = np.linspace(0.0, 1.0, 401)[1:]
        for k in range(1, V.shape[0]):
            if same[k]:
                continue
            F = (1.0 - rho)[:, None] * V[0] + rho[:, None] * V[k]
            s = (F @ t) / np.linalg.norm(F, axis=1)
            j = int(np.argmax(s))
            i = int(np.argmin(s))
            vals += [float(s.min()), float(s.max()), _cos(V[k], t)]
            for m in (i, j):  # refine the extremes between the grid's neighbours
                a, b = rho[max(m - 1, 0)], rho[min(m + 1, rho.size - 1)]
                fine = np.linspace(a, b, 401)
                F = (1.0 - fine)[:, None] * V[0] + fine[:, None] * V[k]
                s = (F @ t) / np.linalg.norm(F, axis=1)
                vals += [float(s.min()), float(s.max())]
        return _snap(min(vals), c0), _snap(max(vals), c0)
    c = np.array([_cos(v, t) for v in V])
    hi = math.sqrt(max(0.0, 1.0 - nnls(V.T, t)[1] ** 2)) if c.max() > 0 else float(c.max())
    lo = -math.sqrt(max(0.0, 1.0 - nnls(V.T, -t)[1] ** 2)) if c.min() < 0 else float(c.min())
    return _snap(min(lo, c.min()), c0), _snap(max(hi, c.max()), c0)


def stored_samples(path, *, iou=None):
    """Per sample, from the stored features: the unit text, each candidate's unit features [K+1, D] and the IoUs."""
    with h5py.File(path, "r") as f:
        raw = f["candidates/raw"][()].astype(np.float64)
        ex = f["candidates/experts"][()].astype(np.float64)
        text = f["queries/text"][()].astype(np.float64)
        off, img, qry = f["images/candidate_offsets"][()], f["samples/image"][()], f["samples/query"][()]
        ioff = f["samples/iou_offsets"][()]
        y = f["samples/iou"][()].astype(np.float64) if iou is None else np.asarray(iou, np.float64)
    for s, (i, q) in enumerate(zip(img, qry)):
        V = [np.stack([_funit(raw[c])] + [_funit(e) for e in ex[c]]) for c in range(off[i], off[i + 1])]
        yield _funit(text[q]), V, y[ioff[s]:ioff[s + 1]]


def reference(path, space, *, k=10, iou=None):
    """Per sample: the brute-force optimum NDCG@k (NaN when unscored)."""
    return np.array([_best_ndcg([[_interval(V, t, space)] for V in Vs], y, k=k)
                     for t, Vs, y in stored_samples(path, iou=iou)])


# --------------------------------------------------------------------------
# the tests
# --------------------------------------------------------------------------


def test_identical_candidates_get_bitwise_identical_statistics(worlds):
    """Candidates with the same stored features get the same Gram and dots, wherever they sit."""
    for path, arrays, _, stats in worlds.values():
        feats = np.concatenate([arrays["raw"][:, None], arrays["expert_features"]], axis=1)
        dtype = np.float16 if "float16" in str(h5py.File(path)["candidates/raw"].dtype) else np.float32
        key = [feats[c].astype(dtype).tobytes() for c in range(feats.shape[0])]
        groups = {}
        for c, kb in enumerate(key):
            groups.setdefault(kb, []).append(c)
        dup = [g for g in groups.values() if len(g) > 1]
        assert dup, "the world has candidates with shared features"
        for g in dup:
            for c in g[1:]:
                assert stats.gram[c].tobytes() == stats.gram[g[0]].tobytes()
                if arrays["sample_image"].size and c < stats.a.shape[0]:
                    # same image (one query per image): the same dots with its text
                    img = np.searchsorted(arrays["candidate_offsets"], c, side="right") - 1
                    img0 = np.searchsorted(arrays["candidate_offsets"], g[0], side="right") - 1
                    if img == img0:
                        assert stats.a[c].tobytes() == stats.a[g[0]].tobytes()
        # a zero-width candidate's Gram is one value everywhere (its features are one unit vector)
        zero = [c for c in range(feats.shape[0]) if np.all(feats[c].astype(dtype)[1:] == feats[c].astype(dtype)[0])]
        for c in zero:
            assert np.unique(stats.gram[c]).size == 1 and np.unique(stats.a[c]).size == 1


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.parametrize("seed", [w[0] for w in WORLDS])
def test_certified_values_match_the_tie_aware_brute_force(worlds, tmp_path, seed, space):
    path, arrays, kinds, stats = worlds[seed]
    run = solve_space(stats, parse_space(space, stats.experts), split="all")
    ref = reference(path, space)
    scored = np.isfinite(ref)
    cert = run.certified
    assert cert.dtype == bool and cert.shape == ref.shape
    assert not np.any(cert & ~scored)
    assert cert[scored].mean() >= 0.5, "most samples of a tie world are certified"
    # certified: the bound is the optimum, and the realised weights reach it
    np.testing.assert_allclose(run.bound[cert], ref[cert], rtol=0, atol=NDCG_TOL)
    assert np.all(run.ndcg[cert] >= run.bound[cert] - CERTIFY_TOL)
    # every sample: the bound (where stated) bounds the optimum, the realised weights reach at most it
    fin = scored & np.isfinite(run.bound)
    assert np.all(run.bound[fin] >= ref[fin] - NDCG_TOL)
    assert np.all(run.ndcg[scored] <= ref[scored] + NDCG_TOL)
    # the counts and the status say the same
    assert run.n_certified == int(cert.sum()) and run.n_bounded == int(scored.sum() - cert.sum())
    assert (run.status == "optimal") == (run.n_bounded == 0)
    # verify re-scores the tool's own targets, certified flags included
    out = write_targets(targets_of_run(run, cache_path=path), tmp_path / f"{space}.h5")
    np.testing.assert_array_equal(read_targets(out).certified, cert)
    report = verify_targets(path, out)
    assert report.ok, report.verdict


@pytest.mark.parametrize("space", SPACES)
def test_duplicate_zero_width_candidates_rank_by_index(worlds, space):
    """Two zero-width candidates with the same Raw get the same score: the lower index ranks first."""
    seen = 0
    for path, arrays, kinds, stats in worlds.values():
        run = solve_space(stats, parse_space(space, stats.experts), split="all")
        raw = arrays["raw"].astype(np.float32 if "float32" in str(h5py.File(path)["candidates/raw"].dtype)
                                   else np.float16)
        for s in range(run.samples.size):
            r0, r1 = run.pair_offsets[s], run.pair_offsets[s + 1]
            for i in range(r0, r1):
                for j in range(i + 1, r1):
                    if kinds[i] == kinds[j] == "zero" and np.array_equal(raw[i], raw[j]):
                        seen += 1
                        assert run.scores[i] == run.scores[j]
                        rank = metrics.ranking(run.scores[r0:r1], np.array([0, r1 - r0]))
                        assert rank[i - r0] < rank[j - r0]
    assert seen > 0


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.parametrize("scale", [2.0**-40, 1e-12])
def test_scaled_ious_give_the_same_verdicts_and_values(worlds, tmp_path, space, scale):
    """NDCG is scale-invariant: IoUs scaled by ``scale`` give the same certified/bounded verdicts and values."""
    for seed in (5, 13):
        path, arrays, _, _ = worlds[seed]
        small = dict(arrays, iou=(arrays["iou"].astype(np.float64) * scale).astype(np.float32))
        p2 = write_h5_cache(tmp_path / f"s{seed}.h5", small, dtype=str(h5py.File(path)["candidates/raw"].dtype))
        sp = parse_space(space, worlds[seed][3].experts)
        a = solve_space(worlds[seed][3], sp, split="all")
        b = solve_space(reduce_cache(p2), sp, split="all")
        np.testing.assert_array_equal(a.certified, b.certified)
        assert a.status == b.status and a.n_bounded == b.n_bounded
        # exact for a power of two (the normalised gains are bitwise equal), else the IoUs' float32 rounding
        tol = 0.0 if scale == 2.0**-40 else 1e-6
        np.testing.assert_allclose(b.bound, a.bound, rtol=0, atol=tol)
        np.testing.assert_allclose(b.ndcg, a.ndcg, rtol=0, atol=tol)
        ref = reference(p2, space)
        np.testing.assert_allclose(b.bound[b.certified], ref[b.certified], rtol=0, atol=NDCG_TOL)
        out = write_targets(targets_of_run(b, cache_path=p2), tmp_path / f"t{seed}.h5")
        assert verify_targets(p2, out).ok


@pytest.mark.parametrize("k", [1, 3, 5, 10])
def test_solve_space_uses_k_everywhere(worlds, tmp_path, k):
    """`solve_space(..., k=k)` certifies NDCG@k and realises NDCG@k (the realised
    value was computed at 10 whatever k); both against the brute force at k."""
    path, _, _, stats = worlds[13]
    for space in SPACES:
        run = solve_space(stats, parse_space(space, stats.experts), split="all", k=k)
        ref = reference(path, space, k=k)
        np.testing.assert_array_equal(run.ndcg, metrics.ndcg_at_k(run.scores, run.iou, run.pair_offsets, k=k))
        cert = run.certified
        assert cert.sum() >= 0.5 * np.isfinite(ref).sum()
        np.testing.assert_allclose(run.bound[cert], ref[cert], rtol=0, atol=NDCG_TOL)
        np.testing.assert_allclose(run.ndcg[cert], run.bound[cert], rtol=0, atol=NDCG_TOL)
        fin = np.isfinite(run.bound)
        assert np.all(run.ndcg[fin] <= run.bound[fin] + NDCG_TOL)
        out = write_targets(targets_of_run(run, cache_path=path), tmp_path / f"{space}-{k}.h5")
        assert read_targets(out).attrs["k"] == k
        assert verify_targets(path, out).ok


def test_realised_weights_short_of_the_bound_are_bounded_not_certified(worlds, tmp_path, monkeypatch):
    """When the realisation misses its targets (here: bisection cut to 2 halvings),
    a sample whose re-scored NDCG falls below its bound is *bounded*: bound an
    upper bound, realised a lower bound, the gap reported; status `bounded`."""
    import qmsr_oracle.oracle._exact as oracle

    path, _, _, stats = worlds[13]
    space = parse_space("single", stats.experts)
    full = solve_space(stats, space, split="all")
    real = oracle.hit_points
    monkeypatch.setattr(oracle, "hit_points", lambda *a, **kw: real(*a, **dict(kw, max_iter=2)))
    cut = solve_space(stats, space, split="all")
    short = np.isfinite(cut.ndcg) & (cut.ndcg < cut.bound - CERTIFY_TOL)
    assert short.any()
    np.testing.assert_array_equal(cut.certified, np.isfinite(cut.ndcg) & ~short)
    np.testing.assert_array_equal(cut.bound, full.bound)  # the search is untouched: the same bound
    assert cut.status == "bounded" and cut.n_bounded == int(short.sum()) and cut.n_uncertified == 0
    assert cut.mean_gap == pytest.approx(float(np.mean(cut.bound[short] - cut.ndcg[short])), abs=1e-15)
    np.testing.assert_array_equal(cut.gap[short], cut.bound[short] - cut.ndcg[short])
    out = write_targets(targets_of_run(cut, cache_path=path), tmp_path / "t.h5")
    report = verify_targets(path, out)
    assert report.ok and report.n_below_bound == int(short.sum()), report.verdict


@pytest.mark.parametrize("space", ["raw", "uniform", "fixed:E1", "single", "unrestricted"])
@pytest.mark.parametrize("solver", ["exact", "surrogate"])
def test_verify_passes_on_every_targets_file_the_tool_writes(worlds, tmp_path, space, solver):
    """Every space and solver, on float16 and float32 tie worlds: the written file re-scores."""
    for seed in (5, 13):
        path, _, _, stats = worlds[seed]
        run = solve_space(stats, parse_space(space, stats.experts), solver=solver, split="all",
                          **({"max_iter": 20} if solver == "surrogate" and space in SPACES else {}))
        out = write_targets(targets_of_run(run, cache_path=path), tmp_path / f"{seed}.h5")
        t = read_targets(out)
        assert (t.certified is not None) == (run.solver == "exact")
        report = verify_targets(path, out)
        assert report.ok, report.verdict
