"""Issue 12 §2: the faster surrogate kernel gives the numbers of the plain one, bit for bit.

Each fast piece of :mod:`solvers.surrogate` is checked against the plain
computation it replaced (written out here as it was) and, where the numbers
allow it, against an independent loop, on hostile inputs: exact ties of
gains and scores, duplicate candidates, samples without pairs, padding
interleaved, gains whose differences underflow, rows exactly on the cap of
the simplex, signed zeros. Then the whole solver with every plain piece put
back (monkeypatched) must return the same bytes as the fast one.
``bits`` compares bytes, so a difference in the last bit, a NaN payload or
the sign of a zero fails.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from solvers.dcg import discount_torch
from solvers.projections import project_capped_simplex_torch
from solvers.surrogate import RUNNERS, solve_surrogate
from solvers.surrogate import iterate, single, unrestricted
from solvers.surrogate.iterate import _Adam, _Tracker
from solvers.surrogate.loss import _pair_loss_grad, _pair_weights, _pairs, _ranks_order, _true_ndcg
from solvers.surrogate.single import _AltPairs, _single_parts, _single_scores
from solvers.surrogate.unrestricted import _project

from tests.test_surrogate import random_iou, random_scores, realistic


def bits(a, b) -> bool:
    a = a.numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    b = b.numpy() if isinstance(b, torch.Tensor) else np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def hostile_gains(b=7, c=23, seed=0):
    """Gains with ties, an all-zero sample, an all-equal one, tiny differences, one-candidate samples."""
    y, mask = random_iou((b, c), seed=seed)
    y = y.clone()
    y[1] = 0.0                       # no pair
    y[2] = 0.25                      # all equal: no pair
    y[3, :] = 0.0
    y[3, [0, 5, 9]] = torch.tensor([1e-310, 2e-310, 0.7], dtype=torch.float64)   # subnormal gaps
    mask = mask.clone()
    mask[4] = False
    mask[4, 3] = True                # one candidate
    mask[5, :12] = True              # more than k valid
    return y, mask


# --------------------------------------------------------------------------
# truncated pair weights on the winner layout
# --------------------------------------------------------------------------


def _flat(pairs):
    return dataclasses.replace(pairs, win_ok=None)


@pytest.mark.parametrize("k", [1, 3, 10, 40])
@pytest.mark.parametrize("levels", [None, 2])
def test_truncated_weights_are_the_flat_lists_bit_for_bit(k, levels):
    y, mask = hostile_gains(seed=k)
    s = random_scores(y.shape, seed=100 + k, levels=levels)   # levels: many exact score ties
    s[6, 4:8] = s[6, 3]
    pairs = _pairs(y, mask, k)
    ranks, _ = _ranks_order(s, mask)
    fast = _pair_weights(pairs, ranks, k, True)
    plain = _pair_weights(_flat(pairs), ranks, k, True)
    for name in ("row", "hi", "lo", "w"):
        assert bits(getattr(fast, name), getattr(plain, name)), name
    # and the same with the discounts handed in (as _evaluate does)
    given = _pair_weights(pairs, ranks, k, True, d=discount_torch(ranks))
    assert bits(given.w, fast.w) and bits(given.lo, fast.lo)


def test_truncated_weights_equal_a_plain_loop_exactly():
    # the loop uses the module's own discounts (torch's log2), then the same product and quotient in
    # Python doubles: the weights must agree to the bit, in the flat list's order (sample, i, j)
    k = 4
    y, mask = hostile_gains(seed=3)
    s = random_scores(y.shape, seed=4, levels=3)
    pairs = _pairs(y, mask, k)
    ranks, _ = _ranks_order(s, mask)
    got = _pair_weights(pairs, ranks, k, True)
    d = discount_torch(ranks).numpy()
    r = ranks.numpy()
    yy, mm = y.numpy(), mask.numpy()
    want = []
    for b in range(yy.shape[0]):
        g = np.where(mm[b], yy[b], 0.0)
        top = sorted(g[mm[b]], reverse=True)[:k]
        idcg = float((torch.tensor(top, dtype=torch.float64) * discount_torch(torch.arange(len(top)))).sum()) \
            if top else 0.0
        idcg = idcg if idcg > 0 else 1.0
        for i in range(yy.shape[1]):
            for j in range(yy.shape[1]):
                if mm[b, i] and mm[b, j] and g[i] > g[j] and min(r[b, i], r[b, j]) < k:
                    w = (float(g[i]) - float(g[j])) * abs(float(d[b, i]) - float(d[b, j])) / idcg
                    if w > 0:
                        want.append((b, i, j, w))
    c = yy.shape[1]
    assert [(int(h) // c, int(h) % c, int(lo) % c) for h, lo in zip(got.hi, got.lo)] == [t[:3] for t in want]
    assert got.w.tolist() == [t[3] for t in want]
    assert got.row.tolist() == [t[0] for t in want]
    assert any(t[0] == 3 for t in want)   # the subnormal-gap sample is there ...
    assert not any(t[0] in (1, 2, 4) for t in want)   # ... the pairless ones are not


def test_empty_and_pairless_batches():
    y = torch.zeros(3, 5, dtype=torch.float64)
    mask = torch.ones(3, 5, dtype=torch.bool)
    pairs = _pairs(y, mask, 10)
    ranks, _ = _ranks_order(random_scores((3, 5), seed=1), mask)
    w = _pair_weights(pairs, ranks, 10, True)
    assert w.w.numel() == 0 and w.hi.dtype == torch.int64
    pairs0 = _pairs(torch.zeros(2, 0, dtype=torch.float64), torch.zeros(2, 0, dtype=torch.bool), 10)
    w0 = _pair_weights(pairs0, torch.zeros(2, 0, dtype=torch.int64), 10, True)
    assert w0.w.numel() == 0


def test_discounts_of_the_matrix_are_those_of_the_flat_ranks():
    # _evaluate computes the discounts once on [B, C] for the NDCG and the weights (which used the
    # flattened ranks): the same numbers whatever the length's remainder in the vector loop
    for b, c in ((1, 1), (3, 7), (5, 13), (256, 84), (17, 83)):
        r = torch.stack([torch.randperm(c, generator=torch.Generator().manual_seed(i)) for i in range(b)])
        assert bits(discount_torch(r).reshape(-1), discount_torch(r.reshape(-1)))


# --------------------------------------------------------------------------
# projection on the rows over the cap
# --------------------------------------------------------------------------


def test_projection_of_the_rows_over_the_cap_is_the_full_projection_bit_for_bit():
    rng = np.random.default_rng(5)
    x = rng.normal(0.1, 0.6, size=(40, 23, 9))
    x[0] = 0.0
    x[1] = -0.0                               # signed zeros
    x[2, :, :] = 1.0 / 9.0                    # on the cap (sum 1 up to rounding)
    x[3, :, :4] = 0.25                        # exactly on the cap
    x[3, :, 4:] = -0.5
    x[4] = np.round(x[4] * 2) / 2             # ties within rows
    x[5] *= 1e-300                            # tiny
    x[6] *= 1e12                              # huge
    x[7, :, 0] = 3.0                          # far over
    xt = torch.from_numpy(x)
    assert bits(_project(xt), project_capped_simplex_torch(xt))
    for m in (0, 1, 7, 8, 9):                 # any width of the rows
        assert bits(_project(xt[..., :m].contiguous()), project_capped_simplex_torch(xt[..., :m].contiguous()))
    under = torch.from_numpy(np.abs(x[:2]) * 0.01)  # no row over the cap: the clipping alone
    assert bits(_project(under), project_capped_simplex_torch(under))


def test_projection_is_the_numpy_reference():
    from solvers.projections import project_capped_simplex

    x = np.random.default_rng(6).normal(0.2, 0.7, size=(300, 9))
    np.testing.assert_allclose(_project(torch.from_numpy(x)).numpy(), project_capped_simplex(x), rtol=0, atol=1e-15)


# --------------------------------------------------------------------------
# the alternatives' losses: one flat index_add_ instead of one per pair
# --------------------------------------------------------------------------


def _losses_plain(alt, s_alt, scores):
    """The row-wise index_add_ the flat one replaced (as it was)."""
    sp = torch.nn.functional.softplus
    b, c, kk = s_alt.shape
    w, g = alt.w, alt.gamma
    s = scores.reshape(-1)
    sa = s_alt.reshape(b * c, kk)
    ww = w.w[:, None]
    t_hi = sp(-g * (sa[w.hi] - s[w.lo][:, None])) * ww
    t_lo = sp(-g * (s[w.hi][:, None] - sa[w.lo])) * ww
    out = s_alt.new_zeros(b * c, kk).index_add_(0, w.hi, t_hi).index_add_(0, w.lo, t_lo)
    return out.reshape(b, c, kk)


@pytest.mark.parametrize("truncate", [True, False])
def test_alternative_losses_flat_index_add_bit_for_bit(truncate):
    G, a, y, mask = realistic(9, c_lo=5, c_hi=26, k=6, seed=31)
    rng = np.random.default_rng(32)
    rho = torch.from_numpy(rng.uniform(0, 1, size=mask.shape + (6,)))
    rho[0] = 0.0                              # all at Raw: every alternative ties
    s_alt = _single_scores(_single_parts(G, a), rho)
    S = s_alt[..., 0].clone()
    pairs = _pairs(y, mask, 10)
    ranks, order = _ranks_order(S, mask)
    alt = _AltPairs(ranks, order, pairs, 10, truncate, 300.0)
    assert alt.w.hi.numel() > 0
    fast = alt.losses(s_alt, S)
    assert bits(fast, _losses_plain(alt, s_alt, S))
    assert bits(alt.losses(s_alt, S), fast)   # the cached flat indices give the same again
    # an independent loop over the pairs (rounding of softplus and of the order of the sums only)
    sp = lambda x: x if x > 20 else math.log1p(math.exp(x))   # torch's softplus (threshold 20)
    want = np.zeros(s_alt.shape)
    c = mask.shape[1]
    sa, s = s_alt.numpy(), S.numpy()
    for h, lo, w in zip(alt.w.hi.tolist(), alt.w.lo.tolist(), alt.w.w.tolist()):
        bh, ih, jl = h // c, h % c, lo % c
        for e in range(6):
            want[bh, ih, e] += w * sp(-300.0 * (sa[bh, ih, e] - s[bh, jl]))
            want[bh, jl, e] += w * sp(-300.0 * (s[bh, ih] - sa[bh, jl, e]))
    np.testing.assert_allclose(fast.numpy(), want, rtol=1e-12, atol=1e-300)


# --------------------------------------------------------------------------
# the tracker's in-place update and Adam's in-place step
# --------------------------------------------------------------------------


class _TrackerPlain:
    def __init__(self, b, c, kk, device):
        self.value = torch.full((b,), -math.inf, dtype=torch.float64)
        self.W = torch.zeros(b, c, kk, dtype=torch.float64)
        self.S = torch.zeros(b, c, dtype=torch.float64)

    def update(self, ndcg, W, S):
        if callable(W):
            W = W(torch.arange(ndcg.shape[0]))
        better = ndcg > self.value
        if bool(better.any()):
            self.value = torch.where(better, ndcg, self.value)
            self.W = torch.where(better[:, None, None], W, self.W)
            self.S = torch.where(better[:, None], S, self.S)


def test_tracker_in_place_update_is_the_where_update():
    rng = np.random.default_rng(7)
    fast, plain = _Tracker(6, 5, 3, "cpu"), _TrackerPlain(6, 5, 3, "cpu")
    for t in range(30):
        ndcg = torch.from_numpy(np.round(rng.uniform(0, 1, 6), 1))   # ties: strict improvement only
        ndcg[0] = math.nan                                            # unscored
        W = torch.from_numpy(rng.normal(size=(6, 5, 3)))
        W[1] = -0.0
        S = torch.from_numpy(rng.normal(size=(6, 5)))
        arg = (lambda idx, W=W: W[idx]) if t % 2 else W             # both forms of W
        fast.update(ndcg, arg, S)
        plain.update(ndcg, W, S)
        assert bits(fast.value, plain.value) and bits(fast.W, plain.W) and bits(fast.S, plain.S)


def _adam_plain(adam, grad, lr):
    adam.t += 1
    adam.m.mul_(iterate._BETA1).add_(grad, alpha=1 - iterate._BETA1)
    sq = (grad * grad).mean(dim=-1, keepdim=True) if adam.block else grad * grad
    adam.v.mul_(iterate._BETA2_BOUNDED_STEP).add_(sq, alpha=1 - iterate._BETA2_BOUNDED_STEP)
    mhat = adam.m / (1 - iterate._BETA1 ** adam.t)
    vhat = adam.v / (1 - iterate._BETA2_BOUNDED_STEP ** adam.t)
    return lr * mhat / (torch.sqrt(vhat) + iterate._ADAM_EPS)


@pytest.mark.parametrize("block", [False, True])
def test_adam_in_place_step_is_the_formula(block):
    rng = np.random.default_rng(8)
    like = torch.zeros(4, 7, 9, dtype=torch.float64)
    fast, plain = _Adam(like, block=block), _Adam(like, block=block)
    for t in range(25):
        g = torch.from_numpy(rng.normal(size=like.shape) * 10.0 ** rng.integers(-8, 3))
        g[0] = 0.0 if t % 3 else -0.0
        assert bits(fast.step(g, 0.2), _adam_plain(plain, g, 0.2))
        assert bits(fast.m, plain.m) and bits(fast.v, plain.v)


# --------------------------------------------------------------------------
# the whole solver with every plain piece put back
# --------------------------------------------------------------------------


def _evaluate_plain(S, pairs, tracker, W, gamma, hist, opts, need_loss=False):   # the loss always, as before
    ranks, order = _ranks_order(S, pairs.mask)
    ndcg = _true_ndcg(ranks, pairs.gains, pairs.mask, pairs.idcg, opts.k)
    tracker.update(ndcg, W, S)
    weights = _pair_weights(_flat(pairs), ranks, opts.k, opts.truncate)
    loss, gS = _pair_loss_grad(S, weights, pairs, gamma)
    scored = pairs.idcg > 0
    hist[0].append(iterate._masked_sum(loss, scored))
    hist[1].append(iterate._masked_sum(ndcg, scored))
    return ranks, order, weights, loss, gS


def _hostile_instance():
    G, a, y, mask = realistic(9, c_lo=1, c_hi=24, seed=41)
    y[3] = 0.0                                   # unscored
    G[5, 2], a[5, 2], mask[5, 2] = G[5, 1], a[5, 1], True   # a duplicate candidate: exact score ties
    y[5, 2] = y[5, 1]
    y[7] = torch.where(mask[7], torch.full_like(y[7], 0.5), y[7])   # all-equal gains
    return G, a, y, mask


_CASES = [(space, extra, 1) for space in sorted(RUNNERS)
          for extra in ({}, {"restarts": 1, "truncate": False}, {"vertex_starts": True, "k": 3},
                        {"gamma": 50.0, "gamma_final": 2000.0, "batch_size": 4})]
_CASES += [(space, {}, 2) for space in sorted(RUNNERS)]


@pytest.mark.parametrize("space,extra,threads", _CASES)
def test_fast_solver_is_the_plain_solver_bit_for_bit(monkeypatch, space, extra, threads):
    # one thread (as the CLI runs it: every fast path on) and two (the incremental rounds off)
    inst = _hostile_instance()
    kw = dict(space=space, max_iter=16, rng=5, **extra)
    monkeypatch.setattr(torch, "get_num_threads", torch.get_num_threads)   # restored below
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        fast = solve_surrogate(*inst, **kw)
        no_loss = solve_surrogate(*inst, track_loss=False, **kw)
    finally:
        torch.set_num_threads(old_threads)
    assert bits(no_loss.solution, fast.solution) and bits(no_loss.value, fast.value)
    assert np.all(np.isnan(no_loss.history["loss"])) and bits(no_loss.history["ndcg"], fast.history["ndcg"])
    with monkeypatch.context() as mp:
        mp.setattr(unrestricted, "_project", project_capped_simplex_torch)
        mp.setattr(unrestricted, "_evaluate", _evaluate_plain)
        mp.setattr(single, "_evaluate", _evaluate_plain)
        mp.setattr(single._AltPairs, "losses", _losses_plain)
        mp.setattr(iterate._Adam, "step", lambda self, grad, lr: _adam_plain(self, grad, lr))
        import solvers.surrogate.driver as driver
        mp.setattr(driver, "_Tracker", _TrackerPlain)
        plain = solve_surrogate(*inst, **kw)
    assert bits(fast.value, plain.value)
    assert bits(fast.solution, plain.solution)
    assert bits(fast.scores, plain.scores)
    for key in ("loss", "ndcg", "gamma"):
        assert bits(fast.history[key], plain.history[key]), key
    assert fast.n_iter == plain.n_iter and fast.status == plain.status
    assert np.nanmean(fast.value) > 0   # it solved something


# --------------------------------------------------------------------------
# softplus of some rows with the whole array's numbers; incremental rounds
# --------------------------------------------------------------------------


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_softplus_rows_are_the_whole_arrays_bits(one_thread):
    from solvers.surrogate import _rows

    if not _rows.rows_supported(torch.zeros(3, 2, dtype=torch.float64)):
        pytest.skip("this torch build's softplus does not follow the model: the incremental rounds are off "
                    "(the numbers come from the full computation)")
    rng = np.random.default_rng(9)
    for n_rows, k in ((1, 1), (7, 9), (9001, 9), (1003, 1), (64, 8), (13, 3)):
        x = torch.from_numpy(rng.normal(0.0, 15.0, size=(n_rows, k)))
        x[0, 0] = 30.0                   # above softplus's threshold: the identity
        x[-1, -1] = -800.0               # exp underflows
        full = torch.nn.functional.softplus(x)
        for rows in (torch.arange(n_rows), torch.tensor([n_rows - 1]), torch.tensor([0]),
                     torch.from_numpy(np.flatnonzero(rng.random(n_rows) < 0.3)), torch.zeros(0, dtype=torch.int64)):
            got = _rows.softplus_rows(x.index_select(0, rows), rows, n_rows)
            assert bits(got, full.index_select(0, rows)), (n_rows, k, rows.numel())
    # the naive subset is not the same (why the module exists): a subset's own remainder takes the
    # scalar path where the whole array took the vector one, and somewhere the two differ
    x = torch.from_numpy(rng.normal(0.0, 15.0, size=(4001, 9)))
    full = torch.nn.functional.softplus(x)
    differ = 0
    for _ in range(200):
        rows = torch.from_numpy(np.sort(rng.choice(4000, size=int(rng.integers(1, 50)), replace=False)))
        differ += int((torch.nn.functional.softplus(x.index_select(0, rows)) != full.index_select(0, rows)).sum())
    assert differ > 0


def test_softplus_rows_not_claimed_with_two_threads():
    from solvers.surrogate import _rows

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert not _rows.rows_supported(torch.zeros(2, 2, dtype=torch.float64))
    finally:
        torch.set_num_threads(threads)
    assert not _rows.rows_supported(torch.zeros(2, 2, dtype=torch.float32))


@pytest.mark.parametrize("truncate", [True, False])
def test_incremental_rounds_give_the_full_losses(one_thread, truncate):
    G, a, y, mask = realistic(20, c_lo=5, c_hi=40, k=6, seed=51)
    rng = np.random.default_rng(52)
    rho = torch.from_numpy(rng.uniform(0, 1, size=mask.shape + (6,)))
    s_alt = _single_scores(_single_parts(G, a), rho)
    choice = torch.from_numpy(rng.integers(0, 6, size=mask.shape))
    pairs = _pairs(y, mask, 10)
    S = torch.gather(s_alt, 2, choice[..., None])[..., 0]
    ranks, order = _ranks_order(S, mask)
    alt = _AltPairs(ranks, order, pairs, 10, truncate, 400.0)
    alt.losses(s_alt, S)
    for t in range(6):
        # move a few candidates (winners and losers), sometimes none, sometimes one to -0.0 from 0.0
        n_move = [0, 1, 3, 10, 50, 200][t]
        flat = choice.reshape(-1).clone()
        where = rng.choice(flat.numel(), size=n_move, replace=False)
        flat[where] = torch.from_numpy(rng.integers(0, 6, size=n_move))
        choice = flat.reshape(choice.shape)
        S = torch.gather(s_alt, 2, choice[..., None])[..., 0]
        inc = alt.losses(s_alt, S)
        fresh = _AltPairs(ranks, order, pairs, 10, truncate, 400.0, weights=alt.w).losses(s_alt, S)
        assert bits(inc, fresh), t
        assert bits(inc, _losses_plain(alt, s_alt, S)), t
    # s_alt changed in place: no stale terms
    s_alt.mul_(1.01)
    assert bits(alt.losses(s_alt, S), _losses_plain(alt, s_alt, S))


# --------------------------------------------------------------------------
# the benchmark's before/after check
# --------------------------------------------------------------------------


def test_benchmark_bitwise_check_finds_one_bit_and_names_the_sample():
    from benchmarks.surrogate_speed import _first_difference

    rng = np.random.default_rng(11)
    off = np.array([0, 3, 3, 7, 12])
    base = {"weights": rng.random((12, 4)), "scores": rng.random(12), "ndcg": rng.random(4), "pair_offsets": off}
    base["ndcg"][1] = np.nan
    same = {k: v.copy() for k, v in base.items()}
    assert _first_difference(base, same) is None
    w = base["weights"].copy()
    w.view(np.uint64)[8, 2] ^= np.uint64(1)          # the last bit of a weight of sample 3 (rows 7-11)
    assert _first_difference(base, dict(same, weights=w)) == ("weights", 3)
    # the sign of a zero, in row 3: the first row of sample 2 (sample 1 has no rows)
    z = dict(base, scores=np.where(np.arange(12) == 3, 0.0, base["scores"]))
    assert _first_difference(z, dict(z, scores=np.where(np.arange(12) == 3, -0.0, z["scores"]))) == ("scores", 2)
    n = base["ndcg"].copy()
    n.view(np.uint64)[1] ^= np.uint64(1)             # another NaN payload
    assert np.isnan(n[1]) and _first_difference(base, dict(same, ndcg=n)) == ("ndcg", 1)


def test_benchmark_against_a_revision_runs_both_trees(tmp_path):
    import subprocess

    from benchmarks.surrogate_speed import ROOT, _against, _commit
    from tests.cachegen import build_arrays, write_h5_cache

    if subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    arrays = build_arrays(np.random.default_rng(3), n_images=3, counts=[5, 9, 14], K=3, dim=16, split=False)
    path = write_h5_cache(tmp_path / "cache.h5", arrays)
    runs = _against(_commit("HEAD"), path, np.arange(3), ["single"], 0, "tiny")
    assert len(runs) == 1 and runs[0]["same_bits"] and runs[0]["seconds_before"] > 0
    # with a preset's options passed explicitly (as --against-surrogate paper does; gamma_final None in JSON)
    from solvers.surrogate import SURROGATE_PRESETS, TUNABLE

    paper = {name: getattr(SURROGATE_PRESETS["paper"], name) for name in TUNABLE}
    assert paper["gamma_final"] is None
    runs = _against(_commit("HEAD"), path, np.arange(3), ["unrestricted"], 0, "tiny", paper)
    assert len(runs) == 1 and runs[0]["same_bits"]
    with pytest.raises(SystemExit, match="not a git revision"):
        _commit("no-such-revision-xyz")
