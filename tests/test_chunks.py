"""The chunk engine (qmsr_oracle.execution): fixed plans, task order, journal hook, workers really used."""

import os

import pytest

from qmsr_oracle.execution import Execution, map_chunks, plan_chunks
from tests._chunk_fns import fail_on, square_with_pid


@pytest.mark.parametrize("n,size", [(0, 1), (1, 1), (7, 3), (9, 3), (10, 100), (5, 1)])
def test_plan_covers_range_once(n, size):
    plan = plan_chunks(n, size)
    covered = [i for a, b in plan for i in range(a, b)]
    assert covered == list(range(n))
    assert all(0 < b - a <= size for a, b in plan)
    assert all(b - a == size for a, b in plan[:-1])


def test_plan_refuses_bad_size():
    with pytest.raises(ValueError, match="--chunk-size"):
        plan_chunks(4, 0)


def test_loky_results_in_task_order_from_other_processes():
    # the first tasks sleep longest, so they finish last: order must still be the task order
    tasks = [(i, 0.3 if i < 2 else 0.0) for i in range(6)]
    out = map_chunks(square_with_pid, tasks, execution=Execution(jobs=2))
    assert [r[0] for r in out] == [i * i for i in range(6)]
    assert os.getpid() not in {r[1] for r in out}
    serial = map_chunks(square_with_pid, tasks, execution=Execution(jobs=1))
    assert {r[1] for r in serial} == {os.getpid()}


class DictJournal:
    def __init__(self, have):
        self.have, self.put_order = dict(have), []

    def get(self, i):
        return self.have.get(i)

    def put(self, i, r):
        self.put_order.append(i)
        self.have[i] = r


@pytest.mark.parametrize("jobs", [1, 2])
def test_journal_skips_done_tasks_and_records_new(jobs):
    j = DictJournal({1: ("from journal", 0), 4: ("also", 0)})
    out = map_chunks(square_with_pid, [(i, 0) for i in range(6)], execution=Execution(jobs=jobs, journal=j))
    assert out[1] == ("from journal", 0) and out[4] == ("also", 0)
    assert [out[i][0] for i in (0, 2, 3, 5)] == [0, 4, 9, 25]
    assert sorted(j.put_order) == [0, 2, 3, 5]


@pytest.mark.parametrize("jobs", [1, 2])
def test_worker_error_propagates(jobs):
    with pytest.raises(ValueError, match="task 3 is bad"):
        map_chunks(fail_on, list(range(6)), execution=Execution(jobs=jobs))


def test_bad_backend_and_scheduler_without_dask():
    with pytest.raises(ValueError, match="--backend"):
        map_chunks(fail_on, [0], execution=Execution(backend="spark"))
    with pytest.raises(ValueError, match="--scheduler"):
        map_chunks(fail_on, [0], execution=Execution(scheduler="tcp://127.0.0.1:1"))


@pytest.mark.parametrize("jobs", [1, 2])
def test_sink_gets_every_result_once_after_its_put_and_nothing_is_returned(jobs):
    """``sink=``: journalled and new results all reach the sink, once each, a new one only after the journal's put."""
    j = DictJournal({1: ("from journal", 0), 4: ("also", 0)})
    got = {}

    def sink(i, r):
        assert i not in got  # once each
        if i not in (1, 4):
            assert i in j.put_order  # journalled before it is handed on
        got[i] = r

    out = map_chunks(square_with_pid, [(i, 0.05 if i == 0 else 0) for i in range(6)],
                     execution=Execution(jobs=jobs, journal=j), sink=sink)
    assert out is None
    assert sorted(got) == list(range(6))
    assert got[1] == ("from journal", 0) and got[4] == ("also", 0)
    assert [got[i][0] for i in (0, 2, 3, 5)] == [0, 4, 9, 25]
    assert sorted(j.put_order) == [0, 2, 3, 5]


def test_sink_error_stops_the_run():
    def sink(i, r):
        if i == 2:
            raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        map_chunks(square_with_pid, [(i, 0) for i in range(5)], execution=Execution(jobs=1), sink=sink)
