"""The certified top-k search: best DCG@k over the rankings a box of scores allows.

.. math::

    \\max_{t \\in \\prod_i [l_i, h_i]} \\ \\mathrm{DCG@k}(t)
    = \\max_{a \\in \\mathcal R} \\sum_{p=0}^{m-1} g_{a_p} d_p ,
    \\qquad m = \\min(k, n),

with :math:`\\mathcal R` the reachable top lists
(:mod:`solvers.topk.reachability`). :func:`solve_top_k` is a depth-first
branch and bound over positions on ``int`` bitmasks (:class:`_Search`:
pruning, bound, memo, exchange, pull-up, zero-gain, obligation and
canonical-order rules); when interval ends tie it hands over to
:mod:`solvers.topk.ties`. :func:`solve_top_k_batch` runs it over a ragged
batch, chunk by chunk, through the caller's ``map_chunks`` (serial in this
process by default; kernels start no pools), with the same numbers however
the chunks are run.
Each rule and why the rules compose: ``docs/theory/exact-oracle.md`` ("Search").

:class:`_Search` is the reference implementation; batches of
256 samples or more (the ``"search"`` entry of
:data:`solvers._jit.COMPILED_MIN_SIZE`; and every search once it is loaded)
run its numba-compiled twin, :mod:`solvers.topk._compiled` (the same lists,
node counts, statuses and value bits; issue 12 §2), imported when such a
search first runs. For a batch the compiled code also does the preparation
of each sample without a tie of interval ends; a sample with one goes
through :func:`_solve_one` (compiled pairwise search, Python tie search).
``compiled=True`` / ``False`` forces either (the tests and
``benchmarks/search_speed.py`` compare them).
"""

from __future__ import annotations

import math

import numpy as np

from solvers._jit import use_compiled
from solvers._validate import check_int, score_box
from solvers.dcg import dcg, discounts
from solvers.topk.bounds import _SAME, _bound, _complete, _first
from solvers.topk.reachability import _chain, _dominance
from solvers.topk.results import TopKBatchResult, TopKResult
from solvers.topk.ties import _shrink, _TieSearch

__all__ = ["solve_top_k", "solve_top_k_batch"]


#: A move of the list counts as strictly better only above this gain
#: (rounding of a sum of a few products of numbers <= 1 is far below it).
_STRICT = 1e-12


_DISCOUNT_LISTS: dict[int, list[float]] = {}


def _discount_list(m: int) -> list[float]:
    """``discounts(m).tolist()``, computed once per ``m``."""
    out = _DISCOUNT_LISTS.get(m)
    if out is None:
        out = _DISCOUNT_LISTS[m] = discounts(m).tolist()
    return list(out)


def _use_compiled(n_samples: int, compiled) -> bool:
    """Whether a search of ``n_samples`` samples runs compiled (``compiled``: True, False or None, automatic).

    None: the ``"search"`` entry of :data:`solvers._jit.COMPILED_MIN_SIZE`. A
    batch of a chunk (the default ``--chunk-size``, 256 samples) runs the
    compiled search even before numba is loaded in the process: its first
    use costs about 0.7 s (numba's import and set-up, the kernels loaded from
    numba's cache; ``benchmarks/search_speed.py``), the Python search about
    0.5 ms per paper-test sample. Smaller batches in a process that has not
    loaded it (``--help``-sized runs, tiny caches, single searches) use the
    Python search; the results are the same bit for bit either way.
    """
    return use_compiled(compiled, "search", n_samples)


_DISCOUNT_ARRAYS: dict[int, np.ndarray] = {}


def _discount_array(m: int) -> np.ndarray:
    """``discounts(m)`` (the doubles of :func:`_discount_list`), computed once per ``m``; read-only."""
    out = _DISCOUNT_ARRAYS.get(m)
    if out is None:
        out = _DISCOUNT_ARRAYS[m] = discounts(m)
        out.flags.writeable = False
    return out


def _masks_from_bool(rows: np.ndarray) -> list[int]:
    """Bitmask (Python int, bit j = column j) of each row of a 2-D bool array."""
    if rows.shape[1] == 0:
        return [0] * rows.shape[0]
    if rows.shape[1] <= 62:
        return (rows.astype(np.int64) @ (np.int64(1) << np.arange(rows.shape[1], dtype=np.int64))).tolist()
    packed = np.packbits(rows, axis=1, bitorder="little")
    return [int.from_bytes(r.tobytes(), "little") for r in packed]


