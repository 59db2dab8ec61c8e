"""Issue 12 §2: the faster exact solve gives the numbers of the plain code, bit for bit.

Each fast path is checked against the plain computation it replaced, written
out here (the whole-batch fixed-order Gram product, the per-sample
``separation_targets``, the whole-batch bisection, per-row NNLS solves), on
hostile inputs: exact ties, zeros and signed zeros, one-candidate samples,
block boundaries. ``bits`` compares bytes, so a difference in the last bit,
a NaN payload or the sign of a zero fails.
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from qmsr_oracle.cli import main
from qmsr_oracle.oracle import solve_space, solve_spaces
from qmsr_oracle.spaces import parse_space
from solvers import intervals as iv
from solvers.intervals import nnls_gram_batch
from solvers.intervals._rows import _BLOCK, _bilinear
from solvers.realise import hit_points, hit_scores
from solvers.topk import separation_targets
from solvers.topk.separation_batch import separation_batch


def bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _bilinear_plain(G, x, y):
    """The whole-batch loop the blocked kernel replaced (strided columns, same order)."""
    n = x.shape[-1]
    out = np.zeros(x.shape[0])
    for i in range(n):
        inner = G[:, i, 0] * x[:, 0]
        for j in range(1, n):
            inner = inner + G[:, i, j] * x[:, j]
        out = out + y[:, i] * inner
    return out


def test_blocked_bilinear_is_the_plain_loop_bit_for_bit_across_block_edges():
    rng = np.random.default_rng(0)
    N = 2 * _BLOCK + 17
    G = rng.standard_normal((N, 4, 4))
    x = rng.standard_normal((N, 4))
    x[::5] = 0.0  # zeros and signed zeros in the sums
    x[1::7, 2] = -0.0
    y = rng.standard_normal((N, 4))
    assert bits(_bilinear(G, x, y), _bilinear_plain(G, x, y))
    assert bits(_bilinear(G, x, x), _bilinear_plain(G, x, x))
    # a broadcast G (stride 0 over rows), as score_of passes it for one Gram
    Gb = np.broadcast_to(G[0], (N, 4, 4))
    assert bits(_bilinear(Gb, x, y), _bilinear_plain(Gb, x, y))
    assert _bilinear(G[:0], x[:0], y[:0]).shape == (0,)


def test_matvec_rows_do_not_depend_on_the_batch():
    # the NNLS's working set computes G @ lam on a superset of the active rows
    from solvers.intervals._rows import _matvec

    rng = np.random.default_rng(1)
    G = rng.standard_normal((5000, 10, 10))
    lam = rng.standard_normal((5000, 10)) * (rng.random((5000, 10)) < 0.5)
    full = _matvec(G, lam)
    plain = np.zeros((5000, 10))  # left to right over j, as the compiled kernel sums
    for i in range(10):
        acc = G[:, i, 0] * lam[:, 0]
        for j in range(1, 10):
            acc = acc + G[:, i, j] * lam[:, j]
        plain[:, i] = acc
    assert bits(full, plain)
    for _ in range(5):
        idx = np.sort(rng.choice(5000, int(rng.integers(1, 5000)), replace=False))
        assert bits(_matvec(G[idx], lam[idx]), full[idx])


def _grams(rng, N, n, dup=True):
    V = rng.standard_normal((N, 6, n))
    if dup:
        V[::3, :, 2] = V[::3, :, 1]  # duplicate features (dependent columns)
        V[1::4, :, 3] = -V[1::4, :, 0]  # an expert equal to -Raw
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    t = rng.standard_normal((N, 6))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.einsum("nki,nkj->nij", V, V), np.einsum("nki,nk->ni", V, t)


def test_nnls_batch_rows_equal_their_solves_alone():
    # rows finish at different iterations: the working set shrinks and is compacted
    rng = np.random.default_rng(2)
    G, b = _grams(rng, 300, 6)
    res = nnls_gram_batch(G, b)
    for r in range(0, 300, 7):
        one = nnls_gram_batch(G[r:r + 1], b[r:r + 1])
        assert bits(one.solution[0], res.solution[r]) and one.status[0] == res.status[r]
        assert bits(one.value[0], res.value[r])


def _hit_plain(G, a, lam_from, lam_to, target, max_iter=200, tol=1e-13):
    """The whole-batch bisection (every row in every iteration) that the live-row loop replaced."""
    from solvers.intervals._rows import _dot, _quad, _score

    N = a.shape[0]
    n0, n1 = _dot(a, lam_from), _dot(a, lam_to)
    q00, q01, q11 = _quad(G, lam_from), _bilinear(G, lam_from, lam_to), _quad(G, lam_to)
    s_from, s_to = _score(G, a, lam_from), _score(G, a, lam_to)
    t = np.zeros(N)
    at_from = np.abs(s_from - target) <= tol
    at_to = ~at_from & (np.abs(s_to - target) <= tol)
    t[at_to] = 1.0
    rows = np.flatnonzero(~(at_from | at_to))
    sign = np.where(s_to[rows] >= s_from[rows], 1.0, -1.0)
    tg, r0, r1, p00, p01, p11 = target[rows], n0[rows], n1[rows], q00[rows], q01[rows], q11[rows]
    t_lo, t_hi = np.zeros(rows.size), np.ones(rows.size)
    best_t = np.where(np.abs(s_from[rows] - tg) <= np.abs(s_to[rows] - tg), 0.0, 1.0)
    best_err = np.minimum(np.abs(s_from[rows] - tg), np.abs(s_to[rows] - tg))
    live = np.ones(rows.size, dtype=bool)
    for _ in range(max_iter):
        if not live.any():
            break
        mid = 0.5 * (t_lo + t_hi)
        collapsed = (mid <= t_lo) | (mid >= t_hi)
        quad = p00 * (1.0 - mid) ** 2 + 2.0 * p01 * mid * (1.0 - mid) + p11 * mid**2
        with np.errstate(divide="ignore", invalid="ignore"):
            score = ((1.0 - mid) * r0 + mid * r1) / np.sqrt(quad)
        score = np.where(quad > 0, score, np.nan)
        g = sign * (score - tg)
        err = np.abs(score - tg)
        closer = live & (err < best_err)
        best_t = np.where(closer, mid, best_t)
        best_err = np.where(closer, err, best_err)
        up = live & (g >= 0)
        t_hi = np.where(up, mid, t_hi)
        t_lo = np.where(live & ~up, mid, t_lo)
        live &= ~((err <= tol) | collapsed)
    t[rows] = best_t
    return t


def test_live_row_bisection_is_the_whole_batch_bisection():
    rng = np.random.default_rng(3)
    G, a = _grams(rng, 400, 5, dup=False)
    res = iv.hull_intervals(G, a)
    lam0 = np.zeros((400, 5))
    lam0[:, 0] = 1.0
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    u = rng.random(400)
    target = raw + u * (res.hi - raw)
    target[::9] = raw[::9]  # endpoints
    target[1::9] = res.hi[1::9]
    for max_iter in (200, 3):  # also rows stopped at the limit
        got = hit_scores(G, a, lam0, res.lam_hi, target, max_iter=max_iter)
        assert bits(got.t, _hit_plain(G, a, lam0, res.lam_hi, target, max_iter=max_iter))
        assert bits(hit_points(G, a, lam0, res.lam_hi, target, max_iter=max_iter), got.solution)
    with pytest.raises(ValueError, match="between the endpoint scores; row 4"):
        bad = target.copy()
        bad[4] = res.hi[4] + 1e-6
        hit_points(G, a, lam0, res.lam_hi, bad)


def _boxes(rng, n_samples, grid):
    """Ragged boxes on a coarse grid (exact ties, zeros), their lists and preferred scores."""
    counts = rng.integers(1, 16, size=n_samples)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n = int(offsets[-1])
    lo = np.round(rng.uniform(-1, 1, n) * grid) / grid
    lo[rng.random(n) < 0.03] = -0.0  # signed zeros
    hi = lo + np.round(rng.uniform(0, 0.6, n) * grid) / grid
    pref = np.clip(np.round(rng.uniform(-1, 1, n) * grid) / grid, lo, hi)
    orders, oo = [], [0]
    for s in range(n_samples):
        r0, r1 = offsets[s], offsets[s + 1]
        t = rng.uniform(lo[r0:r1], hi[r0:r1])  # a score vector in the box: its ranking is reachable
        if rng.random() < 0.3:
            t = np.where(rng.random(r1 - r0) < 0.5, lo[r0:r1], hi[r0:r1])  # ends: tight pairs
        m = min(10, r1 - r0)
        orders.append(np.lexsort((np.arange(r1 - r0), -t))[:m])
        oo.append(oo[-1] + m)
    return lo, hi, pref, offsets, np.concatenate(orders).astype(np.int64), np.array(oo, dtype=np.int64)


@pytest.mark.parametrize("grid", [1e6, 20.0, 4.0])
def test_batched_separation_equals_the_per_sample_function(grid):
    rng = np.random.default_rng(int(grid))
    lo, hi, pref, offsets, order, oo = _boxes(rng, 400, grid)
    samples = np.arange(400)[::-1].copy()  # any order of samples
    done, targets, margin = separation_batch(lo, hi, pref, offsets, order, oo, samples, k=10)
    n_forced = 0
    for i, s in enumerate(samples):
        r0, r1 = offsets[s], offsets[s + 1]
        a = order[oo[s]:oo[s + 1]]
        try:
            ref = separation_targets(lo[r0:r1], hi[r0:r1], a, preferred=pref[r0:r1], k=10)
        except ValueError:
            assert not done[i]  # an unreachable list is left to the function that explains it
            continue
        n_forced += ref.n_forced > 0
        if ref.n_forced:
            assert not done[i]  # forced steps: per-sample code
        if done[i]:
            assert bits(targets[r0:r1], ref.solution) and bits(margin[i], np.float64(ref.max_margin))
        else:
            assert bits(targets[r0:r1], pref[r0:r1])  # untouched
    assert done.sum() > 50  # the fast path is taken
    if grid < 100:
        assert n_forced > 10 and (~done).sum() > 10  # and ties reach the per-sample code


def test_batched_separation_on_empty_and_one_candidate_samples():
    lo = np.array([0.1, 0.2, 0.5])
    hi = np.array([0.3, 0.4, 0.9])
    offsets = np.array([0, 0, 1, 3])
    order = np.array([0, 1, 0])
    oo = np.array([0, 0, 1, 3])
    done, t, margin = separation_batch(lo, hi, lo.copy(), offsets, order, oo, np.array([0, 1, 2]), k=10)
    assert done.tolist() == [False, True, True]
    ref = separation_targets(lo[1:], hi[1:], [1, 0], preferred=lo[1:], k=10)
    assert bits(t[1:], ref.solution) and margin[2] == ref.max_margin
    assert t[0] == lo[0] and margin[1] == np.inf  # one candidate: nothing to separate


@pytest.fixture(scope="module")
def tiny_stats():
    from qmsr_oracle.synth import synth_stats

    return synth_stats("tiny", seed=0)


def test_solve_spaces_equals_solve_space_per_space(tiny_stats):
    names = ["single", "unrestricted", "raw", "uniform"]
    spaces = [parse_space(n, tiny_stats.experts) for n in names]
    runs = solve_spaces(tiny_stats, spaces, split="all")
    assert [r.space.name for r in runs] == names
    for space, run in zip(spaces, runs):
        alone = solve_space(tiny_stats, space, split="all")
        for f in ("weights", "scores", "ndcg", "bound", "margin", "certified", "samples", "pair_offsets"):
            a, b = getattr(alone, f), getattr(run, f)
            assert (a is None and b is None) or bits(a, b), (space.name, f)
        assert run.status == alone.status and run.summary.metrics == alone.summary.metrics


def _solve(capsys, *argv):
    code = main(["solve", *argv, "--quiet"])
    out = capsys.readouterr()
    return code, out.out, out.err


def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, d: out.__setitem__(n, d[()]) if isinstance(d, h5py.Dataset) else None)
        out["attrs"] = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in f.attrs.items()}
    return out


def _same_files(p, q):
    a, b = _datasets(p), _datasets(q)
    assert a["attrs"] == b["attrs"]
    assert set(a) == set(b) and all(bits(a[n], b[n]) for n in a if n != "attrs")


def test_cli_several_spaces_write_the_single_space_files(capsys, tmp_path, small_cache):
    path, _ = small_cache
    for sp in ("single", "unrestricted", "fixed:E1"):
        code, _, err = _solve(capsys, "--cache", str(path), "--space", sp, "--split", "all",
                              "--out", str(tmp_path / f"one-{sp}.h5"))
        assert code == 0, err
    folder = tmp_path / "both"
    folder.mkdir()
    code, out, err = _solve(capsys, "--cache", str(path), "--space", "single,unrestricted,fixed:E1", "--split", "all",
                            "--out", str(folder))
    assert code == 0, err
    assert sorted(p.name for p in folder.iterdir()) == ["targets-fixed-E1.h5", "targets-single.h5",
                                                       "targets-unrestricted.h5"]
    assert out.count("targets written to") == 3 and out.count("solved in") == 1
    for sp in ("single", "unrestricted", "fixed:E1"):
        _same_files(tmp_path / f"one-{sp}.h5", folder / f"targets-{sp.replace(':', '-')}.h5")
    # a template
    code, _, err = _solve(capsys, "--cache", str(path), "--space", "unrestricted,single", "--split", "all",
                          "--out", str(tmp_path / "t_{space}.h5"))
    assert code == 0, err
    _same_files(tmp_path / "one-single.h5", tmp_path / "t_single.h5")
    _same_files(tmp_path / "one-unrestricted.h5", tmp_path / "t_unrestricted.h5")


def test_cli_several_spaces_json(capsys, small_cache):
    path, _ = small_cache
    code, out, _ = _solve(capsys, "--cache", str(path), "--space", "single,raw", "--split", "all", "--json")
    assert code == 0
    obj = json.loads(out)
    assert set(obj) == {"runs", "seconds", "timings", "cache"} and "load" in obj["timings"]
    assert [r["space"] for r in obj["runs"]] == ["single", "raw"]
    for r in obj["runs"]:
        code, one, _ = _solve(capsys, "--cache", str(path), "--space", r["space"], "--split", "all", "--json")
        alone = json.loads(one)
        assert r["metrics"] == alone["metrics"] and r.get("bound@10") == alone.get("bound@10")
        assert set(alone) - {"timings"} == set(r) - {"timings"}  # the same keys as one space's object


@pytest.mark.parametrize("space, out, message", [
    ("single,unrestricted", "{tmp}/x.h5", "several spaces (single, unrestricted) need an existing folder"),
    ("single,single", "{tmp}", "`single` is given twice"),
    ("single,,raw", None, "empty name"),
    ("single,bogus", None, "unknown space `bogus`"),
    ("single,raw", "{tmp}/nofolder/t-{space}.h5", "does not exist"),
])
def test_cli_several_spaces_errors_are_one_line_and_write_nothing(capsys, tmp_path, small_cache, space, out, message):
    path, _ = small_cache
    argv = ["--cache", str(path), "--space", space]
    if out is not None:
        argv += ["--out", out.format(tmp=tmp_path, space="{space}")]
    before = sorted(tmp_path.rglob("*"))
    code, _, err = _solve(capsys, *argv)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert sorted(tmp_path.rglob("*")) == before
