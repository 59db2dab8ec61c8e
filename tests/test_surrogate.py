"""Tests of solvers.surrogate: the LambdaNDCG@10 loss (paper Eq. 15) and the surrogate oracle."""

from __future__ import annotations

import ast
import importlib.util
import math
import os
import pathlib
import re
import sys
import types

import numpy as np
import pytest
import torch

from solvers.surrogate import RUNNERS, SurrogateResult, lambda_ndcg_loss, solve_surrogate
from solvers.surrogate.iterate import _Adam
from solvers.surrogate.loss import _pair_loss, _pair_loss_grad, _pair_weights, _pairs, _ranks, _ranks_order
from solvers.surrogate.single import _AltPairs, _block_update, _single_parts, _single_scores
from solvers.surrogate.unrestricted import _scores, _scores_and_jac


# --------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------


def realistic(n, *, c_lo=8, c_hi=30, k=9, d=64, seed=0):
    """Padded statistics shaped like the paper's cache (unit features in R^64).

    Per candidate the K+1 features have pairwise cosines sqrt(r_v r_w) with
    r ~ U(0.9, 0.97) (so 0.9-0.97), cosines with the text about 0.15-0.4;
    1-2 candidates per sample with IoU in [0.6, 0.95], about 20% with IoU in
    [0.01, 0.4], the rest 0. Padding is interleaved (not only at the end).
    """
    rng = np.random.default_rng(seed)
    cs = rng.integers(c_lo, c_hi + 1, size=n)
    width = int(cs.max()) + 3
    G = np.zeros((n, width, k + 1, k + 1))
    a = np.zeros((n, width, k + 1))
    iou = np.zeros((n, width))
    mask = np.zeros((n, width), dtype=bool)
    for s in range(n):
        c = int(cs[s])
        t = rng.normal(size=d)
        t /= np.linalg.norm(t)
        y = np.zeros(c)
        hi = rng.choice(c, size=rng.integers(1, 3), replace=False)
        y[hi] = rng.uniform(0.6, 0.95, size=hi.size)
        low = (rng.random(c) < 0.2) & (y == 0)
        y[low] = rng.uniform(0.01, 0.4, size=low.sum())
        alpha = np.clip(0.24 + 0.08 * y + rng.normal(0, 0.04, c), 0.19, 0.37)
        z = rng.normal(size=(c, d))
        z -= np.outer(z @ t, t)
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        u = alpha[:, None] * t + np.sqrt(1 - alpha**2)[:, None] * z
        r = rng.uniform(0.9, 0.97, size=(c, k + 1))
        noise = rng.normal(size=(c, d, k + 1))
        noise -= u[:, :, None] * np.einsum("cdv,cd->cv", noise, u)[:, None, :]
        noise = np.linalg.qr(noise)[0].transpose(0, 2, 1)
        f = np.sqrt(r)[:, :, None] * u[:, None, :] + np.sqrt(1 - r)[:, :, None] * noise
        f /= np.linalg.norm(f, axis=2, keepdims=True)
        slots = np.sort(rng.choice(width, size=c, replace=False))
        G[s, slots] = np.einsum("cid,cjd->cij", f, f)
        a[s, slots] = f @ t
        iou[s, slots] = y
        mask[s, slots] = True
    return torch.from_numpy(G), torch.from_numpy(a), torch.from_numpy(iou), torch.from_numpy(mask)


def random_scores(shape, *, seed, levels=None):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, size=shape)
    if levels is not None:   # quantised: many exact ties
        s = np.round(s * levels) / levels
    return torch.from_numpy(s)


def random_iou(shape, *, seed):
    rng = np.random.default_rng(seed)
    y = rng.uniform(0, 1, size=shape)
    y[rng.random(shape) < 0.4] = 0.0
    y[rng.random(shape) < 0.1] = 0.5   # equal gains: pairs that do not count
    mask = rng.random(shape) < 0.85
    mask[:, 0] = True
    return torch.from_numpy(y), torch.from_numpy(mask)


# --------------------------------------------------------------------------
# loop references (independent of the module)
# --------------------------------------------------------------------------


