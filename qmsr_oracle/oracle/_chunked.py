"""Chunked solves: fixed chunks of samples run by the execution layer, streamed into a targets file or assembled in memory."""

from __future__ import annotations

import contextlib
import sys
import time

import numpy as np

from qmsr_oracle import metrics
from qmsr_oracle.execution import Execution, current, map_chunks, plan_chunks
from qmsr_oracle.execution.journal import partial_path
from qmsr_oracle._util.atomic import atomic_output
from qmsr_oracle._util.h5rows import row_runs
from qmsr_oracle.oracle._arrays import _PAIR, _SAMPLE, solve_task
from qmsr_oracle.oracle._result import finish_run
from qmsr_oracle.oracle import _surrogate  # its GROUP read at call time (tests set it)
from qmsr_oracle.oracle._surrogate import surrogate_groups
from solvers.ragged import ragged_rows

__all__ = ["solve_chunked", "solve_streamed", "solve_in_memory"]


def _plan(spaces, solver, counts, chunk_size):
    """``[(positions of the chunk's samples, groups or None)]``: the chunk plan over the run's samples."""

    n = counts.size
    if solver == "surrogate" and any(space.kind != "fixed" for space in spaces):

        groups = surrogate_groups(counts)
        plan = []
        for g0, g1 in plan_chunks(len(groups), max(1, int(chunk_size) // _surrogate.GROUP)):
            pos = np.sort(np.concatenate(groups[g0:g1]))
            # each group as positions among the chunk's (sorted) samples, in the group's order
            plan.append((pos, [(g, np.searchsorted(pos, groups[g])) for g in range(g0, g1)]))
        return plan
    return [(np.arange(s, e, dtype=np.int64), None) for s, e in plan_chunks(n, chunk_size)]


def _assemble(plan, results, j, rows, pair_offsets, n_pairs, K):
    """Space j's per-pair and per-sample arrays over the whole run, from the chunks' results."""
    n = rows.size
    out = {"weights": np.zeros((n_pairs, K)), "scores": np.zeros(n_pairs)}
    first = results[0] if results else {}
    for key in _SAMPLE:
        if first.get(f"{j}:{key}") is not None:
            out[key] = np.empty(n, dtype=np.asarray(first[f"{j}:{key}"]).dtype)
        else:
            out[key] = np.zeros(n, dtype=bool) if key == "degenerate" else None
    out["n_tight"] = 0
    out["n_uncertified"] = 0
    for (pos, _), res in zip(plan, results):
        dest = ragged_rows(pair_offsets, pos)[0]
        for key in _PAIR:
            out[key][dest] = res[f"{j}:{key}"]
        for key in _SAMPLE:
            if res.get(f"{j}:{key}") is not None and out[key] is not None:
                out[key][pos] = res[f"{j}:{key}"]
        out["n_tight"] += int(res[f"{j}:n_tight"] or 0)
        out["n_uncertified"] += int(res[f"{j}:n_uncertified"] or 0)
    return out


def _prepare(source, rows, spaces, *, solver, iou_offsets, k, rng, chunk_size, journal, manifest, task_arrays,
             options):
    """The run's samples, spaces, pair offsets, chunk plan and tasks; ``journal`` opened with the manifest.

    The offsets come from the samples' pair counts: no map of the run's
    pairs is built here (three int64 arrays as long as the pairs, the
    largest allocation of a streamed solve before).
    """

    rows = np.asarray(rows, dtype=np.int64)
    iou_offsets = np.asarray(iou_offsets, dtype=np.int64)
    offsets = np.zeros(rows.size + 1, dtype=np.int64)
    np.cumsum(iou_offsets[rows + 1] - iou_offsets[rows], out=offsets[1:])
    spaces = list(spaces)
    plan = _plan(spaces, solver, np.diff(offsets), chunk_size)
    if journal is not None:
        journal.open(dict(manifest or {}, solver=solver, spaces=[sp.label for sp in spaces], k=int(k), rng=rng,
                          chunk_size=chunk_size, n_tasks=len(plan),
                          plan=[[int(p[0]), int(p[-1]), int(p.size)] if p.size else [] for p, _ in plan]))
    tasks = []
    for pos, groups in plan:
        task = {"rows": rows[pos], "spaces": spaces, "solver": solver, "k": int(k), "rng": rng,
                "groups": groups, "options": dict(options)}
        task["source"] = source if task_arrays is None else task_arrays(pos)
        tasks.append(task)
    return rows, spaces, offsets, plan, tasks


class _Ahead:
    """The task function of an in-process run (one job): each chunk's samples read (and a cache's reduced) ahead.

    While chunk i is solved (and streamed out) in this thread, one thread
    reads chunk i + 1's samples: from a statistics file, its rows; from a
    cache, its images reduced to their statistics
    (:func:`qmsr_oracle.stats.read_source`, the same call a task makes
    itself). Chunk i's solve then gets its arrays as a task with an
    ``"arrays"`` source (:func:`solve_task`), so every chunk runs the same
    code on the same arrays: the numbers are those of a run without it,
    bit for bit. One chunk ahead at most (the memory of one more chunk's
    arrays); a task the run skips (its result journalled) leaves its
    read-ahead unused. The whole run holds one BLAS/OpenMP thread per
    thread (:func:`_pinned`), as every task does.
    """

    def __init__(self, tasks):
        from concurrent.futures import ThreadPoolExecutor

        self.following = {id(t): u for t, u in zip(tasks, tasks[1:])}
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="qmsr-oracle-read-ahead")
        self.ahead = None  # (task, future of its read)

    def __call__(self, task):
        ahead, self.ahead = self.ahead, None
        if ahead is not None and ahead[0] is task:
            arrays, timings = ahead[1].result()
        else:
            arrays, timings = _read_task(task)
        following = self.following.get(id(task))
        if following is not None:
            self.ahead = (following, self.pool.submit(_read_task, following))
        out = solve_task(dict(task, source=("arrays", arrays)))
        out["timings"].update(timings)
        out["seconds"] += sum(timings.values())
        return out

    def close(self) -> None:
        """Wait for a read still running (its result is dropped) and end the thread."""
        self.ahead = None
        self.pool.shutdown(wait=True, cancel_futures=True)


def _read_task(task):
    from qmsr_oracle.stats import read_source  # h5py: loaded by the runs that read, not by `--help`

    timings: dict = {}
    G, a, iou, offsets = read_source(task["source"], task["rows"], timings)
    return {"G": G, "a": a, "iou": iou, "offsets": offsets}, timings


@contextlib.contextmanager
def _task_function(tasks, ex: Execution):
    """:func:`solve_task`, or :class:`_Ahead` where the chunks run in this process and each reads a file."""
    # loky with one job runs the tasks one after the other in this process (execution/_loky.py)
    if ex.backend != "loky" or ex.jobs != 1 or len(tasks) < 2 or any(t["source"][0] not in ("cache", "stats") for t in tasks):
        yield solve_task
        return
    from threadpoolctl import threadpool_limits

    # one BLAS/OpenMP thread for the whole run (each task's own limits, entered and left in two threads,
    # then never restore the process's setting while the other thread still computes)
    with threadpool_limits(limits=1), _short_switch_interval():
        ahead = _Ahead(tasks)
        try:
            yield ahead
        finally:
            ahead.close()


#: The interpreter's switch interval while a read-ahead runs (seconds; CPython's default is 0.005).
READ_AHEAD_SWITCH_INTERVAL = 0.0005


@contextlib.contextmanager
def _short_switch_interval():
    """A shorter GIL switch interval for the block (:data:`READ_AHEAD_SWITCH_INTERVAL`), restored after it.

    A thread that comes back from a kernel run without the GIL (the
    reduction's compiled pass, numpy's large copies, an h5py read) waits for
    the thread holding it to let go, which a thread running Python does at the
    end of a switch interval. The read-ahead thread comes back hundreds of times
    per chunk while this thread solves the previous chunk in Python, so with the
    default 5 ms much of its chunk went by waiting. Scheduling only: no number
    depends on it.
    """
    before = sys.getswitchinterval()
    if before <= READ_AHEAD_SWITCH_INTERVAL:  # short enough already: left alone (a set rounds it down)
        yield
        return
    sys.setswitchinterval(READ_AHEAD_SWITCH_INTERVAL)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def _shared_timings(timings: dict, res: dict) -> None:
    for key, value in res["timings"].items():
        timings[key] = timings.get(key, 0.0) + value


def solve_chunked(source, rows, spaces, *, solver, split, iou, iou_offsets, cache_rows, k=10, rng=None,
                  execution: Execution | None = None, manifest=None, progress=False, task_arrays=None, **options):
    """Solve each of ``spaces`` on the samples ``rows`` of ``source`` in chunks: one :class:`~qmsr_oracle.oracle.OracleRun` per space.

    Each chunk's samples are read once for all the spaces. ``iou`` and
    ``iou_offsets`` are the source's index (all its pairs); ``cache_rows``
    the cache's rows of ``rows``. ``execution`` (None: the context's) runs
    the chunks; its journal is opened with ``manifest`` plus the chunk plan. The results equal
    :func:`qmsr_oracle.oracle.solve_spaces` on the same samples, bit for bit.
    """

    ex = current() if execution is None else execution
    rows, spaces, offsets, plan, tasks = _prepare(
        source, rows, spaces, k=k, rng=rng, chunk_size=ex.chunk_size, solver=solver, iou_offsets=iou_offsets,
        journal=ex.journal, manifest=manifest, task_arrays=task_arrays, options=options)
    run_iou = np.asarray(iou)[ragged_rows(iou_offsets, rows)[0]]
    t0 = time.perf_counter()
    with _task_function(tasks, ex) as fn:
        results = map_chunks(fn, tasks, execution=ex, progress=progress,
                             label=f"{solver} {','.join(sp.name for sp in spaces)}")
    wall = time.perf_counter() - t0
    shared: dict = {}
    for res in results:
        _shared_timings(shared, res)
    runs = []
    for j, space in enumerate(spaces):
        out = _assemble(plan, results, j, rows, offsets, int(offsets[-1]), len(space.experts))
        # the chunks' read (and reduce) seconds are counted in the first space's timings
        timings: dict = dict(shared) if j == 0 else {}
        for res in results:
            for key, value in res[f"{j}:timings"].items():
                timings[key] = timings.get(key, 0.0) + value
        if j == 0:
            timings["chunks_wall"] = wall
        runs.append(finish_run(out, space=space, solver="fixed" if space.kind == "fixed" else solver, split=split,
                               rows=rows, iou=run_iou, offsets=offsets, timings=timings, options=options, k=k,
                               cache_rows=cache_rows))
    return runs


class _SpaceStream:
    """One space's results of a streamed solve, gathered chunk by chunk: per-sample arrays only.

    The per-pair weights and scores of a chunk go to the targets file (if
    any, :class:`qmsr_oracle.targets.TargetsStream`) and are dropped; the
    chunk's per-sample results and metrics (each depends on the sample's
    own pairs only) are kept, at the samples' positions.
    """

    def __init__(self, j, n, k, writer):
        self.j, self.n, self.k, self.writer = j, int(n), int(k), writer
        self.samples: dict = {}  # _SAMPLE key -> array [n], allocated when a chunk first brings it
        self.none: set = set()
        self.ndcg = np.full(self.n, np.nan)
        self.per_sample: dict | None = None
        self.scored = np.zeros(self.n, dtype=bool)
        self.n_tight = 0
        self.n_uncertified = 0
        self.timings: dict = {}

    def add(self, res, pos, pairs, runs, iou, offsets) -> None:

        j = self.j
        scores = np.ascontiguousarray(res[f"{j}:scores"], dtype=np.float64)
        t0 = time.perf_counter()
        if self.writer is not None:
            self.writer.put(pairs, res[f"{j}:weights"], scores, runs)
            t1 = time.perf_counter()
            self.timings["write"] = self.timings.get("write", 0.0) + (t1 - t0)
            t0 = t1
        for key in _SAMPLE:
            value = res.get(f"{j}:{key}")
            if value is None:
                self.none.add(key)
                continue
            value = np.asarray(value)
            if key not in self.samples:
                self.samples[key] = np.empty(self.n, dtype=value.dtype)
            self.samples[key][pos] = value
        self.n_tight += int(res[f"{j}:n_tight"] or 0)
        self.n_uncertified += int(res[f"{j}:n_uncertified"] or 0)
        self.ndcg[pos] = metrics.ndcg_at_k(scores, iou, offsets, k=self.k)
        per_sample, scored = metrics.evaluate_samples(scores, iou, offsets)
        if self.per_sample is None:
            self.per_sample = {key: np.full(self.n, np.nan) for key in per_sample}
        for key, values in per_sample.items():
            self.per_sample[key][pos] = values
        self.scored[pos] = scored
        self.timings["evaluate"] = self.timings.get("evaluate", 0.0) + (time.perf_counter() - t0)

    def out(self) -> dict:
        """The per-sample part of :func:`_assemble`'s dict (no per-pair arrays)."""
        out = {"weights": None, "scores": None, "n_tight": self.n_tight, "n_uncertified": self.n_uncertified}
        for key in _SAMPLE:
            if key in self.samples and key not in self.none:
                out[key] = self.samples[key]
            else:
                out[key] = np.zeros(self.n, dtype=bool) if key == "degenerate" else None
        return out

    def evaluated(self):

        per_sample = self.per_sample
        if per_sample is None:  # no samples
            per_sample = metrics.evaluate_samples(np.zeros(0), np.zeros(0), np.zeros(1, dtype=np.int64))[0]
        return self.ndcg, metrics.summarise(per_sample, self.scored)


def solve_streamed(source, rows, spaces, *, solver, split, iou, iou_offsets, cache_rows, outs=None, cache_path=None,
                   k=10, rng=None, execution: Execution | None = None, manifest=None, progress=False, **options):
    """:func:`solve_chunked` for the command line: each chunk's results written to the targets files as it arrives.

    ``outs``: a targets file per space (None: none for it). Each file is
    created at the start (inside the execution's journal's folder until
    complete, :meth:`~qmsr_oracle.execution.journal.Journal.partial`) with its per-pair
    datasets at their final size; every chunk's weights, ``rho``, ``q`` and
    scores are written at its pairs' rows as it finishes, in any order
    (:class:`qmsr_oracle.targets.TargetsStream`), and the chunk's metrics
    computed from its own pairs (each sample's depend on its pairs only),
    and the chunk dropped: the command's process holds one chunk's results
    and per-sample arrays, whatever the number of samples (issue 12 §4).
    The attributes and per-sample datasets are written at the end, and each
    file renamed to its path. Every dataset and attribute equals, bit for
    bit, ``write_targets(targets_of_run(run))`` of :func:`solve_chunked`'s
    run (the same chunk results, the same per-row arithmetic; the summary's
    means are taken over the joined per-sample values, as
    :func:`qmsr_oracle.metrics.evaluate` takes them).

    Returns one :class:`~qmsr_oracle.oracle.OracleRun` per space, with its
    per-sample results, summary and counts; its per-pair ``weights``,
    ``scores`` and ``iou`` are None (they are in the targets file).
    """

    import h5py  # loaded by a streamed solve only, not by `import qmsr_oracle.oracle`

    from qmsr_oracle.targets import TargetsStream  # h5py, as above

    ex = current() if execution is None else execution
    journal = ex.journal
    rows, spaces, offsets, plan, tasks = _prepare(
        source, rows, spaces, k=k, rng=rng, chunk_size=ex.chunk_size, solver=solver, iou_offsets=iou_offsets,
        journal=journal, manifest=manifest, task_arrays=None, options=options)
    iou = np.asarray(iou)
    outs = [None] * len(spaces) if outs is None else list(outs)
    if len(outs) != len(spaces):
        raise ValueError(f"{len(spaces)} spaces but {len(outs)} outputs")
    n_pairs = int(offsets[-1])
    with contextlib.ExitStack() as stack:
        streams = []
        for j, (space, out) in enumerate(zip(spaces, outs)):
            writer = None
            if out is not None:
                tmp = stack.enter_context(atomic_output(out, tmp=partial_path(journal, out, j)))
                f = stack.enter_context(h5py.File(tmp, "w"))  # closed before its rename (the stack unwinds in reverse)
                writer = TargetsStream(f, n_pairs, len(space.experts))
            streams.append(_SpaceStream(j, rows.size, k, writer))
        shared: dict = {}
        spaces_timings = [dict() for _ in spaces]

        def sink(i, res):
            pos = plan[i][0]
            pairs, sub = ragged_rows(offsets, pos)
            runs = row_runs(pairs)
            chunk_iou = iou[ragged_rows(iou_offsets, rows[pos])[0]]  # the chunk's pairs of the source's IoU
            _shared_timings(shared, res)
            for j, stream in enumerate(streams):
                for key, value in res[f"{j}:timings"].items():
                    spaces_timings[j][key] = spaces_timings[j].get(key, 0.0) + value
                stream.add(res, pos, pairs, runs, chunk_iou, sub)

        t0 = time.perf_counter()
        with _task_function(tasks, ex) as fn:
            map_chunks(fn, tasks, execution=ex, progress=progress,
                       label=f"{solver} {','.join(sp.name for sp in spaces)}", sink=sink)
        wall = time.perf_counter() - t0
        runs = []
        for j, (space, stream) in enumerate(zip(spaces, streams)):
            # the chunks' read (and reduce) seconds are counted in the first space's timings
            timings: dict = dict(shared) if j == 0 else {}
            for key, value in spaces_timings[j].items():
                timings[key] = timings.get(key, 0.0) + value
            if j == 0:
                timings["chunks_wall"] = wall
            timings["evaluate"] = stream.timings.get("evaluate", 0.0)
            run = finish_run(stream.out(), space=space, solver="fixed" if space.kind == "fixed" else solver,
                             split=split, rows=rows, iou=None, offsets=offsets, timings=timings, options=options, k=k,
                             cache_rows=cache_rows, evaluated=stream.evaluated())
            if stream.writer is not None:
                t1 = time.perf_counter()
                stream.writer.finish(run, cache_path=cache_path)
                timings["write"] = stream.timings.get("write", 0.0) + (time.perf_counter() - t1)
            runs.append(run)
    return runs


def _file_rows(stats, rows):
    """Rows of ``stats.backing``'s file holding the samples ``rows`` of ``stats`` (None: no file, or not all held)."""
    b = stats.backing
    if b is None:
        return None
    from qmsr_oracle.stats import held_rows  # h5py, as above

    file_rows = held_rows(b["sample_index"], b["n_samples"], stats.cache_samples(rows))
    return None if np.any(file_rows < 0) else file_rows


def solve_in_memory(stats, rows, spaces, *, solver, split, k=10, execution: Execution | None = None, progress=False,
                    rng=None, **options):
    """:func:`solve_chunked` over statistics in memory (a solve with ``Execution.chunked``).

    When the execution keeps a journal, this solve is its next step
    (:meth:`qmsr_oracle.execution.journal.Journal.next_part`).
    """

    ex = current() if execution is None else execution
    part = ex.journal.next_part() if ex.journal is not None else None
    rows = np.asarray(rows, dtype=np.int64)
    pair_rows, offsets = ragged_rows(stats.iou_offsets, rows)

    workers = ex.jobs > 1 or ex.backend == "dask"
    file_rows = _file_rows(stats, rows) if workers else None

    def task_arrays(pos):
        if file_rows is not None:  # the worker reads its rows of the statistics file itself (issue 12 §3)
            b = stats.backing
            return ("stats-file", {"path": b["path"], "size": b["size"], "mtime_ns": b["mtime_ns"],
                                   "rows": file_rows[pos]})
        r, sub = ragged_rows(offsets, pos)
        pr = pair_rows[r]
        return ("arrays", {"G": stats.gram[stats.pair_candidate[pr]], "a": stats.a[pr], "iou": stats.iou[pr],
                           "offsets": sub})

    return solve_chunked(None, rows, spaces, solver=solver, split=split, iou=stats.iou, iou_offsets=stats.iou_offsets,
                         cache_rows=stats.cache_samples(rows), k=k, rng=rng, execution=ex.replace(journal=part),
                         progress=progress, task_arrays=task_arrays,
                         manifest={"samples": [int(rows.size), int(rows.sum()) if rows.size else 0]}, **options)

