"""The read-ahead of a one-job solve runs with a short GIL switch interval, and gives it back.

The reading thread comes back from code run without the GIL (the fused
reduction, numpy's large copies, h5py's reads) hundreds of times per chunk,
while the main thread solves the previous chunk in Python; with CPython's
default 5 ms switch interval it waited up to that long each time
(``qmsr_oracle.oracle._chunked._short_switch_interval``). Checked: every read
of the run sees the short interval, the process's own setting is restored after
the run (also when a task fails), and a run without a read-ahead keeps it.
"""

from __future__ import annotations

import sys

import pytest

import qmsr_oracle.oracle._chunked as chunked
import qmsr_oracle.stats as stats_pkg
from qmsr_oracle.execution import Execution
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.stats import resolve_source
from tests.test_read_ahead import _solve, files  # noqa: F401 (the module's cache and statistics files)


def _intervals(monkeypatch, fail_at=None):
    seen = []
    real = stats_pkg.read_source

    def spy(source, rows, timings):
        if source[0] != "arrays":
            seen.append(sys.getswitchinterval())
            if fail_at is not None and len(seen) == fail_at:
                raise RuntimeError("a failed read")
        return real(source, rows, timings)

    monkeypatch.setattr(stats_pkg, "read_source", spy)
    return seen


@pytest.fixture
def default_interval():
    before = sys.getswitchinterval()
    sys.setswitchinterval(0.005)
    yield 0.005
    sys.setswitchinterval(before)


@pytest.mark.parametrize("kind", ["cache", "stats"])
def test_every_read_ahead_sees_the_short_interval_and_the_run_restores_it(files, monkeypatch, kind,  # noqa: F811
                                                                          default_interval):
    source = resolve_source(files[kind], "all")
    spaces = [parse_space("single", source.experts)]
    seen = _intervals(monkeypatch)
    _solve(source, spaces, Execution(jobs=1, chunk_size=3))
    assert len(seen) == -(-source.rows.size // 3) > 2  # every chunk read from the file, once
    assert set(seen) == {chunked.READ_AHEAD_SWITCH_INTERVAL} and chunked.READ_AHEAD_SWITCH_INTERVAL < 0.005
    assert sys.getswitchinterval() == default_interval


def test_a_failed_task_restores_the_interval(files, monkeypatch, default_interval):  # noqa: F811
    source = resolve_source(files["cache"], "all")
    _intervals(monkeypatch, fail_at=3)
    with pytest.raises(RuntimeError, match="a failed read"):
        _solve(source, [parse_space("single", source.experts)], Execution(jobs=1, chunk_size=3))
    assert sys.getswitchinterval() == default_interval


def test_a_shorter_setting_of_the_process_is_kept(files, monkeypatch):  # noqa: F811
    before = sys.getswitchinterval()
    sys.setswitchinterval(0.0001)
    short = sys.getswitchinterval()  # as the interpreter keeps it (whole microseconds)
    try:
        source = resolve_source(files["cache"], "all")
        seen = _intervals(monkeypatch)
        _solve(source, [parse_space("single", source.experts)], Execution(jobs=1, chunk_size=3))
        assert set(seen) == {short} and sys.getswitchinterval() == short < chunked.READ_AHEAD_SWITCH_INTERVAL
    finally:
        sys.setswitchinterval(before)


def test_a_run_without_read_ahead_keeps_the_interval(files, monkeypatch, default_interval):  # noqa: F811
    source = resolve_source(files["cache"], "all")
    seen = _intervals(monkeypatch)
    _solve(source, [parse_space("single", source.experts)], Execution(jobs=1, chunk_size=10 ** 6))  # one chunk
    assert seen == [default_interval] and sys.getswitchinterval() == default_interval
