"""JSON helpers: NaN becomes null, numpy scalars become Python numbers."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["clean_json"]


def clean_json(x):
    """A copy of ``x`` that ``json.dumps`` writes as strict JSON.

    >>> clean_json({"a": float("nan"), "b": [np.int64(2), np.float32(0.5)]})
    {'a': None, 'b': [2, 0.5]}
    """
    if isinstance(x, dict):
        return {k: clean_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean_json(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if math.isnan(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x