def ref_ranks(s):
    """0-based ranks, descending, ties by index."""
    order = sorted(range(len(s)), key=lambda i: (-s[i], i))
    r = np.empty(len(s), dtype=int)
    for pos, i in enumerate(order):
        r[i] = pos
    return r


def ref_idcg(y, k=10):
    ys = sorted(y, reverse=True)[:k]
    return sum(g / math.log2(p + 2) for p, g in enumerate(ys))


def ref_ndcg(s, y, k=10):
    idcg = ref_idcg(y, k)
    if idcg == 0:
        return math.nan
    r = ref_ranks(s)
    return sum(y[i] / math.log2(r[i] + 2) for i in range(len(s)) if r[i] < k) / idcg


def ref_loss_grad(s, y, *, gamma, k=10, truncate=True):
    """Eq. 15 by a double loop over the pairs, and its gradient in the scores."""
    n = len(s)
    r = ref_ranks(s)
    idcg = ref_idcg(y, k)
    loss, grad = 0.0, np.zeros(n)
    for i in range(n):
        for j in range(n):
            if not y[i] > y[j]:
                continue
            if truncate and min(r[i], r[j]) >= k:
                continue
            w = abs(y[i] - y[j]) * abs(1 / math.log2(r[i] + 2) - 1 / math.log2(r[j] + 2)) / idcg
            x = -gamma * (s[i] - s[j])
            loss += w * np.logaddexp(0.0, x)
            dsig = gamma * w / (1.0 + math.exp(-x))
            grad[i] -= dsig
            grad[j] += dsig
    return loss, grad


