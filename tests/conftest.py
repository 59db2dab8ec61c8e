"""Shared fixtures."""

from __future__ import annotations

import numpy as np
import pytest

from tests.cachegen import build_arrays, write_h5_cache


@pytest.fixture
def small_cache(tmp_path):
    """(path, arrays) of a random float32 cache with splits."""
    rng = np.random.default_rng(20261213)
    arrays = build_arrays(rng)
    return write_h5_cache(tmp_path / "cache.h5", arrays), arrays
