"""The compiled bisection (``solvers.realise_compiled``) gives the numpy loop's numbers bit for bit.

``hit_scores`` runs the compiled loop from the ``"realise"`` threshold of
``solvers._jit.COMPILED_MIN_SIZE`` (bisected rows) on; both paths are forced
here on the same inputs: generic segments,
targets at and near the endpoints, segments through the origin (the score is
undefined mid-way), and ``max_iter`` small enough that rows stop unfinished.
A compiled loop with another operation order, tie rule or stopping rule
would differ in some ``t`` bit or status.
"""

from __future__ import annotations

import numpy as np
import pytest

import solvers.realise as realise
from solvers import _jit
from solvers.intervals import hull_intervals, score_of
from tests.test_realise import _instances


def _both(monkeypatch, *args, **kw):
    """(numpy, compiled): forced by the threshold (the default path), then by ``compiled=``."""
    monkeypatch.setitem(_jit.COMPILED_MIN_SIZE, "realise", _jit.MinSize(10 ** 9, 10 ** 9, "bisected rows"))
    ref = realise.hit_scores(*args, **kw)
    monkeypatch.setitem(_jit.COMPILED_MIN_SIZE, "realise", _jit.MinSize(0, 0, "bisected rows"))
    got = realise.hit_scores(*args, **kw)
    _same(ref, realise.hit_scores(*args, **kw, compiled=False))
    _same(got, realise.hit_scores(*args, **kw, compiled=True))
    return ref, got


def _same(ref, got):
    assert ref.t.tobytes() == got.t.tobytes()
    assert ref.solution.tobytes() == got.solution.tobytes()
    assert np.array_equal(ref.status, got.status)
    assert np.array_equal(ref.value, got.value, equal_nan=True)


@pytest.mark.parametrize("kind,D", [("random", 32), ("realistic", 16), ("mixed", 32)])
@pytest.mark.parametrize("max_iter,tol", [(200, 1e-13), (3, 1e-13), (200, 0.0)])
def test_compiled_bisection_is_the_numpy_loop(monkeypatch, kind, D, max_iter, tol):
    """tol = 0: rows stop only when no float is left between the ends (the collapse rule)."""
    rng = np.random.default_rng([D, max_iter, int(tol == 0)])
    X, t, G, a = _instances(rng, 300, D, kind)
    hull = hull_intervals(G, a)
    u = rng.random(300)
    u[:20] = 0.0  # the start's score itself: an endpoint
    u[20:40] = 1.0
    u[40:60] = 1.0 - 1e-14  # within tol of an endpoint
    target = np.clip(hull.lo + u * (hull.hi - hull.lo), hull.lo, hull.hi)  # within the ends, also for tol = 0
    ref, got = _both(monkeypatch, G, a, hull.lam_lo, hull.lam_hi, target, max_iter=max_iter, tol=tol)
    _same(ref, got)
    if max_iter == 3:
        assert (got.status == realise.STATUS_MAX_ITER).any()  # the stopping rule is exercised


def test_segments_through_the_origin(monkeypatch):
    """Expert = -Raw: the fused feature vanishes at t = 1/2 (the score is NaN there, never closer)."""
    G = np.tile(np.array([[1.0, -1.0], [-1.0, 1.0]]), (64, 1, 1))
    a = np.tile(np.array([0.3, -0.3]), (64, 1))
    lam_from = np.tile(np.array([1.0, 0.0]), (64, 1))
    lam_to = np.tile(np.array([0.0, 1.0]), (64, 1))
    target = np.linspace(-0.29, 0.29, 64)
    ref, got = _both(monkeypatch, G, a, lam_from, lam_to, target)
    _same(ref, got)
    assert np.array_equal(got.value[np.isfinite(got.value)], score_of(G, a, got.solution)[np.isfinite(got.value)])


def test_compiled_score_and_bilinear_rows_are_the_numpy_ones(monkeypatch):
    """``score_rows`` / ``bilinear_rows`` (realisation, the oracle's final scores) from the threshold on:
    the same bits as the numpy reference, NaN where the fused feature vanishes, signed zeros kept."""
    from solvers.intervals._api import bilinear_rows, score_rows
    from solvers.intervals._rows import _bilinear, _score

    rng = np.random.default_rng(12)
    X, t, G, a = _instances(rng, 500, 16, "mixed")
    lam = rng.dirichlet(np.ones(G.shape[1]), 500)
    lam[:50] = 0.0  # quad = 0: NaN
    lam[50:60, 0] = -0.0
    a = a.copy()
    a[60:70] = 0.0  # score 0 (sign of the zero kept)
    a[70:80] = -0.0
    y = rng.dirichlet(np.ones(G.shape[1]), 500)
    monkeypatch.setitem(_jit.COMPILED_MIN_SIZE, "intervals", _jit.MinSize(0, 0, "rows"))
    s1, b1 = score_rows(G, a, lam), bilinear_rows(G, lam, y)
    assert s1.tobytes() == _score(G, a, lam).tobytes() and b1.tobytes() == _bilinear(G, lam, y).tobytes()
    s2, b2 = score_rows(G, a, lam, compiled=True), bilinear_rows(G, lam, y, compiled=True)
    assert s2.tobytes() == s1.tobytes() and b2.tobytes() == b1.tobytes()
    assert np.isnan(s1[:50]).all() and np.isfinite(s1[50:]).all()
