"""The router's model, scores and loss terms (paper Eq. 1-8, 12-15), on tiny hand-made inputs."""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest
import torch

from qmsr_oracle.router import Router, RouterConfig
from qmsr_oracle.router import losses as L
from qmsr_oracle.router.model import masked_mean_max
from qmsr_oracle.router.scoring import fused_scores, ste_onehot

torch.set_num_threads(1)

# float32 outputs of the same rows reduced in another order (padding, permutation)
# differ by a few ulps of values of order 1: 1e-5 absolute is ~100 ulps
F32_ORDER_TOL = 1e-5


def _router(D=12, K=3, H=16, P=4, seed=0):
    torch.manual_seed(seed)
    return Router(RouterConfig(dim=D, experts=tuple(f"E{i}" for i in range(K)), hidden=H, perspectives=P)).eval()


def _inputs(B=2, C=6, D=12, seed=1):
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(B, C, D, generator=g)
    text = torch.randn(B, D, generator=g)
    mask = torch.ones(B, C, dtype=torch.bool)
    mask[0, 4:] = False
    return raw, text, mask


def test_shapes_and_padding_zero():
    r = _router()
    raw, text, mask = _inputs()
    out = r(raw, text, mask)
    assert out.z.shape == (2, 6, 3) and out.p.shape == (2, 6, 3) and out.rho.shape == (2, 6)
    assert out.z_query.shape == (2, 3) and out.dz.shape == (2, 6, 3)
    valid = out.p[mask]
    torch.testing.assert_close(valid.sum(dim=-1), torch.ones(valid.shape[0]), atol=1e-6, rtol=0)
    assert bool(((out.rho[mask] > 0) & (out.rho[mask] < 1)).all())
    for t in (out.z, out.p, out.dz):
        assert bool((t[~mask] == 0).all())
    assert bool((out.rho[~mask] == 0).all())
    # z = z_query + dz (Eq. 4)
    torch.testing.assert_close(out.z[mask], (out.z_query[:, None, :] + out.dz)[mask])


def test_padding_never_changes_outputs():
    """Garbage (NaN, huge) in padded rows and extra padding leave valid outputs unchanged."""
    r = _router()
    raw, text, mask = _inputs()
    ref = r(raw, text, mask)
    raw2 = torch.cat([raw, torch.full((2, 3, 12), float("nan"))], dim=1)
    raw2[0, 4:6] = 1e30
    mask2 = torch.cat([mask, torch.zeros(2, 3, dtype=torch.bool)], dim=1)
    out = r(raw2, text, mask2)
    for a, b in zip(ref, out):
        if a.ndim >= 2 and a.shape[1] == 6 and b.shape[1] == 9:
            torch.testing.assert_close(b[:, :6][mask], a[mask], atol=F32_ORDER_TOL, rtol=0)
            assert bool(torch.isfinite(b).all())
        else:
            torch.testing.assert_close(b, a, atol=F32_ORDER_TOL, rtol=0)
    # a sample alone gives what it gives in a batch
    one = r(raw[1:], text[1:], mask[1:])
    torch.testing.assert_close(one.p[0], ref.p[1], atol=F32_ORDER_TOL, rtol=0)


def test_permutation_equivariance_and_invariant_context():
    r = _router()
    raw, text, mask = _inputs()
    mask[:] = True
    ref = r(raw, text, mask)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    out = r(raw[:, perm], text, mask)
    torch.testing.assert_close(out.p, ref.p[:, perm], atol=F32_ORDER_TOL, rtol=0)
    torch.testing.assert_close(out.rho, ref.rho[:, perm], atol=F32_ORDER_TOL, rtol=0)
    torch.testing.assert_close(out.z_query, ref.z_query)
    h = torch.randn(2, 6, 5)
    g = masked_mean_max(h, mask)
    torch.testing.assert_close(masked_mean_max(h[:, perm], mask), g, atol=1e-6, rtol=0)
    # the context is the mean and max of the valid rows, computed by hand
    m = mask.clone()
    m[1, 2:] = False
    g = masked_mean_max(h, m)
    torch.testing.assert_close(g[1, :5], h[1, :2].mean(dim=0))
    torch.testing.assert_close(g[1, 5:], h[1, :2].amax(dim=0))
    # a sample without valid candidates gets a zero context, not -inf / NaN
    assert bool((masked_mean_max(h, torch.zeros_like(m)) == 0).all())


def test_context_depends_on_the_other_candidates():
    """The global context is real: changing one candidate changes the others' outputs."""
    r = _router()
    raw, text, mask = _inputs()
    ref = r(raw, text, mask)
    raw2 = raw.clone()
    raw2[1, 5] = torch.randn(12)
    out = r(raw2, text, mask)
    assert not torch.allclose(out.p[1, 0], ref.p[1, 0])
    torch.testing.assert_close(out.p[0], ref.p[0])       # another sample: untouched


