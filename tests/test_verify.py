"""`verify` re-scores targets from the cache's features and catches tampering."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from qmsr_oracle.stats import reduce_cache
from qmsr_oracle.cli import main
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import targets_of_run, write_targets
from qmsr_oracle.verify import verify_targets
from tests.cachegen import build_arrays, write_h5_cache


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("verify")
    rng = np.random.default_rng(5)
    arrays = build_arrays(rng, n_images=6, K=3, dim=12, spread=0.5, samples_per_image=2)
    cache = write_h5_cache(d / "c.h5", arrays, dtype="float16")
    stats = reduce_cache(cache)
    out = {}
    for space in ("single", "unrestricted"):
        run = solve_space(stats, parse_space(space, stats.experts), split="all")
        out[space] = write_targets(targets_of_run(run, cache_path=cache), d / f"t-{space}.h5")
    return cache, out


def test_certified_flags_are_written_and_optional_for_older_files(tmp_path, pair):
    """`samples/certified` is written for the exact solver; a file without it (older) still verifies."""
    cache, targets = pair
    with h5py.File(targets["unrestricted"], "r") as f:
        c = f["samples/certified"][()]
        assert c.dtype == bool and c.any()
        n = f["samples/ndcg@10"][()]
        assert int(c.sum()) == f.attrs["n_certified"] and int(np.isfinite(n).sum() - c.sum()) == f.attrs["n_bounded"]
    old = _tampered(tmp_path, targets["unrestricted"], lambda f: f.__delitem__("samples/certified"))
    r = verify_targets(cache, old)
    assert r.ok, r.verdict


def _tampered(tmp_path, src, edit):
    dst = tmp_path / "tampered.h5"
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        edit(f)
    return dst


def _moved_row(f):
    """A pair row with a non-zero weight (so that tampering changes its score)."""
    w = f["pairs/weights"][()]
    return int(np.flatnonzero(w.sum(1) > 1e-3)[0])


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_untampered_targets_verify(pair, space):
    cache, targets = pair
    r = verify_targets(cache, targets[space])
    assert r.ok, r.verdict
    assert r.verdict.startswith("verify: OK") and "\n" not in r.verdict
    assert r.max_score_error < 1e-12


def _edit_weight(f):
    i = _moved_row(f)
    w = f["pairs/weights"][()]
    w[i] *= 0.5
    f["pairs/weights"][...] = w


def _edit_rho(f):
    i = _moved_row(f)
    rho = f["pairs/rho"][()]
    rho[i] += 1e-6
    f["pairs/rho"][...] = rho


def _edit_q(f):
    i = _moved_row(f)
    q = f["pairs/q"][()]
    q[i, 0] += 0.01
    f["pairs/q"][...] = q


def _edit_score(f):
    s = f["pairs/score"][()]
    s[3] += 1e-7
    f["pairs/score"][...] = s


def _edit_ndcg(f):
    n = f["samples/ndcg@10"][()]
    i = int(np.flatnonzero(np.isfinite(n))[0])
    n[i] -= 1e-6
    f["samples/ndcg@10"][...] = n


def _edit_two_experts(f):
    w = f["pairs/weights"][()]
    i = _moved_row(f)
    w[i] = 0.0
    w[i, :2] = 0.3
    f["pairs/weights"][...] = w
    f["pairs/rho"][i] = w[i].sum()
    q = f["pairs/q"][()]
    q[i] = w[i] / w[i].sum()
    f["pairs/q"][...] = q


def _edit_outside_simplex(f):
    w = f["pairs/weights"][()]
    w[0] = [0.7, 0.6, 0.0]
    f["pairs/weights"][...] = w


def _edit_bound(f):
    b = f["samples/bound@10"][()]
    i = int(np.flatnonzero(np.isfinite(b))[0])
    b[i] = f["samples/ndcg@10"][i] - 0.01
    f["samples/bound@10"][...] = b


def _edit_certified_bound_up(f):
    """A certified sample whose bound is raised: its re-scored NDCG no longer reaches it."""
    c = f["samples/certified"][()]
    i = int(np.flatnonzero(c)[0])
    b = f["samples/bound@10"][()]
    b[i] = min(1.0, b[i] + 0.01) if b[i] < 1.0 else b[i]
    if b[i] == f["samples/ndcg@10"][i]:  # a perfect sample: mark a bounded one instead
        j = int(np.flatnonzero(np.isfinite(b) & (f["samples/ndcg@10"][()] < 1.0))[0])
        b[j] = min(1.0, f["samples/ndcg@10"][j] + 0.01)
        c[j] = True
        f["samples/certified"][...] = c
    f["samples/bound@10"][...] = b


def _edit_certified_without_bound(f):
    c = f["samples/certified"][()]
    b = f["samples/bound@10"][()]
    b[int(np.flatnonzero(c)[0])] = np.nan
    f["samples/bound@10"][...] = b


def _edit_certified_shape(f):
    c = f["samples/certified"][()]
    del f["samples/certified"]
    f["samples/certified"] = c[:-1]


@pytest.mark.parametrize("space, edit, problem", [
    ("unrestricted", _edit_certified_bound_up, "`samples/certified` marks a sample whose re-scored NDCG is below its bound"),
    ("single", _edit_certified_without_bound, "`samples/certified` marks a sample without a finite bound"),
    ("single", _edit_certified_shape, "`samples/certified` has shape"),
    ("unrestricted", _edit_weight, "`pairs/rho` differs from the row sum of `pairs/weights`"),
    ("unrestricted", _edit_rho, "`pairs/rho` differs from the row sum of `pairs/weights`"),
    ("unrestricted", _edit_q, "`pairs/q` differs from W / rho"),
    ("unrestricted", _edit_score, "`pairs/score` differs from the score re-computed"),
    ("unrestricted", _edit_ndcg, "`samples/ndcg@10` differs from the NDCG@10 of the re-scored pairs"),
    ("unrestricted", _edit_outside_simplex, "`pairs/weights`: row sum above 1"),
    ("unrestricted", _edit_bound, "`samples/ndcg@10` exceeds the bound `samples/bound@10`"),
    ("single", _edit_two_experts, "`pairs/weights`: more than one expert in a `single` row"),
])
def test_each_kind_of_tampering_is_caught(tmp_path, pair, space, edit, problem):
    cache, targets = pair
    r = verify_targets(cache, _tampered(tmp_path, targets[space], edit))
    assert not r.ok
    assert any(p.startswith(problem) for p in r.problems), r.problems
    assert r.verdict.startswith("verify: FAILED") and "\n" not in r.verdict


def test_consistent_tampering_of_weights_is_caught_by_rescoring(tmp_path, pair):
    """Weights, rho and q edited consistently: only re-scoring the features can tell."""
    cache, targets = pair

    def edit(f):
        i = _moved_row(f)
        w = f["pairs/weights"][()]
        w[i] *= 0.5
        f["pairs/weights"][...] = w
        f["pairs/rho"][i] = w[i].sum()

    r = verify_targets(cache, _tampered(tmp_path, targets["unrestricted"], edit))
    assert not r.ok and any(p.startswith("`pairs/score` differs") for p in r.problems), r.problems


def test_verify_cli_exit_codes(tmp_path, capsys, pair):
    cache, targets = pair
    assert main(["verify", "--cache", str(cache), "--targets", str(targets["single"])]) == 0
    assert capsys.readouterr().out.startswith("verify: OK")
    bad = _tampered(tmp_path, targets["single"], _edit_score)
    assert main(["verify", "--cache", str(cache), "--targets", str(bad)]) == 1
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and out.startswith("verify: FAILED")
    assert main(["verify", "--cache", str(cache), "--targets", str(cache)]) == 2  # not a targets file
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "qmsr-targets" in err


def test_a_near_tie_may_re_score_to_another_order_but_not_a_wrong_ndcg(tmp_path):
    """Two candidates with identical features and different IoU: a file whose scores put the second first
    (each within ``tol`` of its re-scored value) and whose NDCG is that of its own scores verifies, although
    re-scoring ties them and ranks the first first; an NDCG that is not its own scores' still fails."""
    from qmsr_oracle import metrics
    from qmsr_oracle.cache import write_cache

    rng = np.random.default_rng(3)
    raw = rng.standard_normal((4, 8))
    raw[1] = raw[0]
    ex = rng.standard_normal((4, 2, 8))
    ex[1] = ex[0]
    cache = write_cache(tmp_path / "tie.h5", experts=["A", "B"], candidate_offsets=[0, 4], raw=raw,
                        expert_features=ex, text=rng.standard_normal((1, 8)), labels=["fish"],
                        sample_image=[0], sample_query=[0], iou=[0.2, 0.9, 0.0, 0.1], split=["test"])
    stats = reduce_cache(cache)
    run = solve_space(stats, parse_space("raw", stats.experts), split="all")
    src = write_targets(targets_of_run(run, cache_path=cache), tmp_path / "t.h5")
    with h5py.File(src, "r") as f:
        s = f["pairs/score"][()]
    assert s[0] == s[1]  # the exact tie the cache holds

    def nudge(step, ndcg_shift=0.0):
        def edit(f):
            t = f["pairs/score"][()]
            t[0] -= step
            t[1] += step
            f["pairs/score"][...] = t
            own = metrics.ndcg_at_k(t, np.array([0.2, 0.9, 0.0, 0.1], np.float32), np.array([0, 4]), k=10)
            f["samples/ndcg@10"][...] = own + ndcg_shift
        return edit

    tol = 1e-9
    near = _tampered(tmp_path, src, nudge(0.4 * tol))
    with h5py.File(near, "r") as f:
        assert f["samples/ndcg@10"][0] != run.ndcg[0]  # the file's own order differs from the tie-break's
    r = verify_targets(cache, near, tol=tol)
    assert r.ok, r.verdict
    wrong = tmp_path / "wrong.h5"
    shutil.copy(src, wrong)
    with h5py.File(wrong, "r+") as f:
        nudge(0.4 * tol, ndcg_shift=-1e-6)(f)
    r = verify_targets(cache, wrong, tol=tol)
    assert not r.ok and any(p.startswith("`samples/ndcg@10` differs from the NDCG@10 of `pairs/score`")
                            for p in r.problems), r.problems
    far = tmp_path / "far.h5"
    shutil.copy(src, far)
    with h5py.File(far, "r+") as f:
        nudge(3 * tol)(f)
    r = verify_targets(cache, far, tol=tol)
    assert not r.ok and any(p.startswith("`pairs/score` differs") for p in r.problems), r.problems