# --------------------------------------------------------------------------
# the search
# --------------------------------------------------------------------------


def _solve_one(lo: np.ndarray, hi: np.ndarray, gain: np.ndarray, k: int, max_nodes: int, *, shrink=True,
               compiled=False):
    """(status, order, n_nodes) for validated float64 inputs.

    ``compiled``: the pairwise search runs :func:`solvers.topk._compiled.search`
    (else :class:`_Search`, the reference; the same results bit for bit).
    """
    n = lo.size
    m = min(k, n)
    if m == 0:
        return "optimal", np.zeros(0, dtype=np.int64), 0
    lo_sorted = np.sort(lo)
    right = np.searchsorted(lo_sorted, hi, side="right")
    # strict dominators (lo_y > hi_x) are at most the dominators, and a
    # dominator's strict dominators are strict dominators of x: the items
    # with fewer than m strict dominators hold every candidate and all of
    # their dominators
    sup = np.flatnonzero(n - right < m)
    dom = _dominance(lo[sup], hi[sup])
    keep = np.flatnonzero(dom.sum(axis=0) < m)
    cand = sup[keep]
    # local index = rank by gain (descending, ties by index)
    rank = np.lexsort((cand, -gain[cand]))
    cand = cand[rank]
    sel = keep[rank]
    dc = dom[sel[:, None], sel[None, :]]  # the kept rows and columns, in rank order
    fill = np.lexsort((cand, -lo[cand]))  # local indices by (-lo, index)
    # a tie: some candidate's upper end equals another item's lower end
    n_equal = right[cand] - np.searchsorted(lo_sorted, hi[cand], side="left")
    if compiled:
        from solvers.topk import _compiled  # numba: imported when a compiled search first runs

        dct = np.ascontiguousarray(dc.T)
        local, n_local, nodes, stopped = _compiled.search(
            gain[cand], _compiled.words_from_bool(dct), _compiled.words_from_bool(dc), fill.astype(np.int64),
            m, _discount_array(m), max_nodes, _STRICT, _SAME)
        local = local[:n_local]
        pred = gains = None  # the tie search's Python forms, made when it needs them
    else:
        pred = _masks_from_bool(np.ascontiguousarray(dc.T))  # pred[x]: dominators of x
        gains = gain[cand].tolist()
        succ = _masks_from_bool(dc)  # succ[y]: items y dominates
        local, nodes, stopped = _Search(gains, pred, succ, fill.tolist(), m, _discount_list(m), max_nodes).run()
    order = cand[np.asarray(local, dtype=np.int64)].astype(np.int64)
    if np.any(n_equal - (lo[cand] == hi[cand]) > 0) and _chain(lo, hi, order)[-1] is not None:
        if pred is None:
            pred = _masks_from_bool(np.ascontiguousarray(dc.T))
            gains = gain[cand].tolist()
        fill = fill.tolist()
        disc = _discount_list(m)
        # ties: the pairwise search solved a relaxation (its value bounds the
        # optimum) and its list breaks a tight pair
        ub = math.inf if stopped else dcg(gain, order)
        incumbent = None
        if shrink:
            # a restriction: intervals shrunk by less than any gap forbid
            # every tight pair; its lists are reachable here
            _, lower, more = _solve_one(*_shrink(lo, hi), gain, k, max(max_nodes - nodes, 1), shrink=False,
                                        compiled=compiled)
            nodes += more
            if dcg(gain, lower) >= ub - _SAME:  # ub is finite: the relaxation was certified
                return "optimal", lower, nodes
            where = {int(c): j for j, c in enumerate(cand)}
            incumbent = [where[int(c)] for c in lower]
        # search the exact chains
        tie = _TieSearch(lo, hi, cand, gains, pred, fill, m, disc, max(max_nodes - nodes, 1), ub, incumbent)
        local, more, stopped = tie.run()
        nodes += more
        order = cand[np.asarray(local, dtype=np.int64)].astype(np.int64)
    return ("node_limit" if stopped else "optimal"), order, nodes