def ref_scores(G, a, W):
    """Eq. 10 from the statistics (NaN on padding, where G = 0)."""
    lam = np.concatenate([1.0 - W.sum(-1, keepdims=True), W], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.einsum("...i,...i->...", a, lam) / np.sqrt(np.einsum("...i,...ij,...j->...", lam, G, lam))


# --------------------------------------------------------------------------
# the loss
# --------------------------------------------------------------------------


@pytest.mark.parametrize("truncate", [True, False])
@pytest.mark.parametrize("levels", [None, 4])
def test_loss_and_gradient_equal_loop_reference(truncate, levels):
    y, mask = random_iou((5, 23), seed=1)
    s = random_scores((5, 23), seed=2, levels=levels).requires_grad_(True)
    loss = lambda_ndcg_loss(s, y, mask, gamma=3.0, truncate=truncate)
    loss.sum().backward()
    for b in range(5):
        m = mask[b].numpy()
        ref, gref = ref_loss_grad(s[b].detach().numpy()[m], y[b].numpy()[m], gamma=3.0, truncate=truncate)
        # sums of at most 23^2 float64 terms of size <= 3: rounding ~1e-14, far inside 1e-12
        assert abs(float(loss[b].detach()) - ref) <= 1e-12 * max(1.0, ref)
        np.testing.assert_allclose(s.grad[b].numpy()[m], gref, rtol=0, atol=1e-12)
        assert np.all(s.grad[b].numpy()[~m] == 0)


@pytest.mark.parametrize("truncate", [True, False])
def test_pair_list_holds_exactly_the_weighted_pairs(truncate):
    # the flat pair list must be every valid (i, j) with Y_i > Y_j and nothing else, and the step's
    # weights exactly the non-zero |dNDCG_ij| of the double loop; cases: ties in the gains and in the
    # scores, a sample with all gains 0, one with all gains equal, padding interleaved
    y, mask = random_iou((6, 19), seed=21)
    y[2] = 0.0
    y[3] = 0.25
    s = random_scores((6, 19), seed=22, levels=3)
    pairs = _pairs(y, mask, 10)
    ranks = _ranks(s, mask)
    wts = _pair_weights(pairs, ranks, 10, truncate)
    c = y.shape[1]
    got_pairs = {(int(h) // c, int(h) % c, int(lo) % c) for h, lo in zip(pairs.hi, pairs.lo)}
    assert len(got_pairs) == pairs.hi.numel()          # no pair listed twice
    got_w = {(int(h) // c, int(h) % c, int(lo) % c): float(w) for h, lo, w in zip(wts.hi, wts.lo, wts.w)}
    want_pairs, want_w = set(), {}
    for b in range(6):
        valid = np.flatnonzero(mask[b].numpy())
        yb, rb = y[b].numpy(), ref_ranks(s[b].numpy()[valid])
        rank = dict(zip(valid, rb))
        idcg = ref_idcg(yb[valid])
        for i in valid:
            for j in valid:
                if yb[i] > yb[j]:
                    want_pairs.add((b, i, j))
                    if truncate and min(rank[i], rank[j]) >= 10:
                        continue
                    want_w[(b, i, j)] = (yb[i] - yb[j]) * abs(1 / math.log2(rank[i] + 2)
                                                             - 1 / math.log2(rank[j] + 2)) / idcg
    assert got_pairs == want_pairs
    assert not any(b in (2, 3) for b, _, _ in got_pairs)   # all-zero and all-equal gains: no pair
    assert set(got_w) == set(want_w)
    for key, w in want_w.items():
        assert got_w[key] == pytest.approx(w, rel=1e-14, abs=0)   # one product and quotient: rounding only
    # and the loss and gradient on that list are the loop reference's
    loss, grad = _pair_loss_grad(s, wts, pairs, 4.0)
    for b in range(6):
        m = mask[b].numpy()
        ref, gref = ref_loss_grad(s[b].numpy()[m], y[b].numpy()[m], gamma=4.0, truncate=truncate)
        assert abs(float(loss[b]) - ref) <= 1e-12 * max(1.0, ref)   # <= 19^2 float64 terms of size <= 4
        np.testing.assert_allclose(grad[b].numpy()[m], gref, rtol=0, atol=1e-12)
        assert np.all(grad[b].numpy()[~m] == 0)


def test_truncation_drops_pairs_below_the_top_k():
    # 12 candidates, the only relevant one last: with k = 10 its pairs with
    # ranks 10 and 11 are out, so the truncated loss is smaller
    s = torch.linspace(1.0, 0.0, 12, dtype=torch.float64)[None]
    y = torch.zeros(1, 12, dtype=torch.float64)
    y[0, 11] = 1.0
    mask = torch.ones(1, 12, dtype=torch.bool)
    full = float(lambda_ndcg_loss(s, y, mask, gamma=2.0, truncate=False)[0])
    trunc = float(lambda_ndcg_loss(s, y, mask, gamma=2.0, truncate=True)[0])
    idcg = 1.0
    d = lambda r: 1 / math.log2(r + 2)
    sp = lambda x: math.log1p(math.exp(x))
    expect_trunc = sum(abs(d(11) - d(r)) * sp(-2.0 * (s[0, 11] - s[0, r]).item()) for r in range(10)) / idcg
    expect_full = expect_trunc + abs(d(11) - d(10)) * sp(-2.0 * (s[0, 11] - s[0, 10]).item())
    assert trunc == pytest.approx(expect_trunc, rel=1e-14)   # a dozen terms: rounding only
    assert full == pytest.approx(expect_full, rel=1e-14)


def test_loss_without_pairs_is_zero():
    s = random_scores((2, 6), seed=3).requires_grad_(True)
    y = torch.zeros(2, 6, dtype=torch.float64)
    y[1] = 0.3   # all gains equal: no pair has Y_i > Y_j
    loss = lambda_ndcg_loss(s, y, torch.ones(2, 6, dtype=torch.bool))
    assert loss.tolist() == [0.0, 0.0]
    loss.sum().backward()
    assert torch.all(s.grad == 0)


def _load_allrank_lambda_loss(monkeypatch):
    """allRank's lambdaLoss from its own source file.

    ``import allrank.models.losses`` needs torchvision (through
    ``allrank.data.dataset_loading``), which is not installed. lambdaLoss.py
    itself needs only two constants from those modules, so they are read
    from the real source files and provided as stand-in modules while the
    real lambdaLoss.py is executed.
    """
    spec = importlib.util.find_spec("allrank")
    if spec is None:
        if os.environ.get("CI"):  # the README's test command installs it: a skip would hide the peer check
            pytest.fail("allRank is not installed (install it with `pip install --no-deps allrank`, as the README does)")
        pytest.skip("allRank is not installed")
    root = pathlib.Path(next(iter(spec.submodule_search_locations)))

    def constant(path, name):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == name for t in node.targets):
                return ast.literal_eval(node.value)
        raise LookupError(name)

    data = types.ModuleType("allrank.data.dataset_loading")
    data.PADDED_Y_VALUE = constant(root / "data" / "dataset_loading.py", "PADDED_Y_VALUE")
    losses = types.ModuleType("allrank.models.losses")
    losses.DEFAULT_EPS = constant(root / "models" / "losses" / "__init__.py", "DEFAULT_EPS")
    monkeypatch.setitem(sys.modules, "allrank.data.dataset_loading", data)
    monkeypatch.setitem(sys.modules, "allrank.models.losses", losses)
    mod_spec = importlib.util.spec_from_file_location("_allrank_lambdaLoss", root / "models" / "losses" / "lambdaLoss.py")
    mod = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(mod)
    return mod.lambdaLoss, data.PADDED_Y_VALUE


def test_untruncated_loss_equals_allrank_lambda_loss(monkeypatch):
    lambda_loss, padded = _load_allrank_lambda_loss(monkeypatch)
    gamma = 2.5
    y, mask = random_iou((4, 17), seed=5)
    s = random_scores((4, 17), seed=6)   # continuous: no ties (allRank's sort is not stable)
    for b in range(4):
        m = mask[b]
        sb = s[b][m][None].clone().requires_grad_(True)
        yb = y[b][m][None]
        ours = lambda_ndcg_loss(sb, yb, torch.ones_like(sb, dtype=torch.bool), gamma=gamma, truncate=False)[0]
        (g_ours,) = torch.autograd.grad(ours, sb)
        # allRank, padded with its padding value to the full width (padding sorts last there too)
        sp = s[b][None].clone().requires_grad_(True)
        labels = torch.where(mask[b], torch.log2(1 + y[b]), torch.full_like(y[b], float(padded)))[None]
        theirs = lambda_loss(sp, labels, weighing_scheme="lambdaRank_scheme", k=None, sigma=gamma,
                             reduction="sum", reduction_log="natural")
        (g_theirs,) = torch.autograd.grad(theirs, sp)
        # Conventions aligned:
        # * labels y = log2(1 + IoU): allRank's gain 2^y - 1 is the IoU (to 1 ulp);
        # * with k=None allRank normalises by the IDCG of the WHOLE list, Eq. 15 by IDCG@10:
        #   ours = theirs * IDCG_full / IDCG@10;
        # * its discounts are computed in float32 (`pos_idxs.float()`): relative error ~6e-8, amplified
        #   by the cancellation in |1/D_i - 1/D_j| of near ranks (about 1/(r ln 2 * delta) <= 1e2 here):
        #   rtol 1e-5; the loop test above checks the same quantity to 1e-12;
        # * its pairs are y_i > y_j over valid items, the weights are constants (gathered, no grad) and
        #   -log(sigmoid(sigma x)) = softplus(-sigma x); its eps clamps (1e-10) are not reached here.
        yv = yb[0].numpy()
        scale = ref_idcg(yv, k=len(yv)) / ref_idcg(yv, k=10)
        assert float(ours.detach()) == pytest.approx(float(theirs.detach()) * scale, rel=1e-5)
        np.testing.assert_allclose(g_ours[0].numpy(), g_theirs[0][m].numpy() * scale, rtol=1e-5, atol=1e-9)
        assert np.all(g_theirs[0][~m].numpy() == 0)


def test_gradient_through_scores_matches_finite_differences():
    G, a, y, mask = realistic(3, c_lo=5, c_hi=7, k=3, seed=7)
    rng = np.random.default_rng(8)
    W0 = torch.from_numpy(rng.dirichlet(np.ones(5), size=mask.shape)[..., 1:4] * 0.9)
    with torch.no_grad():
        S0 = _scores(G, a, W0)
        pairs = _pairs(y, mask, 10)
        weights = _pair_weights(pairs, _ranks(S0, mask), 10, True)   # fixed |dNDCG|

    def f(W):
        return _pair_loss(_scores(G, a, W), weights, pairs, 20.0)

    W = W0.clone().requires_grad_(True)
    # central differences in float64: gradcheck's default eps 1e-6 / atol 1e-5 / rtol 1e-3
    assert torch.autograd.gradcheck(f, (W,))
    # the solver's analytic gradient (dL/dS through dS/dW) equals autograd's
    (g_auto,) = torch.autograd.grad(f(W).sum(), W)
    with torch.no_grad():
        S, jac = _scores_and_jac(G, a, W0)
        _, gS = _pair_loss_grad(S, weights, pairs, 20.0)
    torch.testing.assert_close(gS[..., None] * jac * mask[..., None], g_auto, rtol=1e-10, atol=1e-13)


def test_single_segment_scores_and_derivative():
    G, a, _, mask = realistic(2, c_lo=4, c_hi=6, k=4, seed=9)
    rho = torch.from_numpy(np.random.default_rng(10).uniform(0.05, 0.95, size=(2, mask.shape[1], 4)))
    s, ds = _single_scores(_single_parts(G, a), rho, jac=True)
    Gn, an, r = G.numpy(), a.numpy(), rho.numpy()
    for e in range(4):
        W = np.zeros(r.shape)
        W[..., e] = r[..., e]
        ref = ref_scores(Gn, an, W)
        np.testing.assert_allclose(s[..., e].numpy()[mask.numpy()], ref[mask.numpy()], rtol=0, atol=1e-14)
        h = 1e-6
        W[..., e] = r[..., e] + h
        up = ref_scores(Gn, an, W)
        W[..., e] = r[..., e] - h
        dn = ref_scores(Gn, an, W)
        # central difference: truncation O(h^2 s''') ~ 1e-12, rounding ~1e-16 / h = 1e-10
        np.testing.assert_allclose(ds[..., e].numpy()[mask.numpy()], ((up - dn) / (2 * h))[mask.numpy()],
                                   rtol=0, atol=1e-8)


@pytest.mark.parametrize("truncate", [True, False])
def test_alternative_losses_are_exact_loss_changes(truncate):
    # alt[c, e] - alt[c, e_c] must be the change of the fixed-weight loss when only c moves to expert e
    G, a, y, mask = realistic(3, c_lo=12, c_hi=16, k=4, seed=11)
    rng = np.random.default_rng(12)
    rho = torch.from_numpy(rng.uniform(0, 1, size=(3, mask.shape[1], 4)))
    choice = torch.from_numpy(rng.integers(0, 4, size=mask.shape))
    s_alt = _single_scores(_single_parts(G, a), rho)
    S = torch.gather(s_alt, 2, choice[..., None])[..., 0]
    pairs = _pairs(y, mask, 10)
    ranks, order = _ranks_order(S, mask)
    weights = _pair_weights(pairs, ranks, 10, truncate)
    terms = _AltPairs(ranks, order, pairs, 10, truncate, 7.0).losses(s_alt, S)
    base = _pair_loss(S, weights, pairs, 7.0)
    for b in range(3):
        for c in np.flatnonzero(mask[b].numpy()):
            for e in range(4):
                S2 = S.clone()
                S2[b, c] = s_alt[b, c, e]
                delta = float(_pair_loss(S2, weights, pairs, 7.0)[b] - base[b])
                expect = float(terms[b, c, e] - terms[b, c, choice[b, c]])
                # differences of O(1) sums in float64
                assert abs(delta - expect) <= 1e-12


def test_loss_input_validation():
    s = torch.zeros(2, 3, dtype=torch.float64)
    y = torch.zeros(2, 3, dtype=torch.float64)
    m = torch.ones(2, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match=re.escape("`scores` must have shape [B, C]; found shape (3,)")):
        lambda_ndcg_loss(s[0], y, m)
    with pytest.raises(TypeError, match=re.escape("`mask` must be a bool tensor; found dtype torch.float64")):
        lambda_ndcg_loss(s, y, y)
    bad = y.clone()
    bad[1, 2] = 1.5
    with pytest.raises(ValueError, match=re.escape("`iou` must lie in [0, 1] on valid candidates; found 1.5 in row 1")):
        lambda_ndcg_loss(s, bad, m)
    with pytest.raises(ValueError, match=re.escape("`gamma` must be finite and > 0; found -1.0")):
        lambda_ndcg_loss(s, y, m, gamma=-1.0)


# --------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------

# one short, gentle run from Raw keeps the tests fast and their histories one row (defaults: restarts 2, lr 0.2)
SOLVE = dict(max_iter=40, lr=0.05, restarts=0)


@pytest.fixture(scope="module")
def instance():
    G, a, y, mask = realistic(12, seed=13)
    y[3] = 0.0   # an unscored sample (IDCG = 0)
    return G, a, y, mask


@pytest.fixture(scope="module")
def solved(instance):
    return {space: solve_surrogate(*instance, space=space, **SOLVE) for space in sorted(RUNNERS)}


def raw_ndcg(G, a, y, mask):
    s = ref_scores(G.numpy(), a.numpy(), np.zeros(a.shape[:2] + (a.shape[2] - 1,)))
    return np.array([ref_ndcg(s[b][mask[b].numpy()], y[b].numpy()[mask[b].numpy()]) for b in range(len(s))])


@pytest.mark.parametrize("space", sorted(RUNNERS))
def test_solver_improves_on_raw_and_reports_its_iterate(instance, solved, space):
    G, a, y, mask = instance
    res = solved[space]
    assert isinstance(res, SurrogateResult)
    raw = raw_ndcg(G, a, y, mask)
    ok = ~np.isnan(raw)
    assert np.array_equal(np.isnan(res.value), ~ok)
    # best-iterate keeping: never below Raw (the first iterate; 1e-12: the same ranking's NDCG summed
    # in another order); strictly better on average
    assert np.all(res.value[ok] >= raw[ok] - 1e-12)
    assert res.value[ok].mean() > raw[ok].mean()
    m = mask.numpy()
    # returned scores are those of the returned weights (same formula, different evaluation order)
    S = ref_scores(G.numpy(), a.numpy(), res.solution)
    np.testing.assert_allclose(res.scores[m], S[m], rtol=0, atol=1e-12)
    assert np.all(np.isnan(res.scores[~m]))
    assert np.all(res.solution[~m] == 0)
    # value is the true NDCG@10 of those scores
    for b in np.flatnonzero(ok):
        assert res.value[b] == pytest.approx(ref_ndcg(res.scores[b][m[b]], y[b].numpy()[m[b]]), abs=1e-12)
    # the unscored sample keeps Raw
    assert np.all(res.solution[3] == 0)
    assert res.history["loss"].shape == res.history["ndcg"].shape == (1, res.n_iter + 1)
    assert res.history["ndcg"][0, 0] == pytest.approx(raw[ok].mean(), abs=1e-12)


def test_unrestricted_weights_in_capped_simplex(solved):
    W = solved["unrestricted"].solution
    # the projection is exact; 1e-12 leaves room for the rounding of its threshold
    assert W.min() >= -1e-12
    assert W.sum(-1).max() <= 1 + 1e-12
    assert np.count_nonzero(W.sum(-1) > 0.05) > 0   # it did move


def test_single_has_one_expert_per_candidate(solved):
    W = solved["single"].solution
    assert np.all(np.count_nonzero(W, axis=-1) <= 1)
    assert W.min() >= 0 and W.max() <= 1
    assert np.count_nonzero(W) > 0


@pytest.mark.parametrize("space", sorted(RUNNERS))
def test_allowed_subset_is_respected(instance, space):
    allowed = np.zeros(10, dtype=bool)
    allowed[[0, 2, 7]] = True
    res = solve_surrogate(*instance, space=space, allowed=allowed, max_iter=15, lr=0.05)
    assert np.all(res.solution[..., [e - 1 for e in range(1, 10) if not allowed[e]]] == 0)
    raw_only = solve_surrogate(*instance, space=space, allowed=np.eye(10, dtype=bool)[0], max_iter=15)
    assert np.all(raw_only.solution == 0)
    # same ranking, different summation order: rounding only
    np.testing.assert_allclose(raw_only.value, raw_ndcg(*instance), rtol=0, atol=1e-12)


@pytest.mark.parametrize("space", sorted(RUNNERS))
def test_restarts_are_deterministic_and_never_worse(instance, solved, space):
    kw = dict(SOLVE, space=space, restarts=1)
    r1 = solve_surrogate(*instance, rng=123, **kw)
    r2 = solve_surrogate(*instance, rng=np.random.default_rng(123), **kw)
    np.testing.assert_array_equal(r1.solution, r2.solution)
    np.testing.assert_array_equal(r1.value, r2.value)
    # restart 0 is the Raw start of the plain run; the best over restarts cannot be worse
    ok = ~np.isnan(r1.value)
    assert np.all(r1.value[ok] >= solved[space].value[ok])
    np.testing.assert_array_equal(r1.history["ndcg"][0], solved[space].history["ndcg"][0])
    assert r1.history["ndcg"].shape[0] == 2


@pytest.mark.parametrize("space", sorted(RUNNERS))
def test_results_follow_their_samples_and_candidates(instance, solved, space):
    # samples reversed and padding moved to the end (valid candidates keep their order): each sample's
    # computation is the same, so its result must come back, exactly, at its new place
    G, a, y, mask = instance
    rev = torch.arange(len(y) - 1, -1, -1)
    cols = torch.sort((~mask[rev]).to(torch.int8), dim=1, stable=True).indices
    rows = rev[:, None]
    res = solve_surrogate(G[rows, cols], a[rows, cols], y[rows, cols], mask[rows, cols], space=space, **SOLVE)
    ref = solved[space]
    np.testing.assert_array_equal(res.value, ref.value[rev.numpy()])
    np.testing.assert_array_equal(res.solution, ref.solution[rows.numpy(), cols.numpy()])
    np.testing.assert_array_equal(res.scores, ref.scores[rows.numpy(), cols.numpy()])


def test_block_update_decreases_the_fixed_weight_loss():
    G, a, y, mask = realistic(6, c_lo=15, c_hi=25, k=5, seed=19)
    rng = np.random.default_rng(20)
    rho = torch.from_numpy(rng.uniform(0, 1, size=(6, mask.shape[1], 5)))
    choice = torch.from_numpy(rng.integers(0, 5, size=mask.shape))
    s_alt = _single_scores(_single_parts(G, a), rho)
    S = torch.gather(s_alt, 2, choice[..., None])[..., 0]
    pairs = _pairs(y, mask, 10)
    ranks, order = _ranks_order(S, mask)
    weights = _pair_weights(pairs, ranks, 10, True)
    before = _pair_loss(S, weights, pairs, 100.0)
    alt = _AltPairs(ranks, order, pairs, 10, True, 100.0)
    banned = ~mask[..., None].expand(-1, -1, 5)
    new, S_new, changed = _block_update(alt, s_alt, choice, S, before, weights, pairs, 100.0, banned, 50)
    after = _pair_loss(S_new, weights, pairs, 100.0)
    assert changed
    assert torch.all(after < before)
    torch.testing.assert_close(S_new, torch.gather(s_alt, 2, new[..., None])[..., 0], rtol=0, atol=0)
    # at the end no single candidate can lower the loss by switching (a coordinate-wise minimum)
    terms = alt.losses(s_alt, S_new)
    cur = torch.gather(terms, 2, new[..., None])[..., 0]
    gain = torch.where(mask, cur - terms.min(dim=2).values, torch.zeros_like(cur))
    assert float(gain.max()) <= 1e-12 * float(after.max())   # the module's own threshold


@pytest.mark.parametrize("block", [False, True])
def test_adam_step_never_exceeds_lr(block):
    # why _BETA2_BOUNDED_STEP equals _BETA1 (and not Adam's 0.999): equal decays make the
    # bias-corrected moments averages with the same weights, so |m_hat| <= sqrt(v_hat)
    # (Cauchy-Schwarz) and no step exceeds lr, per weight or, with block=True, in RMS over a
    # candidate's weights. Gradients that jump by 1e4 after 100 small steps (a new ranking)
    # and keep their sign: with beta2 = 0.999 the steps reach 2.3 lr.
    rng = np.random.default_rng(5)
    lr = 0.2
    adam = _Adam(torch.zeros(64, 9, dtype=torch.float64), block=block)
    worst = 0.0
    for t in range(300):
        scale = 1e-4 if t < 100 else 1.0
        g = torch.from_numpy(scale * (1.0 + 0.5 * rng.standard_normal((64, 9))))
        step = adam.step(g, lr)
        size = step.pow(2).mean(dim=-1).sqrt() if block else step.abs()
        worst = max(worst, float(size.max()))
    # the bound is reached (steady gradients give steps of lr), never passed beyond rounding
    assert lr * 0.9 <= worst <= lr * (1 + 1e-12)


def test_gamma_annealing_schedule(instance):
    res = solve_surrogate(*instance, gamma=10.0, gamma_final=160.0, max_iter=8)
    np.testing.assert_allclose(res.history["gamma"], 10.0 * 16.0 ** (np.arange(9) / 8), rtol=1e-15)
    assert res.status == "max_iter"


def _exact_bounds(G, a, y, mask, space):
    intervals = pytest.importorskip("solvers.intervals")
    exact = pytest.importorskip("solvers.topk")
    fn = intervals.hull_intervals if space == "unrestricted" else intervals.segment_intervals
    out = np.full(len(y), np.nan)
    for b in range(len(y)):
        m = mask[b].numpy()
        gain = y[b].numpy()[m]
        if ref_idcg(gain) > 0:
            iv = fn(G[b].numpy()[m], a[b].numpy()[m])
            out[b] = exact.solve_top_k(iv.lo, iv.hi, gain, k=10).value / ref_idcg(gain)
    return out


@pytest.mark.parametrize("space", sorted(RUNNERS))
def test_never_above_the_exact_bound(instance, solved, space):
    # the certified optimum over the score intervals bounds every reachable ranking; 1e-12: the two
    # NDCGs are sums of at most 10 terms <= 1 computed in different orders
    tiny = realistic(10, c_lo=3, c_hi=6, k=2, seed=17)
    res = solve_surrogate(*tiny, space=space, max_iter=60, lr=0.05, restarts=2, rng=0)
    for data, value in ((tiny, res.value), (instance, solved[space].value)):
        bound = _exact_bounds(*data, space)
        ok = ~np.isnan(bound)
        assert np.array_equal(ok, ~np.isnan(value))
        assert np.all(value[ok] <= bound[ok] + 1e-12)


@pytest.mark.parametrize("space", sorted(RUNNERS))
def test_degenerate_shapes(instance, space):
    G, a, y, mask = instance
    empty = solve_surrogate(G[:0], a[:0], y[:0], mask[:0], space=space, max_iter=3)
    assert empty.value.shape == (0,) and empty.solution.shape == (0, mask.shape[1], 9)
    none = solve_surrogate(G[:, :0], a[:, :0], y[:, :0], mask[:, :0], space=space, max_iter=3)
    assert np.all(np.isnan(none.value)) and none.solution.shape == (len(y), 0, 9)
    # K = 0 (Raw only): nothing to route, the value is Raw's
    raw = solve_surrogate(G[..., :1, :1], a[..., :1], y, mask, space=space, max_iter=3)
    assert raw.solution.shape == mask.shape + (0,)
    np.testing.assert_allclose(raw.value, raw_ndcg(G, a, y, mask), rtol=0, atol=1e-12)


def test_solver_input_validation(instance):
    G, a, y, mask = instance
    with pytest.raises(ValueError, match=re.escape("`space` must be one of ['single', 'unrestricted']; found 'soft'")):
        solve_surrogate(G, a, y, mask, space="soft")
    b, c = mask.shape
    msg = f"`G` must have shape {(b, c, 10, 10)} (from `a`); found {(b, c, 9, 9)}"
    with pytest.raises(ValueError, match=re.escape(msg)):
        solve_surrogate(G[..., 1:, 1:], a, y, mask)
    with pytest.raises(ValueError, match=re.escape("`allowed[0]` (Raw) must be True; found False")):
        solve_surrogate(G, a, y, mask, allowed=np.arange(10) > 0)
    with pytest.raises(ValueError, match=re.escape("`max_iter` must be >= 0; found -1")):
        solve_surrogate(G, a, y, mask, max_iter=-1)
    bad = a.clone()
    bad[4, torch.nonzero(mask[4])[0, 0], 2] = math.nan
    with pytest.raises(ValueError, match=re.escape("`a` must be finite on valid candidates; found a non-finite entry in row 4")):
        solve_surrogate(G, bad, y, mask)
