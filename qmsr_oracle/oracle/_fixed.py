"""Fixed actions (Raw, one expert, Uniform): every candidate scored with the space's one weight vector."""

from __future__ import annotations

import time

import numpy as np

from qmsr_oracle.oracle._result import _tick
from solvers.intervals import score_of

__all__ = []


def _solve_fixed(space, G, a, iou, offsets, *, timings, **_):
    t0 = time.perf_counter()
    lam = np.broadcast_to(space.fixed_lam, a.shape)
    scores = score_of(G, a, np.ascontiguousarray(lam))
    weights = np.ascontiguousarray(lam[:, 1:], dtype=np.float64)
    _tick(timings, "score", t0)
    return dict(weights=weights, scores=scores, bound=None, margin=None, n_tight=0, degenerate=np.zeros(offsets.size - 1, bool))

