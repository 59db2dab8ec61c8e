"""Rows of an HDF5 dataset written chunk by chunk (issue 12 §4: outputs streamed as the chunks arrive).

A streamed output (``reduce --out``, ``solve --out``) creates its datasets
at their final size and writes each chunk's rows as the chunk arrives, in
any order. A chunk's rows need not be consecutive (a reduction's chunk of
images holds samples from anywhere in the cache; a surrogate chunk is a
group of samples of similar size): :func:`write_rows` writes them as runs of
consecutive rows, one plain slab write per run (h5py's fancy-index writes
are slow for long index lists, and need increasing indices).
"""

from __future__ import annotations

import numpy as np

__all__ = ["row_runs", "write_rows"]


def row_runs(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(order, starts, stops)``: ``rows[order]`` increasing, cut into runs of consecutive values.

    Run r covers positions ``starts[r]:stops[r]`` of ``rows[order]``, which
    hold the values ``rows[order][starts[r]] + 0, 1, ...``. ``rows`` must be
    distinct.

    >>> order, starts, stops = row_runs(np.array([5, 6, 1, 2, 3, 9]))
    >>> order.tolist(), starts.tolist(), stops.tolist()
    ([2, 3, 4, 0, 1, 5], [0, 3, 5], [3, 5, 6])
    """
    rows = np.asarray(rows, dtype=np.int64)
    order = np.argsort(rows, kind="stable")
    s = rows[order]
    if s.size > 1 and np.any(s[1:] == s[:-1]):
        raise ValueError("write_rows: a row is given twice")
    cut = np.flatnonzero(np.diff(s) != 1) + 1
    starts = np.concatenate([[0], cut]).astype(np.int64) if s.size else np.zeros(0, np.int64)
    stops = np.concatenate([cut, [s.size]]).astype(np.int64) if s.size else np.zeros(0, np.int64)
    return order, starts, stops


def write_rows(ds, rows, values, runs=None) -> int:
    """``ds[rows[i]] = values[i]`` for every i, one slab write per run of consecutive rows; returns the runs written.

    ``runs``: :func:`row_runs` of ``rows`` when already at hand (several
    datasets written at the same rows). ``values`` is converted to the
    dataset's dtype by h5py as a whole-array write would be.
    """
    rows = np.asarray(rows, dtype=np.int64)
    values = np.asarray(values)
    if values.shape[:1] != rows.shape:
        raise ValueError(f"write_rows: {rows.shape[0]} rows but {values.shape[0]} values")
    order, starts, stops = row_runs(rows) if runs is None else runs
    if rows.size == 0:
        return 0
    if starts.size == 1 and order[0] == 0 and np.all(np.diff(order) == 1):  # one run, in order: no copy
        lo = int(rows[0])
        ds[lo:lo + rows.size] = values
        return 1
    sorted_rows = rows[order]
    for a, b in zip(starts.tolist(), stops.tolist()):
        lo = int(sorted_rows[a])
        ds[lo:lo + (b - a)] = values[order[a:b]]
    return int(starts.size)
