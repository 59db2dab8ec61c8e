"""Projections onto the capped simplex: numpy and torch vs cvxpy + Clarabel.

References: the conic solve of :func:`solvers.convex_checks.cvx_project_capped_simplex`
(objective values), the KKT conditions of the projection (exact, solver
free), finite differences (``torch.autograd.gradcheck``) and the closed-form
Jacobian of the projection onto a face of the simplex.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from solvers.convex_checks import cvx_project_capped_simplex
from solvers.projections import (
    project_capped_simplex,
    project_capped_simplex_torch,
    project_unit_interval,
    project_unit_interval_torch,
)

K = 9


def _groups(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random and adversarial rows, grouped by scale (one conic solve per group)."""
    n = 400
    dirichlet = rng.dirichlet(np.ones(K), size=n)
    faces = rng.dirichlet(np.ones(K), size=n) * rng.uniform(0.2, 0.99, (n, 1))
    faces[rng.random((n, K)) < 0.4] = 0.0  # on coordinate faces, inside the sum face
    ties = rng.integers(-2, 3, size=(n, K)) / 4.0  # many exact ties, some rows sum > 1
    ties[: n // 4] = 0.5  # all equal, sum 4.5
    on_face = rng.dirichlet(np.full(K, 0.3), size=n)
    on_face /= on_face.sum(axis=1, keepdims=True)  # sum == 1 up to one rounding
    on_face[n // 2 :, 0] = 1.0 - on_face[n // 2 :, 1:].sum(axis=1)  # sum == 1 to the last bit
    mixed_face = on_face.copy()
    mixed_face[:, -1] -= 0.5  # one negative entry, positive part sums above 1
    return {
        "normal": rng.standard_normal((2 * n, K)),
        "wide": rng.standard_normal((n, K)) * 5.0,
        "inside": rng.uniform(0.0, 1.0 / K, (n, K)) * 0.99,
        "faces": faces,
        "ties": ties,
        "dirichlet_sum1": dirichlet,
        "exact_sum1": on_face,
        "sum1_mixed_sign": mixed_face,
        "all_negative": -np.abs(rng.standard_normal((n, K))),
        "huge": rng.standard_normal((n, K)) * 1e6,
        "huge_positive": np.abs(rng.standard_normal((n, K))) * 1e6,
        "tiny": rng.standard_normal((n, K)) * 1e-12,
        "tiny_positive": np.abs(rng.standard_normal((n, K))) * 1e-12,
    }


def _kkt_violation(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Largest violation of the projection's KKT conditions, per row, in units of max(1, |x|).

    ``w`` is the projection of ``x`` onto ``{w >= 0, sum w <= 1}`` iff ``w`` is
    feasible and ``x - w = mu 1 - nu`` with ``mu >= 0`` (``mu > 0`` only when
    ``sum w = 1``), ``nu >= 0`` and ``nu_i = 0`` where ``w_i > 0``.
    """
    scale = np.maximum(1.0, np.abs(x).max(axis=1))
    r = x - w
    supp = w > 0
    n_supp = supp.sum(axis=1)
    mu = np.where(n_supp > 0, np.where(supp, r, 0.0).sum(axis=1) / np.maximum(n_supp, 1), 0.0)
    v_neg = np.maximum(-w, 0.0).max(axis=1)
    v_sum = np.maximum(w.sum(axis=1) - 1.0, 0.0)
    v_supp = np.where(supp, np.abs(r - mu[:, None]), 0.0).max(axis=1)
    v_off = np.where(~supp, np.maximum(r - mu[:, None], 0.0), 0.0).max(axis=1)
    v_mu = np.maximum(-mu, 0.0)
    v_comp = np.where(mu > 1e-12 * scale, np.abs(w.sum(axis=1) - 1.0), 0.0)
    return np.max(np.stack([v_neg, v_sum, v_supp, v_off, v_mu, v_comp]), axis=0) / scale


@pytest.fixture(scope="module")
def groups():
    return _groups(np.random.default_rng(20240611))


@pytest.fixture(scope="module")
def references(groups):
    return {name: cvx_project_capped_simplex(x) for name, x in groups.items()}


@pytest.mark.parametrize("impl", ["numpy", "torch"])
def test_projection_matches_clarabel_objective(groups, references, impl, record_property):
    worst = 0.0
    for name, x in groups.items():
        ref = references[name]
        assert ref.status == "optimal", name
        if impl == "numpy":
            w = project_capped_simplex(x)
        else:
            w = project_capped_simplex_torch(torch.from_numpy(x)).numpy()
        ours = np.sum((w - x) ** 2, axis=1)
        scale2 = np.maximum(1.0, np.abs(x).max(axis=1)) ** 2
        # ours is an exact projection: never worse than the solver's point
        # beyond float64 rounding of the objective (K * eps * scale^2 ~ 1e-15)
        assert np.all(ours <= ref.value + 1e-13 * scale2), name
        # Clarabel's point may violate the constraints by its feasibility
        # tolerance (measured ~2e-10 relative on these rows): allow 1e-9 * scale^2
        gap = np.max((ours - ref.value) / scale2)
        assert gap <= 1e-9, f"{name}: objective above Clarabel's by {gap:.3g} (relative)"
        worst = max(worst, float(np.max(np.abs(ours - ref.value) / scale2)))
    record_property("max_relative_objective_deviation", worst)
    assert worst < 1e-9, f"largest relative deviation from Clarabel: {worst:.3g}"


@pytest.mark.parametrize("impl", ["numpy", "torch"])
def test_projection_satisfies_kkt(groups, impl, record_property):
    worst = 0.0
    for name, x in groups.items():
        if impl == "numpy":
            w = project_capped_simplex(x)
        else:
            w = project_capped_simplex_torch(torch.from_numpy(x)).numpy()
        v = _kkt_violation(x, w)
        # sort + cumsum rounding: a few K * eps relative to max(1, |x|)
        assert v.max() <= 1e-13, f"{name}: KKT violation {v.max():.3g} at row {int(v.argmax())}"
        worst = max(worst, float(v.max()))
    record_property("max_kkt_violation", worst)


def test_kkt_checker_rejects_wrong_projections(groups):
    # the checker itself must fail on near-misses: clip-only and a shifted answer
    x = groups["normal"]
    over = np.maximum(x, 0).sum(axis=1) > 1
    assert np.all(_kkt_violation(x[over], np.maximum(x[over], 0.0)) > 1e-3)
    w = project_capped_simplex(x)
    w_bad = w.copy()
    w_bad[:, 0] = np.maximum(w_bad[:, 0] - 1e-6, 0.0)
    moved = w[:, 0] > 1e-6
    assert np.all(_kkt_violation(x[moved], w_bad[moved]) > 1e-7)


def test_torch_matches_numpy_exactly(groups):
    for name, x in groups.items():
        w_np = project_capped_simplex(x)
        w_t = project_capped_simplex_torch(torch.from_numpy(x)).numpy()
        scale = np.maximum(1.0, np.abs(x).max(axis=1, keepdims=True))
        # the same formula in both; only the reduction order may differ
        np.testing.assert_allclose(w_t, w_np, rtol=0, atol=1e-14 * scale.max(), err_msg=name)


def test_projection_is_idempotent_and_batched(groups, record_property):
    x = groups["normal"]
    w = project_capped_simplex(x)
    # the output may sum to 1 + a few ulps, so a second projection moves it by
    # rounding only (<= K * eps)
    excess = float(np.max(w.sum(axis=1) - 1.0))
    record_property("max_sum_excess", excess)
    assert excess <= K * np.finfo(float).eps
    np.testing.assert_allclose(project_capped_simplex(w), w, rtol=0, atol=K * np.finfo(float).eps)
    # leading axes are batch axes
    x3 = x[:300].reshape(3, 100, K)
    np.testing.assert_array_equal(project_capped_simplex(x3), w[:300].reshape(3, 100, K))
    t3 = project_capped_simplex_torch(torch.from_numpy(x3)).numpy()
    np.testing.assert_allclose(t3, w[:300].reshape(3, 100, K), atol=1e-15)


def _generic_points(rng: np.random.Generator, n: int, margin: float = 1e-3) -> np.ndarray:
    """Rows at least ``margin`` away from every kink of the projection."""
    out = []
    while len(out) < n:
        x = rng.standard_normal(K) * rng.choice([0.3, 1.0])
        clipped_sum = np.maximum(x, 0).sum()
        if abs(clipped_sum - 1.0) < margin or np.min(np.abs(x)) < margin:
            continue
        if clipped_sum > 1.0:
            u = np.sort(x)[::-1]
            css = np.cumsum(u) - 1.0
            r = np.nonzero(u - css / np.arange(1, K + 1) > 0)[0][-1]
            theta = css[r] / (r + 1)
            if np.min(np.abs(x - theta)) < margin:
                continue
        out.append(x)
    return np.array(out)


def test_torch_gradient_matches_finite_differences():
    rng = np.random.default_rng(7)
    x = _generic_points(rng, 24)
    over = np.maximum(x, 0).sum(axis=1) > 1
    assert over.any() and (~over).any()  # both regimes covered
    xt = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    # central differences with eps = 1e-6 on a piecewise-linear map away from
    # its kinks (margin 1e-3) are exact up to rounding ~ eps_mach / eps ~ 1e-10
    assert torch.autograd.gradcheck(project_capped_simplex_torch, (xt,), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_torch_jacobian_closed_form():
    # on the simplex face with support S the projection is x -> x - theta(x),
    # whose Jacobian is I_S - 1_S 1_S^T / |S|; off the support it is 0; inside
    # (clip only) it is diag(x > 0)
    rng = np.random.default_rng(11)
    for x in _generic_points(rng, 20):
        xt = torch.tensor(x, dtype=torch.float64)
        J = torch.autograd.functional.jacobian(project_capped_simplex_torch, xt).numpy()
        w = project_capped_simplex(x)
        S = w > 0
        if np.maximum(x, 0).sum() > 1:
            expected = np.diag(S.astype(float)) - np.outer(S, S) / S.sum()
        else:
            expected = np.diag((x > 0).astype(float))
        np.testing.assert_allclose(J, expected, atol=1e-14)


def test_unit_interval_projection():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.standard_normal(1000) * 2, [0.0, 1.0, -0.0, 1e-300, 1 + 1e-16]])
    p = project_unit_interval(x)
    # KKT of min (p - x)^2 on [0, 1]: p = x inside, else the nearer end
    inside = (x >= 0) & (x <= 1)
    np.testing.assert_array_equal(p[inside], x[inside])
    np.testing.assert_array_equal(p[x < 0], 0.0)
    np.testing.assert_array_equal(p[x > 1], 1.0)
    np.testing.assert_array_equal(project_unit_interval_torch(torch.from_numpy(x)).numpy(), p)


def test_projection_errors():
    with pytest.raises(ValueError, match=re.escape("`x` must have at least one axis")):
        project_capped_simplex(np.float64(1.0))
    with pytest.raises(ValueError, match=re.escape("`x` must be finite")):
        project_capped_simplex(np.array([0.1, np.nan]))
    assert project_capped_simplex(np.zeros((3, 0))).shape == (3, 0)
