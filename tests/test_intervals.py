"""Batched Gram-form NNLS and score intervals vs independent references.

Instances are built from actual random unit vectors in D dimensions (the
Gram ``G`` and the text products ``a`` are computed from them), so every
check also covers the Gram-form derivation. References: ``scipy.optimize.nnls``
on the feature matrix, cvxpy + Clarabel (:mod:`solvers.convex_checks`), dense
sampling of the simplex and of the segments, and closed forms.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.optimize import nnls

from solvers.convex_checks import cvx_max_score, cvx_min_norm_hull, cvx_nnls_gram
from solvers.intervals import (
    STATUS_MAX_ITER,
    STATUS_OPTIMAL,
    hull_intervals,
    nnls_gram_batch,
    score_of,
    segment_intervals,
)

N_FEAT = 10  # K + 1 = Raw + 9 experts
EPS = np.finfo(float).eps
CVX_OK = {"optimal", "optimal_inaccurate"}


# ----------------------------------------------------------------------------
# instance generators (features in D dimensions -> Gram form)


def _unit(x, axis):
    return x / np.linalg.norm(x, axis=axis, keepdims=True)


def _realistic(rng, N, D, n=N_FEAT):
    """Features with pairwise cosines in [0.8, 0.97] and text cosines in [0.15, 0.4]."""
    Xs, ts = [], []
    got = 0
    while got < N:
        m = 4000
        u = _unit(rng.standard_normal((m, D)), 1)
        sig = rng.uniform(0.2, 0.45, (m, 1, n))
        X = _unit(u[:, :, None] + sig * rng.standard_normal((m, D, n)) / np.sqrt(D), 1)
        h = rng.standard_normal((m, D))
        h = _unit(h - np.einsum("md,md->m", h, u)[:, None] * u, 1)
        beta = rng.uniform(0.2, 0.42, (m, 1))
        t = beta * u + np.sqrt(1 - beta**2) * h
        G = np.einsum("mdi,mdj->mij", X, X)
        a = np.einsum("mdi,md->mi", X, t)
        iu = np.triu_indices(n, 1)
        pc = G[:, iu[0], iu[1]]
        keep = ((pc >= 0.8) & (pc <= 0.97)).all(1) & ((a >= 0.15) & (a <= 0.4)).all(1)
        Xs.append(X[keep])
        ts.append(t[keep])
        got += int(keep.sum())
    return np.concatenate(Xs)[:N], np.concatenate(ts)[:N]


def _random(rng, N, D, n=N_FEAT):
    return _unit(rng.standard_normal((N, D, n)), 1), _unit(rng.standard_normal((N, D)), 1)


def _make(kind, rng, N):
    if kind.startswith("realistic"):
        X, t = _realistic(rng, N, int(kind.split("_D")[1]))
    elif kind == "random":
        X, t = _random(rng, N, 32)
    elif kind == "negative":  # realistic features, every text cosine negative
        X, t = _realistic(rng, N, 32)
        t = -t
    elif kind == "mixed":  # realistic features, text cosines of both signs
        X, t = _realistic(rng, N, 32)
        u = _unit(X.mean(axis=2), 1)
        t = _unit(t - 1.3 * np.einsum("nd,nd->n", t, u)[:, None] * u, 1)
    elif kind == "duplicate":  # expert features duplicated (also of Raw)
        X, t = _realistic(rng, N, 32)
        X[:, :, 4] = X[:, :, 1]
        X[:, :, 7] = X[:, :, 1]
        X[:, :, 9] = X[:, :, 0]
    elif kind == "duplicate_random":
        X, t = _random(rng, N, 24)
        X[:, :, 2] = X[:, :, 5]
        X[:, :, 8] = X[:, :, 5]
    elif kind.startswith("lowD"):  # D < K + 1: singular Gram
        X, t = _random(rng, N, int(kind[4:]))
    else:
        raise KeyError(kind)
    G = np.einsum("ndi,ndj->nij", X, X)
    a = np.einsum("ndi,nd->ni", X, t)
    return X, t, G, a


KINDS = [
    "realistic_D16",
    "realistic_D32",
    "realistic_D64",
    "random",
    "negative",
    "mixed",
    "duplicate",
    "duplicate_random",
    "lowD5",
    "lowD3",
]


@pytest.fixture(scope="module")
def instances():
    rng = np.random.default_rng(1234)
    return {kind: _make(kind, rng, 300) for kind in KINDS}


def _feature_cos(X, t, lam):
    """Score computed in feature space: cos(X lam, t), rows of lam [N, n] or samples [N, S, n]."""
    if lam.ndim == 2:
        F = np.einsum("ndi,ni->nd", X, lam)
        return np.einsum("nd,nd->n", F, t) / np.linalg.norm(F, axis=1)
    F = np.einsum("ndi,nsi->nsd", X, lam)
    return np.einsum("nsd,nd->ns", F, t) / np.linalg.norm(F, axis=2)


def _vertex_cos(G, a):
    return a / np.sqrt(np.diagonal(G, axis1=1, axis2=2))


# ----------------------------------------------------------------------------
# NNLS


@pytest.mark.parametrize("kind", KINDS)
def test_nnls_matches_scipy(instances, kind, record_property):
    X, t, G, a = instances[kind]
    res = nnls_gram_batch(G, a)
    assert np.all(res.status == STATUS_OPTIMAL)
    assert np.all(res.solution >= 0)
    ref = np.array([nnls(X[i], t[i])[1] ** 2 for i in range(len(X))])
    ours_feat = np.sum((np.einsum("ndi,ni->nd", X, res.solution) - t) ** 2, axis=1)
    dev_feat = np.abs(ours_feat - ref).max()
    l1 = res.solution.sum(axis=1)
    dev_gram = np.abs(res.value - ref)
    record_property("max_dev_feature_objective", float(dev_feat))
    record_property("max_dev_gram_value", float(dev_gram.max()))
    # both are exact active-set solutions; the objective at the same optimum
    # differs by rounding of ||X lam - t||^2 (a few eps)
    assert dev_feat <= 1e-13, f"feature-space objective off scipy by {dev_feat:.3g}"
    # the Gram-form value lam G lam - 2 a lam + 1 carries the rounding of G and
    # a (~D eps) times |lam|_1^2 (|lam|_1 ~ 100 on some dependent low-D sets)
    bound = 1e-14 * (1.0 + l1) ** 2
    assert np.all(dev_gram <= bound), f"Gram-form value off scipy by {dev_gram.max():.3g}"


@pytest.mark.parametrize("kind", ["realistic_D32", "mixed", "duplicate", "lowD5"])
def test_nnls_with_allowed_masks_matches_scipy_on_columns(instances, kind):
    X, t, G, a = instances[kind]
    rng = np.random.default_rng(5)
    allowed = rng.random(a.shape) < 0.5
    allowed[np.arange(len(a)), rng.integers(0, N_FEAT, len(a))] = True
    res = nnls_gram_batch(G, a, allowed=allowed)
    assert np.all(res.solution[~allowed] == 0)
    ref = np.array([nnls(X[i][:, allowed[i]], t[i])[1] ** 2 for i in range(len(X))])
    dev = np.abs(res.value - ref).max()
    assert dev <= 1e-10, f"masked NNLS value off scipy by {dev:.3g}"  # as in test_nnls_matches_scipy


def test_nnls_on_general_gram_matches_scipy_via_factor():
    # G, b not from unit features: G = A^T A + 0.1 I (positive definite),
    # V = chol(G)^T, t~ = V^{-T} b, and the objective is ||V lam - t~||^2 + 1 - ||t~||^2
    rng = np.random.default_rng(9)
    N, n = 400, 7
    A = rng.standard_normal((N, 12, n))
    G = np.einsum("ndi,ndj->nij", A, A) + 0.1 * np.eye(n)
    b = rng.standard_normal((N, n)) * 2
    res = nnls_gram_batch(G, b)
    assert np.all(res.status == STATUS_OPTIMAL)
    ref = np.empty(N)
    for i in range(N):
        V = np.linalg.cholesky(G[i]).T
        tt = np.linalg.solve(V.T, b[i])
        ref[i] = nnls(V, tt)[1] ** 2 + 1.0 - tt @ tt
    scale = 1.0 + np.abs(ref)
    # relative rounding of the expanded objective with |lam| up to ~30 here
    assert np.max(np.abs(res.value - ref) / scale) <= 1e-11


@pytest.mark.parametrize("kind", ["realistic_D16", "random", "mixed", "duplicate", "lowD3"])
def test_nnls_matches_clarabel(instances, kind, record_property):
    X, t, G, a = instances[kind]
    m = 25
    rng = np.random.default_rng(17)
    allowed = rng.random((m, N_FEAT)) < 0.6
    allowed[:, 0] = True
    res = nnls_gram_batch(G[:m], a[:m], allowed=allowed)
    worst = 0.0
    for i in range(m):
        ref = cvx_nnls_gram(G[i], a[i], allowed=allowed[i])
        assert ref.status in CVX_OK
        # ours is an exact active-set optimum: not above Clarabel's value beyond
        # rounding; Clarabel's value may sit below by its tolerance (~1e-12 here)
        assert res.value[i] <= ref.value + 1e-12
        worst = max(worst, abs(res.value[i] - ref.value))
    record_property("max_dev_clarabel", worst)
    assert worst <= 1e-10, f"NNLS value off Clarabel by {worst:.3g}"


@pytest.mark.parametrize("kind", KINDS)
def test_nnls_kkt(instances, kind):
    X, t, G, a = instances[kind]
    res = nnls_gram_batch(G, a)
    lam = res.solution
    w = a - np.einsum("nij,nj->ni", G, lam)
    scale = 1.0 + lam.sum(axis=1, keepdims=True)
    # stationarity on the support and dual feasibility off it, to the
    # rounding of w = a - G lam (~ n eps |lam|_1)
    assert np.all(np.abs(np.where(lam > 0, w, 0.0)) <= 1e-12 * scale)
    assert np.all(np.where(lam > 0, -np.inf, w) <= 1e-12 * scale)


def test_nnls_max_iter_reports_status_and_stays_feasible(instances):
    X, t, G, a = instances["random"]
    full = nnls_gram_batch(G, a)
    short = nnls_gram_batch(G, a, max_iter=2)
    stopped = short.status == STATUS_MAX_ITER
    assert stopped.any() and np.all(full.n_iter[stopped] > 2)
    assert np.all(short.n_iter <= 2)
    assert np.all(short.solution >= 0)
    # a feasible point's value is an upper bound on the minimum
    assert np.all(short.value >= full.value - 1e-12)


@pytest.mark.parametrize("kind", ["duplicate", "duplicate_random", "lowD5", "lowD3"])
def test_nnls_dependent_columns_fallback(instances, kind, monkeypatch):
    # with tol = 0 rounding noise in w admits dependent columns into the passive
    # set; the dependent-pivot rule (coefficient 0) and the blocking of stalled
    # columns must still give scipy's optimum
    import solvers.intervals as intervals
    import solvers.intervals._reference as reference

    X, t, G, a = instances[kind]
    seen = {"dependent": 0}
    solve = reference._passive_solve

    def counting(G_, idx, b_, P_):
        s, dep = solve(G_, idx, b_, P_)
        assert np.all(s[dep] == 0) and np.all(P_[dep])
        seen["dependent"] += int(dep.sum())
        return s, dep

    monkeypatch.setattr(reference, "_passive_solve", counting)
    res = intervals.nnls_gram_batch(G, a, tol=0.0)
    assert seen["dependent"] > 0  # the fallback was exercised
    assert np.all(res.status == STATUS_OPTIMAL)
    ref = np.array([nnls(X[i], t[i])[1] ** 2 for i in range(len(X))])
    ours = np.sum((np.einsum("ndi,ni->nd", X, res.solution) - t) ** 2, axis=1)
    assert np.abs(ours - ref).max() <= 1e-13  # as in test_nnls_matches_scipy


def test_passive_solve_singular_systems():
    from solvers.intervals._reference import _passive_solve

    rng = np.random.default_rng(71)
    N, D, n = 200, 4, 8
    X = _unit(rng.standard_normal((N, D, n)), 1)
    X[:, :, 5] = X[:, :, 2]  # an exact duplicate as well
    t = _unit(rng.standard_normal((N, D)), 1)
    G = np.einsum("ndi,ndj->nij", X, X)
    b = np.einsum("ndi,nd->ni", X, t)
    P = rng.random((N, n)) < 0.7
    s, dep = _passive_solve(G, np.arange(N), b, P)
    assert np.all(s[~P] == 0) and np.all(s[dep] == 0)
    # the exact duplicate is found dependent; columns beyond the rank D mostly
    # are too (after a nearly singular leading block the pivot of a dependent
    # column can be rounding noise above the threshold; the fit below is still
    # exact, which is what the NNLS needs)
    assert np.all(dep[P[:, 2] & P[:, 5], 5])
    assert np.mean(P.sum(axis=1) - dep.sum(axis=1) <= D) >= 0.9
    # a least-squares solution on the passive columns: the residual X_P s - t is
    # orthogonal to every passive column, and the fit equals lstsq's
    resid = np.einsum("ndi,ni->nd", X, s) - t
    ortho = np.abs(np.where(P, np.einsum("ndi,nd->ni", X, resid), 0.0)).max()
    assert ortho <= 1e-12
    ref = np.array([np.sum((X[i][:, P[i]] @ np.linalg.lstsq(X[i][:, P[i]], t[i], rcond=None)[0] - t[i]) ** 2)
                    for i in range(N)])
    np.testing.assert_allclose(np.sum(resid**2, axis=1), ref, rtol=0, atol=1e-13)


def test_nnls_exact_small_cases():
    # unit text along feature 1 (cos 1): lam = e_1, value 0; text opposite all: lam = 0, value 1
    G = np.array([[1.0, 0.0], [0.0, 1.0]])
    res = nnls_gram_batch(G, np.array([[0.0, 1.0], [-0.6, -0.8]]))
    np.testing.assert_array_equal(res.solution, [[0.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(res.value, [0.0, 1.0], atol=0)
    # duplicate columns: the Gram is singular; the value is that of one copy
    G = np.ones((3, 3))
    res = nnls_gram_batch(G, np.array([0.5, 0.5, 0.5]))
    assert res.status[0] == STATUS_OPTIMAL
    assert abs(res.solution.sum() - 0.5) <= 1e-15 and abs(res.value[0] - 0.75) <= 1e-15


# ----------------------------------------------------------------------------
# hull intervals


@pytest.fixture(scope="module")
def hull_results(instances):
    return {kind: hull_intervals(G, a) for kind, (X, t, G, a) in instances.items()}


@pytest.mark.parametrize("kind", KINDS)
def test_hull_matches_projection_norm(instances, hull_results, kind, record_property):
    X, t, G, a = instances[kind]
    res = hull_results[kind]
    assert np.all(res.status == STATUS_OPTIMAL)
    vc = _vertex_cos(G, a)
    up = vc.max(axis=1) > 0
    down = vc.min(axis=1) < 0
    # hi^2 = 1 - min ||X lam - t||^2 (scipy on the features) where some vertex is positive
    p_hi = np.array([1.0 - nnls(X[i], t[i])[1] ** 2 for i in np.flatnonzero(up)])
    p_lo = np.array([1.0 - nnls(X[i], -t[i])[1] ** 2 for i in np.flatnonzero(down)])
    d_hi = np.abs(res.hi[up] ** 2 - p_hi).max(initial=0.0)
    d_lo = np.abs(res.lo[down] ** 2 - p_lo).max(initial=0.0)
    record_property("max_dev_hi_sq", float(d_hi))
    record_property("max_dev_lo_sq", float(d_lo))
    # squared norms from the two exact solvers agree to the Gram rounding (as NNLS)
    assert d_hi <= 1e-10 and d_lo <= 1e-10
    assert np.all(res.hi[up] > 0) and np.all(res.lo[down] < 0)
    # vertex rules: exactly the best / worst vertex elsewhere
    np.testing.assert_array_equal(res.hi[~up], vc[~up].max(axis=1))
    np.testing.assert_array_equal(res.lo[~down], vc[~down].min(axis=1))


@pytest.mark.parametrize("kind", ["realistic_D32", "mixed", "negative", "random", "duplicate", "lowD3"])
def test_hull_matches_clarabel(instances, kind, record_property):
    X, t, G, a = instances[kind]
    m = 20
    rng = np.random.default_rng(23)
    allowed = rng.random((m, N_FEAT)) < 0.5
    allowed[:, 0] = True
    allowed[: m // 2] = True  # half the rows unrestricted
    res = hull_intervals(G[:m], a[:m], allowed=allowed)
    vc = np.where(allowed, _vertex_cos(G[:m], a[:m]), np.nan)
    worst = 0.0
    for i in range(m):
        if np.nanmax(vc[i]) > 0:
            ref = cvx_max_score(G[i], a[i], allowed=allowed[i])
            assert ref.status in CVX_OK
            worst = max(worst, abs(res.hi[i] - ref.value))
        else:
            assert res.hi[i] == np.nanmax(vc[i])
        if np.nanmin(vc[i]) < 0:
            ref = cvx_max_score(G[i], -a[i], allowed=allowed[i])
            assert ref.status in CVX_OK
            worst = max(worst, abs(res.lo[i] + ref.value))
        else:
            assert res.lo[i] == np.nanmin(vc[i])
    record_property("max_dev_clarabel", worst)
    # Clarabel's SOCP optimum is accurate to ~1e-11 on full-rank Grams and to
    # ~3e-9 on the rank-3 ones of lowD3 (measured; scipy's active set agrees
    # with ours to 1e-10 there, see test_hull_matches_projection_norm)
    assert worst <= 1e-8, f"interval bound off Clarabel by {worst:.3g}"


@pytest.mark.parametrize("kind", KINDS)
def test_hull_points_attain_bounds(instances, hull_results, kind, record_property):
    X, t, G, a = instances[kind]
    res = hull_results[kind]
    for lam in (res.lam_hi, res.lam_lo):
        assert np.all(lam >= 0)
        np.testing.assert_allclose(lam.sum(axis=1), 1.0, rtol=0, atol=4 * EPS)
    # same formula in Gram form: identical numbers
    np.testing.assert_array_equal(score_of(G, a, res.lam_hi), res.hi)
    np.testing.assert_array_equal(score_of(G, a, res.lam_lo), res.lo)
    # feature space: the rounding of G and a (~1e-16) relative to |F(lam)| >= 0.3 here
    dev = max(np.abs(_feature_cos(X, t, res.lam_hi) - res.hi).max(),
              np.abs(_feature_cos(X, t, res.lam_lo) - res.lo).max())
    record_property("max_dev_feature_cos", float(dev))
    assert dev <= 1e-10


def _simplex_samples(rng, n, n_dirichlet):
    """Dirichlet samples (two concentrations), the vertices and points on every edge."""
    d = np.concatenate([rng.dirichlet(np.ones(n), n_dirichlet), rng.dirichlet(np.full(n, 0.1), n_dirichlet)])
    verts = np.eye(n)
    i, j = np.triu_indices(n, 1)
    s = np.linspace(0, 1, 21)[1:-1]
    edges = (1 - s)[None, :, None] * verts[i][:, None] + s[None, :, None] * verts[j][:, None]
    return np.concatenate([d, verts, edges.reshape(-1, n)])


@pytest.mark.parametrize("kind", ["realistic_D16", "realistic_D64", "random", "mixed", "duplicate", "lowD5"])
def test_hull_brackets_dense_sampling(instances, hull_results, kind, record_property):
    X, t, G, a = instances[kind]
    res = hull_results[kind]
    rng = np.random.default_rng(31)
    m = 12
    S = _simplex_samples(rng, N_FEAT, 4000)
    cos = _feature_cos(X[:m], t[:m], np.broadcast_to(S, (m,) + S.shape))
    ok = np.isfinite(cos)  # low-D hulls may contain the origin: the cosine is undefined there
    hi, lo = res.hi[:m], res.lo[:m]
    # every sampled score inside [lo, hi] up to the rounding of the feature-space cosine
    over = np.max(np.where(ok, cos - hi[:, None], -np.inf))
    under = np.max(np.where(ok, lo[:, None] - cos, -np.inf))
    assert over <= 1e-12 and under <= 1e-12, (over, under)
    # and the bounds are local extremes that the samples approach: points
    # moved by delta = 1e-4 from lam_hi towards samples never exceed hi, and the
    # closest is within delta * L of it, with L = 4 / ||F(lam_hi)|| bounding
    # |d cos / d delta| along directions of l1 length <= 2
    delta = 1e-4
    for lam, bound, sign in ((res.lam_hi[:m], hi, 1.0), (res.lam_lo[:m], lo, -1.0)):
        near = (1 - delta) * lam[:, None, :] + delta * S[None, :2000]
        c_near = _feature_cos(X[:m], t[:m], near)
        assert np.all(sign * (c_near - bound[:, None]) <= 1e-12)
        gap = np.min(sign * (bound[:, None] - c_near), axis=1)
        lip = 4.0 / np.sqrt(np.einsum("ni,nij,nj->n", lam, G[:m], lam))
        assert np.all(gap <= delta * lip), (gap.max(), (delta * lip).min())
    width = hi - lo
    g_hi = hi - np.max(np.where(ok, cos, -np.inf), axis=1)
    g_lo = np.min(np.where(ok, cos, np.inf), axis=1) - lo
    # informative only: how far plain sampling stays from the bounds (<= 15% of
    # the width on lowD5, < 4% on the realistic kinds)
    record_property("max_rel_sampling_gap_hi", float((g_hi / width).max()))
    record_property("max_rel_sampling_gap_lo", float((g_lo / width).max()))


def test_hull_subsets_match_reduced_problem(instances):
    # restricting by a mask equals dropping the disallowed features from G and a
    X, t, G, a = instances["mixed"]
    rng = np.random.default_rng(41)
    for _ in range(6):
        keep = np.concatenate([[True], rng.random(N_FEAT - 1) < 0.5])
        masked = hull_intervals(G, a, allowed=keep)
        idx = np.flatnonzero(keep)
        reduced = hull_intervals(G[:, idx][:, :, idx], a[:, idx])
        np.testing.assert_allclose(masked.hi, reduced.hi, rtol=0, atol=1e-13)
        np.testing.assert_allclose(masked.lo, reduced.lo, rtol=0, atol=1e-13)
        assert np.all(masked.lam_hi[:, ~keep] == 0) and np.all(masked.lam_lo[:, ~keep] == 0)
        np.testing.assert_array_equal(masked.degenerate, reduced.degenerate)


def test_hull_per_row_masks_and_raw_only(instances):
    X, t, G, a = instances["realistic_D32"]
    allowed = np.zeros(a.shape, dtype=bool)
    allowed[:, 0] = True
    res = hull_intervals(G, a, allowed=allowed)
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    np.testing.assert_array_equal(res.hi, raw)
    np.testing.assert_array_equal(res.lo, raw)
    full = hull_intervals(G, a)
    # more vertices can only widen the interval
    assert np.all(full.hi >= res.hi) and np.all(full.lo <= res.lo)


# ----------------------------------------------------------------------------
# single-expert segments


def _segment_grid(X, t, n_grid):
    """Scores on a rho grid for every Raw-expert segment: [N, K, n_grid].

    ``F(rho) = (1 - rho) R + rho E_k`` is expanded into the products of the
    feature vectors (``F.t`` and ``|F|^2`` from ``R.t``, ``E.t``, ``R.R``,
    ``R.E``, ``E.E``) to keep the grid small in memory.
    """
    rho = np.linspace(0.0, 1.0, n_grid)
    R, E = X[:, :, 0], X[:, :, 1:]
    rt = np.einsum("nd,nd->n", R, t)[:, None, None]
    et = np.einsum("ndk,nd->nk", E, t)[:, :, None]
    rr = np.einsum("nd,nd->n", R, R)[:, None, None]
    re_ = np.einsum("nd,ndk->nk", R, E)[:, :, None]
    ee = np.einsum("ndk,ndk->nk", E, E)[:, :, None]
    num = (1 - rho) * rt + rho * et
    quad = (1 - rho) ** 2 * rr + 2 * rho * (1 - rho) * re_ + rho**2 * ee
    return num / np.sqrt(quad), rho


@pytest.mark.parametrize("kind", KINDS)
def test_segments_match_dense_grid(instances, kind, record_property):
    X, t, G, a = instances[kind]
    m = 80
    X, t, G, a = X[:m], t[:m], G[:m], a[:m]
    res = segment_intervals(G, a)
    assert not res.degenerate.any()
    grid, rho = _segment_grid(X, t, 4001)
    h = rho[1] - rho[0]
    # on a grid with step h a smooth maximum is missed by at most |f''| h^2 / 8;
    # |f''| is estimated from the grid's own second differences
    curv = np.abs(np.diff(grid, 2, axis=2)).max(axis=(1, 2)) / h**2
    slack = curv * h**2 / 8 + 1e-12
    g_max, g_min = grid.max(axis=(1, 2)), grid.min(axis=(1, 2))
    assert np.all(res.hi >= g_max - 1e-12) and np.all(res.hi <= g_max + slack)
    assert np.all(res.lo <= g_min + 1e-12) and np.all(res.lo >= g_min - slack)
    record_property("max_grid_gap", float(max((res.hi - g_max).max(), (g_min - res.lo).max())))
    # the chosen experts: their segment reaches hi / lo (within the grid slack)
    rows = np.arange(m)
    seg_max = grid.max(axis=2)
    seg_min = grid.min(axis=2)
    raw = a[:, 0]
    e_hi, e_lo = res.expert_hi, res.expert_lo
    has = e_hi > 0
    assert np.all(seg_max[rows[has], e_hi[has] - 1] >= res.hi[has] - slack[has])
    # expert 0 only when no segment beats Raw
    assert np.all(g_max[~has] <= raw[~has] + 1e-12)
    has = e_lo > 0
    assert np.all(seg_min[rows[has], e_lo[has] - 1] <= res.lo[has] + slack[has])
    assert np.all(g_min[~has] >= raw[~has] - 1e-12)
    # lam on the chosen segment: at most two non-zeros, index 0 and the expert
    for lam, e in ((res.lam_hi, e_hi), (res.lam_lo, e_lo)):
        other = np.ones_like(lam, dtype=bool)
        other[:, 0] = False
        other[rows, e] = False
        assert np.all(lam[other] == 0) and np.all(lam >= 0)
        np.testing.assert_allclose(lam.sum(axis=1), 1.0, rtol=0, atol=2 * EPS)
    np.testing.assert_array_equal(score_of(G, a, res.lam_hi), res.hi)
    np.testing.assert_array_equal(score_of(G, a, res.lam_lo), res.lo)


@pytest.mark.parametrize("kind", ["realistic_D32", "mixed", "negative", "random", "duplicate"])
def test_segments_match_two_vertex_hulls(instances, kind):
    # an independent algorithm: each segment is the hull of {Raw, expert k},
    # solved by the batched NNLS; the single-expert interval is their union
    X, t, G, a = instances[kind]
    res = segment_intervals(G, a)
    his, los = [], []
    for k in range(1, N_FEAT):
        allowed = np.zeros(N_FEAT, dtype=bool)
        allowed[[0, k]] = True
        r = hull_intervals(G, a, allowed=allowed)
        his.append(r.hi)
        los.append(r.lo)
    # both are exact; the NNLS and the closed form round differently (~1e-15)
    np.testing.assert_allclose(res.hi, np.max(his, axis=0), rtol=0, atol=1e-13)
    np.testing.assert_allclose(res.lo, np.min(los, axis=0), rtol=0, atol=1e-13)


def test_segments_with_allowed_masks(instances):
    X, t, G, a = instances["mixed"]
    rng = np.random.default_rng(43)
    allowed = rng.random(a.shape) < 0.4
    allowed[:, 0] = True
    res = segment_intervals(G, a, allowed=allowed)
    assert np.all(allowed[np.arange(len(a)), res.expert_hi])
    assert np.all(allowed[np.arange(len(a)), res.expert_lo])
    m = 60
    grid, _ = _segment_grid(X[:m], t[:m], 2001)
    grid = np.where(allowed[:m, 1:, None], grid, np.nan)
    raw = a[:m, 0]
    g_max = np.fmax(np.nanmax(np.where(allowed[:m, 1:, None], grid, -np.inf), axis=(1, 2)), raw)
    g_min = np.fmin(np.nanmin(np.where(allowed[:m, 1:, None], grid, np.inf), axis=(1, 2)), raw)
    # grid step 5e-4 and |f''| <= ~10 here: misses at most ~3e-7
    assert np.all(res.hi[:m] >= g_max - 1e-12) and np.all(res.hi[:m] <= g_max + 1e-6)
    assert np.all(res.lo[:m] <= g_min + 1e-12) and np.all(res.lo[:m] >= g_min - 1e-6)
    # no expert allowed: Raw only
    none = np.zeros(N_FEAT, dtype=bool)
    none[0] = True
    r0 = segment_intervals(G, a, allowed=none)
    np.testing.assert_array_equal(r0.hi, a[:, 0] / np.sqrt(G[:, 0, 0]))
    np.testing.assert_array_equal(r0.lo, r0.hi)
    assert np.all(r0.expert_hi == 0) and np.all(r0.expert_lo == 0)


def test_segment_closed_form_small_case():
    # Raw = e1, expert = e2 in the plane, text at angle phi: hi = 1 (the text is
    # inside the cone), lo = min(cos phi, sin phi)
    phi = 0.3
    G = np.eye(2)
    a = np.array([np.cos(phi), np.sin(phi)])
    res = segment_intervals(G, a)
    assert abs(res.hi[0] - 1.0) <= 1e-15 and res.expert_hi[0] == 1
    # maximiser direction (cos phi, sin phi) normalised to sum 1
    np.testing.assert_allclose(res.lam_hi[0], a / a.sum(), atol=1e-15)
    assert res.lo[0] == np.sin(phi) and res.expert_lo[0] == 1
    # text outside the cone on the Raw side: no expert beats Raw for hi
    res = segment_intervals(G, np.array([0.6, -0.8]))
    assert res.hi[0] == 0.6 and res.expert_hi[0] == 0 and res.lo[0] == -0.8


# ----------------------------------------------------------------------------
# degenerate action sets


def _with_anti_raw(X, t, k):
    X = X.copy()
    X[:, :, k] = -X[:, :, 0]
    G = np.einsum("ndi,ndj->nij", X, X)
    a = np.einsum("ndi,nd->ni", X, t)
    return X, G, a


def test_degenerate_anti_raw_expert_is_flagged(instances):
    X, t, G, a = instances["realistic_D32"]
    X2, G2, a2 = _with_anti_raw(X[:50], t[:50], 3)
    seg = segment_intervals(G2, a2)
    hull = hull_intervals(G2, a2)
    assert seg.degenerate.all() and hull.degenerate.all()
    # the segment through the origin jumps from +cos(Raw) to -cos(Raw): both reachable
    assert np.all(seg.hi >= np.abs(a2[:, 0]) - 1e-15) and np.all(seg.lo <= -np.abs(a2[:, 0]) + 1e-15)
    # disallowing that expert removes the flag
    allowed = np.ones(N_FEAT, dtype=bool)
    allowed[3] = False
    assert not segment_intervals(G2, a2, allowed=allowed).degenerate.any()
    assert not hull_intervals(G2, a2, allowed=allowed).degenerate.any()
    # nearly anti-parallel (distance from the origin ~ 7e-3 >> tol) is not flagged
    X3 = X[:50].copy()
    noise = _unit(np.random.default_rng(0).standard_normal(X3[:, :, 0].shape), 1)
    X3[:, :, 3] = _unit(-X3[:, :, 0] + 1e-2 * noise, 1)
    G3 = np.einsum("ndi,ndj->nij", X3, X3)
    a3 = np.einsum("ndi,nd->ni", X3, t[:50])
    assert not segment_intervals(G3, a3).degenerate.any()
    assert not hull_intervals(G3, a3).degenerate.any()


@pytest.mark.parametrize("dist", [1e-7, 5e-7, 2e-6, 1e-5, 1e-4])
def test_degenerate_threshold_is_a_distance(dist):
    # Raw and one expert with G_01 = c: the segment's distance from the origin is
    # sqrt((1 + c) / 2), so c = 2 dist^2 - 1 puts it at `dist`; flagged iff <= tol
    c = 2 * dist**2 - 1
    G = np.array([[1.0, c], [c, 1.0]])
    a = np.array([0.3, -0.3 + 1e-3 * dist])
    for tol in (1e-6, 3e-5):
        expected = dist <= tol
        assert segment_intervals(G, a, tol=tol).degenerate[0] == expected, (dist, tol)
        assert hull_intervals(G, a, tol=tol).degenerate[0] == expected, (dist, tol)


def test_degenerate_origin_in_hull_is_flagged():
    # three experts at 120 degrees in a plane orthogonal to nothing special: the
    # origin is their barycentre, while no pair is anti-parallel
    rng = np.random.default_rng(51)
    D = 16
    N = 40
    Q = np.linalg.qr(rng.standard_normal((N, D, D)))[0]
    ang = 2 * np.pi * np.arange(3) / 3
    tri = np.cos(ang)[None, None, :] * Q[:, :, :1] + np.sin(ang)[None, None, :] * Q[:, :, 1:2]
    raw = _unit(Q[:, :, 2] + 0.5 * Q[:, :, 0], 1)[:, :, None]
    others = _unit(raw + 0.3 * rng.standard_normal((N, D, 6)) / np.sqrt(D), 1)
    X = np.concatenate([raw, tri, others], axis=2)
    t = _unit(rng.standard_normal((N, D)), 1)
    G = np.einsum("ndi,ndj->nij", X, X)
    a = np.einsum("ndi,nd->ni", X, t)
    res = hull_intervals(G, a)
    assert res.degenerate.all()
    assert not segment_intervals(G, a).degenerate.any()  # no segment passes through 0
    allowed = np.ones(N_FEAT, dtype=bool)
    allowed[2] = False  # drop one of the three
    assert not hull_intervals(G, a, allowed=allowed).degenerate.any()


def test_degenerate_matches_min_norm_reference(instances, hull_results, record_property):
    # low-D random features: the origin is in the hull of 10 vectors in R^3 for
    # most rows and not for some; compare with Clarabel's hull distance
    tol = 1e-6
    flagged_agree = 0
    for kind in ("lowD3", "lowD5"):
        X, t, G, a = instances[kind]
        res = hull_results[kind]
        for i in range(60):
            ref = cvx_min_norm_hull(G[i])
            assert ref.status in CVX_OK
            if ref.value <= 1e-8:  # Clarabel's distance accuracy ~1e-9 when 0
                assert res.degenerate[i], (kind, i, ref.value)
                flagged_agree += 1
            elif ref.value >= 1e-4:
                assert not res.degenerate[i], (kind, i, ref.value)
            # (1e-8, 1e-4): too close to tol for the reference to decide
    record_property("n_degenerate_confirmed", flagged_agree)
    assert flagged_agree > 10  # the test exercised the degenerate branch
    for kind in ("realistic_D16", "realistic_D32", "realistic_D64", "random", "mixed", "duplicate"):
        assert not hull_results[kind].degenerate.any(), kind
    assert tol == 1e-6  # the default used by hull_results


def test_degenerate_hull_bounds_are_sup_and_inf():
    # expert = -Raw and an orthogonal expert: the cone is a half-plane; sup/inf
    # over the defined points are still the projection norms
    G = np.array([[1.0, -1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    a = np.array([0.6, -0.6, 0.3])
    res = hull_intervals(G, a)
    assert res.degenerate[0]
    # cone = {x e1 + y e3 : y >= 0}, t = (0.6, *, 0.3): hi = |(0.6, 0.3)|, lo = -0.6
    assert abs(res.hi[0] - np.hypot(0.6, 0.3)) <= 1e-15
    assert abs(res.lo[0] + 0.6) <= 1e-15


# ----------------------------------------------------------------------------
# score_of and validation


def test_score_of_matches_feature_space(instances):
    X, t, G, a = instances["random"]
    rng = np.random.default_rng(61)
    lam = rng.dirichlet(np.ones(N_FEAT), len(a))
    np.testing.assert_allclose(score_of(G, a, lam), _feature_cos(X, t, lam), rtol=0, atol=1e-13)
    # broadcasting a single action over the batch
    np.testing.assert_allclose(score_of(G, a, lam[0]), _feature_cos(X, t, np.broadcast_to(lam[0], lam.shape)),
                               rtol=0, atol=1e-13)
    # a vanishing fused feature gives NaN
    G2 = np.array([[1.0, -1.0], [-1.0, 1.0]])
    assert np.isnan(score_of(G2, np.array([0.2, -0.2]), np.array([0.5, 0.5]))[0])


@pytest.mark.parametrize(
    ("call", "exc", "msg"),
    [
        (lambda: hull_intervals(np.eye(3)[None, :2], np.zeros(3)), ValueError,
         "`G` must have shape (n, n) or (N, n, n)"),
        (lambda: hull_intervals(np.eye(3), np.zeros(4)), ValueError,
         "`a` must have shape (3,) or (N, 3); found (4,)"),
        (lambda: hull_intervals(np.stack([np.eye(2)] * 3), np.zeros((2, 2))), ValueError,
         "`G` and `a` must have the same number of rows; found 3 and 2"),
        (lambda: hull_intervals(np.array([[1.0, 0.5], [0.0, 1.0]]), np.zeros(2)), ValueError,
         "`G` must be symmetric; row 0 has |G - G.T| max 0.5"),
        (lambda: hull_intervals(np.stack([np.eye(2), np.diag([1.0, 0.0])]), np.zeros(2)), ValueError,
         "`G` must have a positive diagonal; row 1 has min 0.0"),
        (lambda: hull_intervals(np.eye(2), np.array([[0.0, 0.0], [np.nan, 0.0]])), ValueError,
         "`a` must be finite; row 1 is not"),
        (lambda: hull_intervals(np.eye(2), np.zeros(2), allowed=np.array([False, True])), ValueError,
         "`allowed` must allow vertex 0 (Raw); row 0 does not"),
        (lambda: segment_intervals(np.eye(2), np.zeros(2), allowed=np.array([1, 1])), TypeError,
         "`allowed` must be a boolean mask; found dtype int64"),
        (lambda: segment_intervals(np.eye(2), np.zeros(2), allowed=np.ones(3, bool)), ValueError,
         "`allowed` must have shape (2,) or (1, 2); found (3,)"),
        (lambda: nnls_gram_batch(np.eye(2), np.zeros((2, 2)), allowed=np.array([[True, False], [False, False]])),
         ValueError, "`allowed` must allow at least one column; row 1 allows none"),
        (lambda: nnls_gram_batch(np.eye(2), np.zeros(2), max_iter=0), ValueError,
         "`max_iter` must be >= 1; found 0"),
        (lambda: hull_intervals(np.eye(2), np.zeros(2), tol=-1.0), ValueError, "`tol` must be finite and >= 0"),
        (lambda: score_of(np.eye(2), np.zeros(2), np.zeros((2, 3))), ValueError,
         "`lam` must have shape (2,) or (N, 2); found (2, 3)"),
    ],
)
def test_input_errors(call, exc, msg):
    with pytest.raises(exc, match=re.escape(msg)):
        call()


# ----------------------------------------------------------------------------
# row determinism (issue 8, section 0): a row's numbers depend on that row only


@pytest.mark.parametrize("kind", ["random", "realistic_D32", "duplicate"])
def test_intervals_and_scores_are_row_deterministic(instances, kind):
    """Rows of a batch, duplicated and shuffled into other positions and batch
    sizes, give bitwise the same intervals, points and scores as alone: exact
    ties stay exact, so the index tie-break decides them."""
    from solvers.realise import hit_scores

    X, t, G, a = instances[kind]
    rng = np.random.default_rng(83)
    base = np.arange(min(40, len(a)))
    pick = np.concatenate([base, rng.choice(base, 57), base[::-1]])
    lam = rng.dirichlet(np.ones(N_FEAT), len(a))
    for f in (hull_intervals, segment_intervals):
        ref = f(G[base], a[base])
        got = f(G[pick], a[pick])
        for name in ("lo", "hi", "lam_lo", "lam_hi", "degenerate", "status"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name)[np.searchsorted(base, pick)], name)
    s_ref = score_of(G[base], a[base], lam[base])
    np.testing.assert_array_equal(score_of(G[pick], a[pick], lam[pick]), s_ref[pick])
    for i in base[:5]:  # one row alone, a batch of one
        assert score_of(G[i], a[i], lam[i])[0] == s_ref[i]
    iv = hull_intervals(G[base], a[base])
    target = 0.5 * (iv.lo + iv.hi)
    e0 = np.eye(N_FEAT)[0]
    h_ref = hit_scores(G[base], a[base], iv.lam_lo, iv.lam_hi, target)
    h = hit_scores(G[pick], a[pick], iv.lam_lo[pick], iv.lam_hi[pick], target[pick])
    np.testing.assert_array_equal(h.value, h_ref.value[pick])
    np.testing.assert_array_equal(h.solution, h_ref.solution[pick])
    assert np.all(score_of(G[base], a[base], e0) == a[base, 0] / np.sqrt(G[base, 0, 0]))