def _raise_certified_bound(by, *, drop_tol=False):
    """An edit raising the bound of one certified sample (below 1) by ``by``; optionally dropping `certify_tol`."""

    def edit(f):
        c = f["samples/certified"][()]
        b = f["samples/bound@10"][()]
        i = int(np.flatnonzero(c & (b < 0.999))[0])
        b[i] = f["samples/ndcg@10"][i] + by  # the re-scored NDCG equals the stored one (see max_ndcg_error)
        f["samples/bound@10"][...] = b
        if drop_tol:
            del f.attrs["certify_tol"]
    return edit


@pytest.mark.parametrize("space", ["single", "unrestricted"])
def test_certified_samples_are_checked_at_the_certification_tolerance(tmp_path, pair, space):
    """A certified bound raised by 5e-10 fails (certify_tol 1e-12), one raised by 5e-13 passes; an older file
    without `certify_tol` falls back to `tol` (1e-9), where 5e-10 passes and 2e-9 fails."""
    cache, targets = pair
    with h5py.File(targets[space], "r") as f:
        assert f.attrs["certify_tol"] == 1e-12
    r = verify_targets(cache, targets[space])
    assert r.ok and r.max_ndcg_error == 0.0, r.verdict
    r = verify_targets(cache, _tampered(tmp_path, targets[space], _raise_certified_bound(5e-10)))
    assert not r.ok
    assert any(p.startswith("`samples/certified` marks a sample whose re-scored NDCG is below its bound")
               for p in r.problems), r.problems
    r = verify_targets(cache, _tampered(tmp_path, targets[space], _raise_certified_bound(5e-13)))
    assert r.ok, r.verdict
    r = verify_targets(cache, _tampered(tmp_path, targets[space], _raise_certified_bound(5e-10, drop_tol=True)))
    assert r.ok, r.verdict
    r = verify_targets(cache, _tampered(tmp_path, targets[space], _raise_certified_bound(2e-9, drop_tol=True)))
    assert not r.ok