def test_forward_rejects_bad_inputs():
    r = _router()
    raw, text, mask = _inputs()
    with pytest.raises(ValueError, match=re.escape("`raw` must have shape [B, C, 12]; found (2, 6, 5)")):
        r(raw[..., :5], text, mask)
    with pytest.raises(TypeError, match=re.escape("`mask` must be a bool tensor; found dtype torch.int64")):
        r(raw, text, mask.long())
    with pytest.raises(ValueError, match=re.escape("`hidden` must be a positive integer; found 0")):
        RouterConfig(dim=4, experts=("A",), hidden=0)


def test_ste_forward_hard_backward_through_p():
    p = torch.tensor([[0.2, 0.5, 0.3], [0.6, 0.1, 0.3]], requires_grad=True)
    h = ste_onehot(p)
    assert torch.equal(h.detach(), torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
    c = torch.tensor([[1.0, -2.0, 3.0], [0.5, 4.0, -1.0]])
    (h * c).sum().backward()
    assert torch.equal(p.grad, c)   # d(h + p - sg(p))/dp is the identity


def test_ste_gradient_reaches_logits_through_scores():
    """Hard-branch scores depend on z only through the STE: their gradient is that of the p-mixture."""
    torch.manual_seed(0)
    G, a = _random_stats(1, 4, 3)
    z = torch.randn(1, 4, 3, dtype=torch.float64, requires_grad=True)
    rho = torch.full((1, 4), 0.6, dtype=torch.float64)
    p = torch.softmax(z, dim=-1)
    s_hard = fused_scores(G, a, rho, ste_onehot(p))
    onehot = torch.nn.functional.one_hot(p.argmax(-1), 3).to(p.dtype)
    torch.testing.assert_close(s_hard.detach(), fused_scores(G, a, rho, onehot))
    s_hard.sum().backward()
    g_ste = z.grad.clone()
    # reference: gradient of the scores w.r.t. the mixing vector at the one-hot, chained through p
    mix = onehot.clone().requires_grad_(True)
    fused_scores(G, a, rho, mix).sum().backward()
    z2 = z.detach().clone().requires_grad_(True)
    (torch.softmax(z2, dim=-1) * mix.grad).sum().backward()
    torch.testing.assert_close(g_ste, z2.grad)
    assert float(g_ste.abs().max()) > 0


def _random_stats(B, C, K, seed=0, D=7):
    g = np.random.default_rng(seed)
    V = g.normal(size=(B, C, K + 1, D)) + 2.0 * g.normal(size=(B, C, 1, D))
    V /= np.linalg.norm(V, axis=-1, keepdims=True)
    T = g.normal(size=(B, D))
    T /= np.linalg.norm(T, axis=-1, keepdims=True)
    G = np.einsum("bcid,bcjd->bcij", V, V)
    a = np.einsum("bcid,bd->bci", V, T)
    return torch.from_numpy(G), torch.from_numpy(a)


def test_fused_scores_match_features():
    """Eq. 7-8 / 13 from the Gram equal the cosine of the fused D-dimensional feature."""
    g = np.random.default_rng(3)
    D, K = 9, 4
    V = g.normal(size=(5, K + 1, D)) + g.normal(size=(5, 1, D))
    V /= np.linalg.norm(V, axis=-1, keepdims=True)
    T = g.normal(size=D)
    T /= np.linalg.norm(T)
    rho = g.uniform(size=5)
    mix = g.dirichlet(np.ones(K), size=5)
    F = (1 - rho)[:, None] * V[:, 0] + rho[:, None] * np.einsum("ce,ced->cd", mix, V[:, 1:])
    ref = F @ T / np.linalg.norm(F, axis=1)
    G = torch.from_numpy(np.einsum("cid,cjd->cij", V, V))
    a = torch.from_numpy(V @ T)
    got = fused_scores(G, a, torch.from_numpy(rho), torch.from_numpy(mix)).numpy()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-14)   # float64 rounding of cosines
    # rho = 0 is exactly the Raw score
    got0 = fused_scores(G, a, torch.zeros(5, dtype=torch.float64), torch.from_numpy(mix)).numpy()
    np.testing.assert_allclose(got0, V[:, 0] @ T, rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------
# loss terms against hand computations
# ---------------------------------------------------------------------------


def _case():
    """Two samples, three candidates (the last of sample 1 is padding), K = 2."""
    z = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [0.5, 0.5]],
                      [[0.3, -0.3], [2.0, 1.0], [9.0, 9.0]]], dtype=torch.float64)
    q = torch.tensor([[[1.0, 0.0], [0.25, 0.75], [0.0, 0.0]],
                      [[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]]], dtype=torch.float64)
    rho_star = torch.tensor([[0.5, 1.0, 0.0], [0.2, 0.0, 0.9]], dtype=torch.float64)
    iou = torch.tensor([[0.8, 0.1, 0.0], [0.6, 0.3, 0.7]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True], [True, True, False]])
    return z, q, rho_star, iou, mask