class _Search:
    """Branch and bound without ties: precedence = dominators placed first."""

    def __init__(self, gains, pred, succ, fill, m, disc, max_nodes):
        self.g, self.pred, self.succ, self.fill = gains, pred, succ, fill
        self.m, self.disc, self.max_nodes = m, disc, max_nodes
        self.nc = len(gains)
        self.full = (1 << self.nc) - 1
        self.positive = sum(1 << j for j, gj in enumerate(gains) if gj > 0.0)

    def _greedy(self):
        """Available item of largest gain at each step (the incumbent)."""
        g, pred, disc = self.g, self.pred, self.disc
        mask, val, path = 0, 0.0, []
        for pos in range(self.m):
            if not (self.positive & ~mask):
                break
            rem = self.full & ~mask
            r = rem
            while r:
                low = r & -r
                j = low.bit_length() - 1
                if not pred[j] & rem:
                    break
                r ^= low
            path.append(j)
            mask |= 1 << j
            val += g[j] * disc[pos]
        return val, _complete(path, mask, self.fill, self.m)

    def run(self):
        g, pred, succ, disc, m, nc = self.g, self.pred, self.succ, self.disc, self.m, self.nc
        full, positive, max_nodes = self.full, self.positive, self.max_nodes
        # zero-gain items dominating no positive item are never branched on
        relevant = positive | sum(1 << j for j in range(nc) if not (positive >> j) & 1 and succ[j] & positive)
        # items of strictly larger gain (a prefix of the gain order)
        higher, start = [0] * nc, 0
        for j in range(nc):
            while g[start] > g[j]:
                start += 1
            higher[j] = (1 << start) - 1
        # a positive item that dominates no relevant item can only leave the
        # list without breaking it: it creates obligations (see the notes)
        loose = [bool(g[j] > 0.0 and not succ[j] & relevant) for j in range(nc)]
        all_slots = (1 << m) - 1
        last_pos = m - 1
        ddisc = [disc[r] - disc[r + 1] for r in range(m - 1)]
        best_val, best = -math.inf, None
        memo: dict[int, float] = {}
        memo_last: dict[tuple[int, int], float] = {}
        path = [0] * m
        where = [0] * nc  # position of each placed item
        nodes = 0
        stopped = False

        def dfs(pos, mask, val, pending, owe, avail):
            nonlocal best_val, best, nodes, stopped
            nodes += 1
            if nodes > max_nodes:
                stopped = True
                return
            rem = full & ~mask
            rem_pos = positive & rem
            if pos == m or not rem_pos:
                if val > best_val:
                    best_val, best = val, _complete(path[:pos], mask, self.fill, self.m)
                return
            if pos:
                x = path[pos - 1]
                g_x, x_bit = g[x], 1 << x
            else:
                x, g_x, x_bit = nc, -1.0, 0
            # memo: a set reached before with a strictly better value, or
            # with as good a value and the same last item (the rules then
            # treat both alike), has nothing better below it
            here = memo.get(mask)
            if here is not None and here > val + _SAME:
                return
            key = (mask, x)
            prev = memo_last.get(key)
            if prev is not None and prev >= val:
                return
            memo_last[key] = val
            if here is None or val > here:
                memo[mask] = val
            top = g[(rem & -rem).bit_length() - 1]
            children = []
            q = avail
            while q:
                low = q & -q
                q ^= low
                j = low.bit_length() - 1
                pj = pred[j]
                gj = g[j]
                if gj > 0.0:
                    if pending & ~pj:
                        continue  # a zero placed earlier would sink below j: strictly better
                    # pull-up: moving j up to position r (after its last dominator)
                    # changes the value by sum_{r'>=r} (g_j - g_{a_r'}) (d_r' - d_r'+1)
                    first = 0
                    d = pj
                    while d:
                        lowd = d & -d
                        d ^= lowd
                        w = where[lowd.bit_length() - 1] + 1
                        if w > first:
                            first = w
                    acc = 0.0
                    r = pos - 1
                    while r >= first:
                        acc += (gj - g[path[r]]) * ddisc[r]
                        if acc > _STRICT:
                            break
                        r -= 1
                    if acc > _STRICT or (gj == g_x and j < x and not pj & x_bit):
                        continue  # (equal gains: adjacent independent items in index order)
                    owe2 = (owe | (avail & higher[j])) if loose[j] else owe
                    owe2 &= ~low
                    if owe2 and owe2.bit_count() > last_pos - pos:
                        continue  # an item passed over for j could no longer be listed
                    child = (j, val + gj * disc[pos], 0, owe2)
                    if gj >= top or pos == last_pos:
                        children = [child]  # exchange rule: the only branch
                        break
                    children.append(child)
                elif succ[j] & rem_pos:
                    if (owe and owe.bit_count() > last_pos - pos) or (g_x == 0.0 and j < x and not pj & x_bit):
                        continue  # (adjacent independent zeros in index order)
                    children.append((j, val, (pending & ~pj) | low, owe))
                    if pos == last_pos:
                        break  # nothing positive fits the last slot: any item ends it
            # children by decreasing bound: good lists early, and the rest pruned
            scored = []
            for c in children:
                rem2 = rem & ~(1 << c[0])
                scored.append((_bound(g, pred, disc, pos + 1, rem2, positive & rem2, c[1], all_slots), c))
            if len(scored) > 1:
                scored.sort(key=_first, reverse=True)
            for cb, (j, v2, p2, o2) in scored:
                if cb <= best_val:
                    break
                path[pos] = j
                where[j] = pos
                dfs(pos + 1, mask | (1 << j), v2, p2, o2, _unlock(j, avail, rem & ~(1 << j)))
                if stopped:
                    return

        relevant_succ = [succ[j] & relevant for j in range(nc)]

        def _unlock(j, avail, rem2):
            """Available relevant items once ``j`` is placed."""
            out = avail & ~(1 << j)
            q = relevant_succ[j] & rem2
            while q:
                low = q & -q
                q ^= low
                if not pred[low.bit_length() - 1] & rem2:
                    out |= low
            return out

        avail0 = sum(1 << j for j in range(nc) if (relevant >> j) & 1 and not pred[j])
        dfs(0, 0, 0.0, 0, 0, avail0)
        if best is None:  # stopped before the first leaf
            best_val, best = self._greedy()
        return best, nodes, stopped


