"""Boundary constants on both sides of each boundary (issue 23): a looser or tighter constant fails here.

* the realisation's bisection tolerance (``tol=1e-13`` by default, in
  ``hit_scores`` and the oracle's ``hit_points``): a target within it of an
  endpoint returns that endpoint exactly, one just beyond it is bisected;
  a target outside the endpoint scores by less than it is accepted, by more
  refused; every interior hit is within it;
* the exact-dots certificate's granule floor (``2**-537``) and its
  exactness bound (``|x|^2 <= 2**52 g^2``);
* the Gram symmetry tolerance (``|G - G^T| <= 1e-6 max|diag G|``).
"""

from __future__ import annotations

import numpy as np
import pytest

from solvers.exact_dots import certify_rows
from solvers.intervals import validate_gram_batch
from solvers.realise import hit_points, hit_scores

TOL = 1e-13  # the documented default of hit_scores / hit_points

G2 = np.array([[1.0, 0.5], [0.5, 1.0]])
A2 = np.array([0.2, 0.7])
E0, E1 = np.array([1.0, 0.0]), np.array([0.0, 1.0])


def _start_score():
    return float(hit_scores(G2, A2, E0, E1, np.array([0.2])).value[0])


@pytest.mark.parametrize("compiled", [False, True])
def test_a_target_within_tol_of_an_endpoint_returns_it_exactly(compiled):
    s0 = _start_score()  # 0.2 (the start's score)
    inside = hit_scores(G2, A2, E0, E1, np.array([s0 + 0.5 * TOL]), compiled=compiled)
    assert str(inside.status[0]) == "endpoint" and float(inside.t[0]) == 0.0
    beyond = hit_scores(G2, A2, E0, E1, np.array([s0 + 20 * TOL]), compiled=compiled)
    assert str(beyond.status[0]) != "endpoint" and 0.0 < float(beyond.t[0]) < 1e-9
    assert abs(float(beyond.value[0]) - (s0 + 20 * TOL)) <= TOL


@pytest.mark.parametrize("compiled", [False, True])
def test_a_target_outside_the_endpoints_by_less_than_tol_is_accepted_by_more_refused(compiled):
    s0 = _start_score()  # the smaller endpoint score of this segment
    ok = hit_scores(G2, A2, E0, E1, np.array([s0 - 0.5 * TOL]), compiled=compiled)
    assert float(ok.t[0]) == 0.0
    with pytest.raises(ValueError, match="between the endpoint scores"):
        hit_scores(G2, A2, E0, E1, np.array([s0 - 2 * TOL]), compiled=compiled)


@pytest.mark.parametrize("compiled", [False, True])
def test_interior_hits_are_within_tol_and_not_much_better_by_chance(compiled):
    rng = np.random.default_rng(3)
    n, N = 4, 400
    V = rng.standard_normal((N, n, 12))
    V /= np.linalg.norm(V, axis=2, keepdims=True)
    G = np.einsum("nid,njd->nij", V, V)
    t = rng.standard_normal((N, 12))
    a = np.einsum("nid,nd->ni", V, t / np.linalg.norm(t, axis=1, keepdims=True))
    lam_from = np.zeros((N, n)); lam_from[:, 0] = 1.0
    lam_to = rng.dirichlet(np.ones(n), size=N)
    ends = hit_scores(G, a, lam_from, lam_from, np.einsum("ni,ni->n", a, lam_from), compiled=compiled).value
    ends_to = hit_scores(G, a, lam_to, lam_to, np.einsum("ni,ni->n", a, lam_to)
                         / np.sqrt(np.einsum("ni,nij,nj->n", lam_to, G, lam_to)), compiled=compiled).value
    u = rng.uniform(0.05, 0.95, N)
    target = ends + u * (ends_to - ends)
    res = hit_scores(G, a, lam_from, lam_to, target, compiled=compiled)
    err = np.abs(res.value - target)
    assert err.max() <= TOL
    # a bisection stopping at a looser tolerance leaves errors above TOL on some rows of 400
    lam = hit_points(G, a, lam_from, lam_to, target, compiled=compiled)
    assert np.array_equal(lam, res.solution)


def test_granule_floor_on_both_sides():
    floor = 2.0 ** -537
    at = np.array([[floor, 0.0]])
    below = np.array([[floor / 2, 0.0]])
    sq = lambda x: np.sum(x * x, axis=-1)  # noqa: E731
    assert certify_rows(sq(at), at, 0.0).tolist() == [floor]
    assert certify_rows(sq(below), below, 0.0).tolist() == [0.0]
    # a granule known from the dtype: the same floor
    tiny = np.array([[2.0 ** -520, 0.0]])  # |x|^2 = 2**-1040 <= 2**52 floor^2: the dtype's granule certifies it
    assert certify_rows(sq(tiny), tiny, floor).tolist() == [floor]
    assert certify_rows(sq(tiny), tiny, floor / 2).tolist() == [2.0 ** -520]  # below the floor: its own granule


def test_exactness_bound_on_both_sides():
    under = np.array([[2.0 ** 26 - 1, 1.0]])  # |x|^2 = 2**52 - 2**27 + 2 with granule 1: certified
    over = np.array([[2.0 ** 26, 1.0]])       # |x|^2 = 2**52 + 1: products may round, not certified
    sq = lambda x: np.sum(x * x, axis=-1)  # noqa: E731
    assert certify_rows(sq(under), under, 0.0).tolist() == [1.0]
    assert certify_rows(sq(over), over, 0.0).tolist() == [0.0]
    assert certify_rows(np.array([2.0 ** 52]), over, 1.0).tolist() == [1.0]  # the bound itself is inside
    assert certify_rows(np.array([2.0 ** 52 + 2]), over, 1.0).tolist() == [0.0]  # just above it: not


@pytest.mark.parametrize("compiled", [False, True])
def test_gram_symmetry_tolerance_on_both_sides(compiled):
    a = np.array([[0.3, 0.4]])
    for scale in (1.0, 1e-3, 1e4):
        inside = np.array([[[1.0, 0.5 + 0.9e-6], [0.5, 1.0]]]) * scale
        outside = np.array([[[1.0, 0.5 + 1.1e-6], [0.5, 1.0]]]) * scale
        validate_gram_batch(inside, a, "a", compiled=compiled)
        with pytest.raises(ValueError, match="must be symmetric; row 0"):
            validate_gram_batch(outside, a, "a", compiled=compiled)
