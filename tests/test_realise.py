"""Realising target scores on segments of routing actions.

References: the score recomputed from the returned weights in feature space
(actual random unit vectors in D dimensions), the closed-form roots of the
quadratic :math:`N(t)^2 = \\tau^2 Q(t)`, and the endpoint identities.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from solvers.intervals import hull_intervals, score_of
from solvers.realise import STATUS_ENDPOINT, STATUS_HIT, STATUS_MAX_ITER, hit_scores

N_FEAT = 10
EPS = np.finfo(float).eps


def _unit(x, axis):
    return x / np.linalg.norm(x, axis=axis, keepdims=True)


def _instances(rng, N, D, kind):
    if kind == "random":
        X = _unit(rng.standard_normal((N, D, N_FEAT)), 1)
        t = _unit(rng.standard_normal((N, D)), 1)
    else:  # correlated features (pairwise cosines ~0.8-0.97), weak text cosines
        u = _unit(rng.standard_normal((N, D)), 1)
        X = _unit(u[:, :, None] + rng.uniform(0.2, 0.45, (N, 1, N_FEAT))
                  * rng.standard_normal((N, D, N_FEAT)) / np.sqrt(D), 1)
        h = _unit(rng.standard_normal((N, D)), 1)
        beta = rng.uniform(0.2, 0.42, (N, 1))
        t = _unit(beta * u + np.sqrt(1 - beta**2) * h, 1)
        if kind == "mixed":
            t = _unit(t - 1.3 * np.einsum("nd,nd->n", t, u)[:, None] * u, 1)
    G = np.einsum("ndi,ndj->nij", X, X)
    a = np.einsum("ndi,nd->ni", X, t)
    return X, t, G, a


@pytest.fixture(scope="module", params=[("random", 32), ("realistic", 16), ("realistic", 64), ("mixed", 32)],
                ids=lambda p: f"{p[0]}_D{p[1]}")
def inst(request):
    kind, D = request.param
    rng = np.random.default_rng([D, len(kind)])  # fixed seed per instance set
    return _instances(rng, 400, D, kind)


def _feature_cos(X, t, lam):
    F = np.einsum("ndi,ni->nd", X, lam)
    return np.einsum("nd,nd->n", F, t) / np.linalg.norm(F, axis=1)


def _check_hits(X, t, G, a, lam_from, lam_to, target, res, record_property, label):
    assert np.all(np.isin(res.status, [STATUS_HIT, STATUS_ENDPOINT])), label
    err = np.abs(res.value - target)
    record_property(f"max_abs_target_error_{label}", float(err.max()))
    # bisection stops at tol = 1e-13; the returned value is recomputed from the
    # weights, which adds ~1e-16
    assert err.max() <= 1e-12, f"{label}: target missed by {err.max():.3g}"
    np.testing.assert_array_equal(res.value, score_of(G, a, res.solution))
    # the weights are the convex combination at t, hence a routing action
    assert np.all((res.t >= 0) & (res.t <= 1))
    np.testing.assert_allclose(res.solution, (1 - res.t)[:, None] * lam_from + res.t[:, None] * lam_to,
                               rtol=0, atol=2 * EPS)
    assert np.all(res.solution >= 0)
    np.testing.assert_allclose(res.solution.sum(axis=1), 1.0, rtol=0, atol=4 * EPS)
    # feature space: rounding of G and a relative to |F| >= 0.3 adds ~1e-15
    dev = np.abs(_feature_cos(X, t, res.solution) - target).max()
    assert dev <= 1e-12, f"{label}: feature-space score off target by {dev:.3g}"


def test_hits_targets_towards_hull_extremes(inst, record_property):
    X, t, G, a = inst
    rng = np.random.default_rng(2)
    N = len(a)
    hull = hull_intervals(G, a)
    e0 = np.zeros((N, N_FEAT))
    e0[:, 0] = 1.0
    raw = score_of(G, a, e0)
    u = rng.uniform(0, 1, N)
    # up: Raw -> argmax (increasing); down: Raw -> argmin (decreasing)
    up = raw + u * (hull.hi - raw)
    res = hit_scores(G, a, e0, hull.lam_hi, up)
    _check_hits(X, t, G, a, e0, hull.lam_hi, up, res, record_property, "raw_to_hi")
    down = raw + u * (hull.lo - raw)
    res = hit_scores(G, a, e0, hull.lam_lo, down)
    _check_hits(X, t, G, a, e0, hull.lam_lo, down, res, record_property, "raw_to_lo")
    # the reverse orientation of the same segments
    res = hit_scores(G, a, hull.lam_hi, e0, up)
    _check_hits(X, t, G, a, hull.lam_hi, e0, up, res, record_property, "hi_to_raw")


def test_hits_targets_on_random_segments_both_orientations(inst, record_property):
    X, t, G, a = inst
    rng = np.random.default_rng(3)
    N = len(a)
    lam_a = rng.dirichlet(np.full(N_FEAT, 0.5), N)
    lam_b = rng.dirichlet(np.full(N_FEAT, 0.5), N)
    s_a, s_b = score_of(G, a, lam_a), score_of(G, a, lam_b)
    target = s_a + rng.uniform(0, 1, N) * (s_b - s_a)
    ab = hit_scores(G, a, lam_a, lam_b, target)
    _check_hits(X, t, G, a, lam_a, lam_b, target, ab, record_property, "a_to_b")
    ba = hit_scores(G, a, lam_b, lam_a, target)
    _check_hits(X, t, G, a, lam_b, lam_a, target, ba, record_property, "b_to_a")
    assert np.any(s_b > s_a) and np.any(s_b < s_a)  # both orientations occur in each call


def _quadratic_roots(G, a, lam_from, lam_to, target):
    """Roots in [0, 1] of N(t)^2 = target^2 Q(t) with sign(N(t)) = sign(target)."""
    n0, n1 = a @ lam_from, a @ lam_to
    q00, q01, q11 = lam_from @ G @ lam_from, lam_from @ G @ lam_to, lam_to @ G @ lam_to
    dn = n1 - n0
    c2 = dn**2 - target**2 * (q00 - 2 * q01 + q11)
    c1 = 2 * n0 * dn - target**2 * 2 * (q01 - q00)
    c0 = n0**2 - target**2 * q00
    roots = np.roots([c2, c1, c0]) if abs(c2) > 1e-14 else np.array([-c0 / c1])
    roots = roots[np.isreal(roots)].real
    keep = (roots >= -1e-9) & (roots <= 1 + 1e-9) & (np.sign(n0 + roots * dn) == np.sign(target))
    return roots[keep]


def test_t_is_a_root_of_the_closed_form_equation(inst):
    X, t, G, a = inst
    rng = np.random.default_rng(4)
    m = 150
    lam_a = rng.dirichlet(np.ones(N_FEAT), m)
    lam_b = rng.dirichlet(np.ones(N_FEAT), m)
    s_a, s_b = score_of(G[:m], a[:m], lam_a), score_of(G[:m], a[:m], lam_b)
    target = s_a + rng.uniform(0.05, 0.95, m) * (s_b - s_a)
    res = hit_scores(G[:m], a[:m], lam_a, lam_b, target)
    for i in range(m):
        roots = _quadratic_roots(G[i], a[i], lam_a[i], lam_b[i], target[i])
        assert roots.size >= 1
        # np.roots is accurate to ~1e-12 here; the bisection's t is exact to
        # tol / |d cos/dt| with |d cos/dt| >= ~1e-3 on these segments
        assert np.min(np.abs(roots - res.t[i])) <= 1e-8, (i, roots, res.t[i])


def test_endpoint_targets_return_endpoints_exactly(inst):
    X, t, G, a = inst
    rng = np.random.default_rng(5)
    N = len(a)
    lam_a = rng.dirichlet(np.ones(N_FEAT), N)
    lam_b = rng.dirichlet(np.ones(N_FEAT), N)
    s_a, s_b = score_of(G, a, lam_a), score_of(G, a, lam_b)
    which = rng.random(N) < 0.5
    target = np.where(which, s_a, s_b)
    res = hit_scores(G, a, lam_a, lam_b, target)
    assert np.all(res.status == STATUS_ENDPOINT)
    np.testing.assert_array_equal(res.t, np.where(which, 0.0, 1.0))
    np.testing.assert_array_equal(res.solution, np.where(which[:, None], lam_a, lam_b))
    np.testing.assert_array_equal(res.value, target)


def test_scalar_target_and_unbatched_inputs():
    G = np.array([[1.0, 0.5], [0.5, 1.0]])
    a = np.array([0.2, 0.7])
    e0, e1 = np.eye(2)
    res = hit_scores(G, a, e0, e1, 0.5)
    assert res.value.shape == (1,) and abs(res.value[0] - 0.5) <= 1e-13
    # broadcast one G / a over several target rows via 2-D endpoints
    res = hit_scores(G, a, np.tile(e0, (3, 1)), np.tile(e1, (3, 1)), np.array([0.3, 0.5, 0.65]))
    np.testing.assert_allclose(res.value, [0.3, 0.5, 0.65], rtol=0, atol=1e-13)


def test_segment_through_origin_reports_max_iter():
    # expert = -Raw: the score jumps from +0.4 to -0.4 at t = 1/2; 0 is never hit
    G = np.array([[1.0, -1.0], [-1.0, 1.0]])
    a = np.array([0.4, -0.4])
    res = hit_scores(G, a, np.array([1.0, 0.0]), np.array([0.0, 1.0]), 0.0)
    assert res.status[0] == STATUS_MAX_ITER
    # the closest points found are next to the jump, where |F| ~ 1e-8 and the
    # Gram-form score carries rounding ~ eps / |F|^2 * |F| ~ 1e-8
    assert abs(abs(res.value[0]) - 0.4) <= 1e-7
    assert abs(res.t[0] - 0.5) <= 1e-7


@pytest.mark.parametrize(
    ("kwargs", "exc", "msg"),
    [
        ({"target": 0.9}, ValueError,
         "`target` must lie between the endpoint scores; row 0 has target 0.9 outside [0.2, 0.7]"),
        ({"target": np.nan}, ValueError, "`target` must be finite; row 0 is not"),
        ({"target": np.zeros(3)}, ValueError, "`target` must be a scalar or have shape (1,); found (3,)"),
        ({"lam_from": np.zeros(2)}, ValueError, "`lam_from` must give a non-zero fused feature; row 0 gives 0"),
        ({"lam_to": np.zeros(3)}, ValueError, "`lam_to` must have shape (2,) or (N, 2); found (3,)"),
        ({"max_iter": 0}, ValueError, "`max_iter` must be >= 1; found 0"),
        ({"tol": -1.0}, ValueError, "`tol` must be finite and >= 0; found -1.0"),
    ],
)
def test_input_errors(kwargs, exc, msg):
    args = {"G": np.array([[1.0, 0.5], [0.5, 1.0]]), "a": np.array([0.2, 0.7]),
            "lam_from": np.array([1.0, 0.0]), "lam_to": np.array([0.0, 1.0]), "target": 0.5}
    opts = {k: kwargs.pop(k) for k in ("max_iter", "tol") if k in kwargs}
    args.update(kwargs)
    with pytest.raises(exc, match=re.escape(msg)):
        hit_scores(args["G"], args["a"], args["lam_from"], args["lam_to"], args["target"], **opts)