def _solve_top_k_iv(lo, hi, gain, k, max_nodes):
    lo, hi, gain = score_box(lo, hi, gain)
    k = check_int(k, "k", low=1)
    max_nodes = check_int(max_nodes, "max_nodes", low=1)
    return lo, hi, gain, k, max_nodes


def solve_top_k(lo, hi, gain, *, k: int = 10, max_nodes: int = 10_000_000,
                compiled: bool | None = None) -> TopKResult:
    """Best DCG@k over the rankings the score intervals allow (exact).

    .. math::

        \\max_{t_i \\in [l_i, h_i]} \\sum_{p=0}^{\\min(k,n)-1}
        \\frac{g_{a_p(t)}}{\\log_2(p + 2)},

    with :math:`a(t)` the ranking of ``t`` (descending, ties by index).
    Branch and bound with pruning, memo and the exchange rules of the
    module notes; certified optimal unless ``max_nodes`` is reached.

    Parameters
    ----------
    lo, hi : array_like, shape (n,)
        Score interval of each candidate, ``lo <= hi``, finite.
    gain : array_like, shape (n,)
        Gains (IoU), ``>= 0``, finite.
    k : int, default 10
        Cut-off of DCG@k.
    max_nodes : int, default 10_000_000
        Search nodes after which the best list found so far is returned
        with status ``"node_limit"``.
    compiled : bool or None, default None
        True: the compiled pairwise search (:func:`solvers.topk._compiled.search`);
        False: the Python one; None: the compiled one once it is loaded in
        this process (as :func:`solve_top_k_batch` for one sample). The same
        result either way.

    Returns
    -------
    TopKResult
        ``status``, ``value`` (DCG@k of ``order``), ``order`` (the top list,
        length ``min(k, n)``) and ``n_nodes``.

    Examples
    --------
    Item 1 (gain 1.0) needs item 0 (gain 0) above it. Greedy by gain puts
    item 2 (gain 0.6) first and reaches DCG 0.6; the optimum lists item 0
    then item 1, :math:`1 / \\log_2 3 \\approx 0.631`:

    >>> import numpy as np
    >>> res = solve_top_k([0.5, 0.0, 0.0], [0.6, 0.4, 0.55], [0.0, 1.0, 0.6], k=2)
    >>> res.order.tolist(), round(res.value, 4)
    ([0, 1], 0.6309)
    """
    lo, hi, gain, k, max_nodes = _solve_top_k_iv(lo, hi, gain, k, max_nodes)
    status, order, nodes = _solve_one(lo, hi, gain, k, max_nodes, compiled=_use_compiled(1, compiled))
    return TopKResult(status=status, value=dcg(gain, order), order=order, n_nodes=nodes)


