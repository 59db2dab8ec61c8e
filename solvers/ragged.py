"""Rows of ragged groups: the index arithmetic of every offsets array (numpy only).

Kept apart from :mod:`qmsr_oracle.stats` (which needs h5py) so that the
oracle, and the command line's start-up, import nothing heavier than numpy.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ragged_rows"]


def ragged_rows(offsets: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the ragged groups ``index`` (group i owns ``offsets[i]:offsets[i+1]``).

    Returns ``(rows, sub)``: the groups' rows concatenated in the order of
    ``index``, and their offsets in that concatenation (``sub[0] = 0``).

    >>> rows, sub = ragged_rows(np.array([0, 2, 2, 5]), np.array([2, 0]))
    >>> rows.tolist(), sub.tolist()
    ([2, 3, 4, 0, 1], [0, 3, 5])
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    index = np.asarray(index, dtype=np.int64)
    counts = offsets[index + 1] - offsets[index]
    sub = np.zeros(index.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=sub[1:])
    rows = np.arange(sub[-1], dtype=np.int64) + np.repeat(offsets[index] - sub[:-1], counts)
    return rows, sub