def _log_softmax(v):
    m = max(v)
    return [x - m - math.log(sum(math.exp(y - m) for y in v)) for x in v]


def test_distill_loss_by_hand():
    z, q, rho_star, iou, mask = _case()
    # active: (0,0) rho 0.5, (0,1) rho 1.0, (1,0) rho 0.2; (1,2) is padding, (0,2) and (1,1) have rho* = 0
    terms = []
    for (b, c) in [(0, 0), (0, 1), (1, 0)]:
        lp = _log_softmax(z[b, c].tolist())
        terms.append(rho_star[b, c].item() * -sum(qe * le for qe, le in zip(q[b, c].tolist(), lp)))
    ref = sum(terms) / (0.5 + 1.0 + 0.2)
    got = L.distill_loss(z, q, rho_star, mask)
    assert math.isclose(float(got), ref, rel_tol=1e-13)
    zero = L.distill_loss(z, q, torch.zeros_like(rho_star), mask)
    assert float(zero) == 0.0


def test_rho_loss_by_hand():
    _, _, rho_star, _, mask = _case()
    rho = torch.tensor([[0.5, 0.0, 0.9], [0.2, 0.6, 0.1]], dtype=torch.float64)
    # SmoothL1 (beta 1) = 0.5 d^2 for |d| < 1; averaged over the 5 valid candidates
    d = [0.0, 1.0, 0.9, 0.0, 0.6]
    ref = sum(0.5 * x * x if abs(x) < 1 else abs(x) - 0.5 for x in d) / 5
    assert math.isclose(float(L.rho_loss(rho, rho_star, mask)), ref, rel_tol=1e-13)


def test_prior_loss_by_hand():
    z, q, rho_star, iou, mask = _case()
    zq = torch.tensor([[0.2, -0.1], [1.0, 0.0]], dtype=torch.float64)
    # sample 0: weights Y * rho* = 0.8*0.5, 0.1*1.0 -> pi = (0.4*(1,0) + 0.1*(0.25,0.75)) / 0.5
    pi0 = [(0.4 * 1.0 + 0.1 * 0.25) / 0.5, (0.1 * 0.75) / 0.5]
    # sample 1: only (1,0) is active and valid: pi = q = (0, 1)
    pi1 = [0.0, 1.0]
    ce = [-sum(p * l for p, l in zip(pi, _log_softmax(zq[b].tolist()))) for b, pi in ((0, pi0), (1, pi1))]
    assert math.isclose(float(L.prior_loss(zq, q, rho_star, iou, mask)), sum(ce) / 2, rel_tol=1e-13)


def test_center_loss_by_hand():
    _, _, _, iou, mask = _case()
    dz = torch.tensor([[[1.0, -1.0], [3.0, 1.0], [7.0, 7.0]],
                       [[0.5, 0.0], [-1.0, 2.0], [100.0, 100.0]]], dtype=torch.float64)
    # sample 0: weights 0.8, 0.1, 0.0; sample 1: 0.6, 0.3 (padding excluded)
    m0 = [(0.8 * 1.0 + 0.1 * 3.0) / 0.9, (0.8 * -1.0 + 0.1 * 1.0) / 0.9]
    m1 = [(0.6 * 0.5 + 0.3 * -1.0) / 0.9, (0.6 * 0.0 + 0.3 * 2.0) / 0.9]
    ref = (sum(x * x for x in m0) + sum(x * x for x in m1)) / 2
    assert math.isclose(float(L.center_loss(dz, iou, mask)), ref, rel_tol=1e-13)


def test_rank_loss_by_brute_force():
    """Eq. 15 by a double loop over pairs (C < 10: every pair counts), averaged over samples."""
    scores = torch.tensor([[0.30, 0.10, 0.25, 0.20], [0.05, 0.40, 0.10, 0.0]], dtype=torch.float64)
    iou = torch.tensor([[0.2, 0.9, 0.0, 0.5], [0.7, 0.0, 0.3, 0.0]], dtype=torch.float64)
    mask = torch.tensor([[True] * 4, [True, True, True, False]])
    gamma = 20.0
    total = 0.0
    for b in range(2):
        n = int(mask[b].sum())
        s, y = scores[b, :n].tolist(), iou[b, :n].tolist()
        order = sorted(range(n), key=lambda i: (-s[i], i))
        rank = {c: r for r, c in enumerate(order)}
        ideal = sorted(y, reverse=True)
        idcg = sum(g / math.log2(r + 2) for r, g in enumerate(ideal[:10]))
        loss = 0.0
        for i, j in itertools.permutations(range(n), 2):
            if y[i] > y[j]:
                dn = abs(y[i] - y[j]) * abs(1 / math.log2(rank[i] + 2) - 1 / math.log2(rank[j] + 2)) / idcg
                loss += dn * math.log1p(math.exp(-gamma * (s[i] - s[j])))
        total += loss
    got = L.rank_loss(scores, iou, mask, gamma=gamma)
    assert math.isclose(float(got), total / 2, rel_tol=1e-12)