# --------------------------------------------------------------------------
# batch
# --------------------------------------------------------------------------


def _solve_chunk(lo, hi, gain, offsets, k, max_nodes, compiled):
    """One chunk's samples: (status codes, values, nodes, list lengths, concatenated lists).

    Status codes are :mod:`solvers.topk._compiled`'s (0 optimal, 1 node
    limit). ``compiled``: :func:`solvers.topk._compiled.solve_chunk`, with
    the samples it hands back (ties of interval ends) through
    :func:`_solve_one`; else :func:`_solve_one` with the Python search for
    every sample (the reference).
    """
    lo, hi, gain = (np.ascontiguousarray(x, dtype=np.float64) for x in (lo, hi, gain))
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    n_samples = offsets.size - 1
    room = np.minimum(np.diff(offsets), k)
    order_at = np.zeros(n_samples + 1, dtype=np.int64)
    np.cumsum(room, out=order_at[1:])
    if compiled:
        from solvers.topk import _compiled  # numba: imported when a compiled search first runs

        ms = np.unique(room[room > 0])
        disc_at = np.zeros(int(ms[-1]) + 1 if ms.size else 1, dtype=np.int64)
        disc_at[ms] = np.concatenate([[0], np.cumsum(ms)[:-1]]).astype(np.int64)
        disc_flat = np.concatenate([_discount_array(int(m)) for m in ms]) if ms.size else np.zeros(0)
        status, value, nodes, length, order = _compiled.solve_chunk(
            lo, hi, gain, offsets, k, max_nodes, disc_flat, disc_at, order_at, _STRICT, _SAME)
        todo = np.flatnonzero(status == _compiled.NEEDS_PYTHON)
    else:
        status = np.zeros(n_samples, dtype=np.int8)
        value = np.zeros(n_samples, dtype=np.float64)
        nodes = np.zeros(n_samples, dtype=np.int64)
        length = np.zeros(n_samples, dtype=np.int64)
        order = np.zeros(order_at[-1], dtype=np.int64)
        todo = range(n_samples)
    for s in todo:
        r0, r1 = offsets[s], offsets[s + 1]
        g = gain[r0:r1]
        st, o, nodes[s] = _solve_one(lo[r0:r1], hi[r0:r1], g, k, max_nodes, compiled=compiled)
        status[s] = 1 if st == "node_limit" else 0
        value[s] = dcg(g, o)
        length[s] = o.size
        order[order_at[s]:order_at[s] + o.size] = o
    if np.any(length != room):  # lists shorter than min(k, n): close the gaps
        order = np.concatenate([order[order_at[s]:order_at[s] + length[s]] for s in range(n_samples)] or
                               [np.zeros(0, dtype=np.int64)])
    return status, value, nodes, length, order


def _solve_chunk_task(task: tuple):
    """:func:`_solve_chunk` of one task ``(lo, hi, gain, offsets, k, max_nodes, compiled)``.

    Module-level and of plain data (arrays, ints, a bool), so a caller's
    ``map_chunks`` may run it in another process.
    """
    return _solve_chunk(*task)


def _solve_top_k_batch_iv(lo, hi, gain, offsets, k, max_nodes, map_chunks):
    lo, hi, gain = score_box(lo, hi, gain)
    try:
        off = np.asarray(offsets)
    except (TypeError, ValueError):
        raise TypeError(f"`offsets` must be a 1-D integer array; found {type(offsets).__name__}") from None
    if off.ndim != 1 or off.size == 0 or not np.issubdtype(off.dtype, np.integer):
        raise ValueError(f"`offsets` must be a non-empty 1-D integer array; found dtype {off.dtype}, shape {off.shape}")
    off = off.astype(np.int64)
    if off[0] != 0 or off[-1] != lo.size:
        raise ValueError(f"`offsets` must start at 0 and end at len(lo) = {lo.size}; found {off[0]} and {off[-1]}")
    bad = np.flatnonzero(np.diff(off) < 0)
    if bad.size:
        raise ValueError(f"`offsets` must be non-decreasing; found {off[bad[0]]} > {off[bad[0] + 1]} at row {bad[0]}")
    k = check_int(k, "k", low=1)
    max_nodes = check_int(max_nodes, "max_nodes", low=1)
    if map_chunks is not None and not callable(map_chunks):
        raise TypeError(f"`map_chunks` must be None or a callable map_chunks(fn, tasks); found {map_chunks!r}")
    return lo, hi, gain, off, k, max_nodes


