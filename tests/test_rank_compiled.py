"""The compiled per-sample ranking (``solvers.ranking_compiled``) is ``np.lexsort``'s order, row for row.

``solvers.ranking.descending_order`` (``qmsr_oracle.metrics``' sort) ranks
batches from the ``"ranking"`` threshold of ``solvers._jit.COMPILED_MIN_SIZE``
on sample by sample in compiled code on integer keys made from the scores. A
key that ordered -0.0 before +0.0, flipped the order of negative scores, or
a sort that was not stable (ties in index order) would move some row here.
"""

from __future__ import annotations

import numpy as np
import pytest

import qmsr_oracle.metrics as metrics
from solvers import _jit
from solvers.ranking import descending_order


def _hostile(rng, n_samples=400):
    counts = rng.integers(0, 40, n_samples)
    counts[:5] = [0, 1, 0, 2, 39]  # empty and one-row samples
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n = int(offsets[-1])
    scores = rng.choice([-1.0, -0.5, -0.0, 0.0, 1e-300, -1e-300, 0.25, 0.5, 1.0], n)  # many exact ties
    scores[::3] = rng.standard_normal(n)[::3] * 10.0 ** rng.integers(-300, 300, n)[::3]  # all magnitudes
    scores[::7] = np.nextafter(scores[::7], np.inf)  # neighbours of the tied values
    return scores, offsets


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_order_is_lexsort(monkeypatch, seed):
    scores, offsets = _hostile(np.random.default_rng(seed))
    seg = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))
    want = np.lexsort((np.arange(scores.size), -scores, seg))  # the definition: (sample, -score, index)
    monkeypatch.setitem(_jit.COMPILED_MIN_SIZE, "ranking", _jit.MinSize(0, 0, "rows"))
    got = descending_order(scores, offsets, seg)
    import sys

    assert "solvers.ranking_compiled" in sys.modules  # the compiled path ran
    assert np.array_equal(got, want)
    assert np.array_equal(descending_order(scores, offsets, compiled=True), want)
    monkeypatch.setitem(_jit.COMPILED_MIN_SIZE, "ranking", _jit.MinSize(10 ** 9, 10 ** 9, "rows"))
    assert np.array_equal(descending_order(scores, offsets, seg), want)
    assert np.array_equal(descending_order(scores, offsets, compiled=False), want)


def test_metrics_are_the_same_bits_either_way(monkeypatch):
    rng = np.random.default_rng(7)
    scores, offsets = _hostile(rng)
    iou = np.where(rng.random(scores.size) < 0.3, rng.random(scores.size), 0.0)
    iou[:: 5] = 0.5  # tied gains
    out = {}
    for threshold in (0, 10 ** 9):
        monkeypatch.setitem(_jit.COMPILED_MIN_SIZE, "ranking", _jit.MinSize(threshold, threshold, "rows"))
        per, _ = metrics.evaluate_samples(scores, iou, offsets)
        avg, _ = metrics.evaluate_samples(scores, iou, offsets, ties="average")
        out[threshold] = [per[k].tobytes() for k in metrics.METRIC_KEYS] + [avg[k].tobytes() for k in metrics.METRIC_KEYS]
    assert out[0] == out[10 ** 9]


def test_a_process_without_numba_ranks_a_chunk_with_lexsort():
    """A --jobs parent evaluates its workers' chunks (~21k rows on paper-test) without loading numba."""
    import subprocess
    import sys

    code = ("import numpy as np, sys\n"
            "import qmsr_oracle.metrics as m\n"
            "off = np.arange(0, 30001, 100)\n"
            "m.evaluate_samples(np.random.default_rng(0).random(30000), np.zeros(30000), off)\n"
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
