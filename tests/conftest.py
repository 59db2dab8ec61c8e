"""Shared fixtures."""

from __future__ import annotations

import os

# One BLAS thread in the test process and in every process it starts (the command lines in subprocesses, the
# workers), set before numpy loads its BLAS. The suite's matrices are small: OpenBLAS's second thread only
# costs there, and on a busy machine (or with a second pytest-xdist worker) its spinning threads cost much
# more (a 256 x 130 QR of the generator's world: 0.15 s with two threads at load 12 against 5 ms with one).
# No number depends on it: every chunk of the oracle runs with one BLAS thread anyway
# (qmsr_oracle/execution/_pinned.py). The tests that check a default thread count or a thread limit restore
# the default themselves: tests/test_router_threads.py (fresh processes with no thread variable) and
# tests/test_read_ahead.py (the machine's BLAS threads around its read-ahead).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402  (after the BLAS thread count)
import pytest

from tests.cachegen import build_arrays, write_h5_cache  # noqa: E402

if os.environ["OPENBLAS_NUM_THREADS"] == "1":  # numpy was loaded before this file (by a plugin): limit it now
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")

# the command line starts the kernels' one-time compilation in the background on an install that lacks
# it (qmsr_oracle/warmup.py); the tests run the command line in-process and in subprocesses, and check
# stderr line by line: none of them starts one (tests/test_first_run.py checks the start itself)
os.environ.setdefault("QMSR_ORACLE_NO_WARMUP", "1")


@pytest.fixture
def small_cache(tmp_path):
    """(path, arrays) of a random float32 cache with splits."""
    rng = np.random.default_rng(20261213)
    arrays = build_arrays(rng)
    return write_h5_cache(tmp_path / "cache.h5", arrays), arrays


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    """The recorded deviations as plain Python numbers: a worker of ``pytest -n`` (xdist) sends its reports
    to the controller through execnet, which refuses numpy scalars."""
    report = yield
    report.user_properties = [(name, value.item() if isinstance(value, np.generic) else value)
                              for name, value in report.user_properties]
    return report


def pytest_terminal_summary(terminalreporter):
    """Print the largest deviations the cross-checks recorded (``record_property``)."""
    lines = []
    for rep in terminalreporter.stats.get("passed", []):
        for name, value in getattr(rep, "user_properties", []):
            shown = f"{value:.3g}" if isinstance(value, float) else str(value)
            lines.append(f"{rep.nodeid}: {name} = {shown}")
    if lines:
        terminalreporter.section("largest deviations from the independent references")
        for line in lines:
            terminalreporter.write_line(line)