def solve_top_k_batch(lo, hi, gain, offsets, *, k: int = 10, progress: bool = False, max_nodes: int = 10_000_000,
                      compiled: bool | None = None, map_chunks=None) -> TopKBatchResult:
    """:func:`solve_top_k` on every sample of a ragged batch.

    Parameters
    ----------
    lo, hi, gain : array_like, shape (n_pairs,)
        Concatenated per-candidate intervals and gains.
    offsets : array_like of int, shape (n_samples + 1,)
        Sample ``s`` owns rows ``offsets[s]:offsets[s + 1]``; starts at 0,
        non-decreasing, ends at ``n_pairs``.
    k : int, default 10
    progress : bool, default False
        A tqdm bar on stderr (per chunk; with a ``map_chunks``, filled when
        it returns).
    max_nodes : int, default 10_000_000
        Per-sample node limit.
    compiled : bool or None, default None
        True runs the compiled search, False the Python reference (the same
        results bit for bit, some 10 times slower; for tests and
        benchmarks); None, the compiled one for batches of 256 samples or
        more (``"search"`` in :data:`solvers._jit.COMPILED_MIN_SIZE`), or once
        it is loaded.
    map_chunks : callable or None, default None
        How the chunks of samples run: ``map_chunks(fn, tasks)`` must return
        ``[fn(t) for t in tasks]``, in task order, however it runs them (a
        pool of worker processes, Dask, a journal); ``fn`` is a module-level
        function and each task a tuple of arrays and numbers, both picklable.
        None: one after the other in this process. The chunks and the result
        do not depend on it.

    Returns
    -------
    TopKBatchResult
        Per-sample ``status``, ``value`` and ``n_nodes``; the top lists in
        ``order`` (local indices) split by ``order_offsets``.
    """
    lo, hi, gain, off, k, max_nodes = _solve_top_k_batch_iv(lo, hi, gain, offsets, k, max_nodes, map_chunks)
    n_samples = off.size - 1
    compiled = _use_compiled(n_samples, compiled)
    from tqdm.auto import tqdm  # start-up: tqdm is not loaded by `--help` nor by small imports

    # (the compiled search: one chunk per 1,000 samples, its per-chunk set-up is in Python)
    n_chunks = min(n_samples, -(-n_samples // 1000) if compiled else 100)
    bounds = np.linspace(0, n_samples, n_chunks + 1).round().astype(np.int64)
    tasks = []
    for c0, c1 in zip(bounds[:-1], bounds[1:]):
        r0, r1 = off[c0], off[c1]
        tasks.append((lo[r0:r1], hi[r0:r1], gain[r0:r1], off[c0:c1 + 1] - r0, k, max_nodes, compiled))
    bar = tqdm(total=len(tasks), desc="top-k search", unit="chunk", disable=not progress, leave=False)
    if map_chunks is None:
        results = []
        for task in tasks:
            results.append(_solve_chunk_task(task))
            bar.update(1)
    else:
        results = list(map_chunks(_solve_chunk_task, tasks))
        if len(results) != len(tasks):
            raise ValueError(f"`map_chunks` must return one result per task ({len(tasks)}); found {len(results)}")
        bar.update(len(tasks))
    bar.close()
    if not results:
        results = [_solve_chunk(lo[:0], hi[:0], gain[:0], off[:1], k, max_nodes, False)]
    status, value, nodes, lengths, order = (np.concatenate([r[i] for r in results]) for i in range(5))
    order_offsets = np.zeros(n_samples + 1, dtype=np.int64)
    np.cumsum(lengths, out=order_offsets[1:])
    return TopKBatchResult(
        status=np.where(status == 1, "node_limit", "optimal").astype("<U10"),
        value=value.astype(np.float64, copy=False),
        order_offsets=order_offsets,
        order=order.astype(np.int64, copy=False),
        n_nodes=nodes.astype(np.int64, copy=False),
    )
