"""The no-tie top-k search compiled with numba: :class:`solvers.topk.search._Search`, bit for bit.

Issue 12 §2 (the floor): the pure-Python branch and bound spends some 10 us
of interpreter time per node. This module runs the same search as machine
code (numba, a well-kept JIT for numerical Python; :data:`solvers._jit.NJIT_SEARCH`,
no ``fastmath``, no threads, the GIL released), with the same rules in the
same order, so every sample gets the same ``order``, the same ``n_nodes``
and the same status, and the values, summed in the same order, the same bits:

* :func:`search` is :meth:`_Search.run` (pruning by :func:`_bound`, memo and
  memo-last, the exchange rule, pull-up with ``_STRICT``, zero gains,
  obligations ``owe``, the canonical order of equal gains and of zeros,
  ``_unlock``, the children sorted *stably* by decreasing bound, the node
  count and the ``max_nodes`` stop, the greedy list when it stops before the
  first leaf, :func:`~solvers.topk.bounds._complete`).
* :func:`solve_chunk` is :func:`solvers.topk.search._solve_one` followed by
  :func:`solvers.dcg.dcg` over the samples of a ragged chunk, for samples
  without a tie of interval ends; a sample with one (``h_x = l_y``, ``y !=
  x``, for an item ``x`` with fewer than ``m`` strict dominators: the case
  :mod:`solvers.topk.ties` handles, and a few more) is returned with status
  :data:`NEEDS_PYTHON` and solved by the caller with ``_solve_one``.
  Without ties the candidates are exactly the items with fewer than ``m``
  strict dominators, so no pairwise dominance count is needed.

The Python search keeps unbounded ``int`` bitmasks; here a set of local items
is ``W = ceil(nc / 64)`` ``int64`` words (bit ``j % 64`` of word ``j // 64``),
with no cap on ``nc``; the two memo dictionaries are one open-addressing hash
table keyed by (mask words, tag): tag ``x`` (the last item, ``nc`` at the
root) for memo-last, ``nc + 1`` for memo. The discounts are passed in,
computed by numpy (:func:`solvers.dcg.discounts`), so no ``log2`` of another
math library enters the numbers.

Imported only when a search runs (``qmsr-oracle --help`` loads no numba).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from solvers._jit import NJIT_SEARCH, NJIT_SEARCH_INLINE

__all__ = ["NEEDS_PYTHON", "NODE_LIMIT", "OPTIMAL", "search", "solve_chunk", "words_from_bool"]

#: Status codes of :func:`solve_chunk`.
OPTIMAL, NODE_LIMIT, NEEDS_PYTHON = 0, 1, 2


@intrinsic
def _popc(typingctx, x):
    """Number of set bits of a 64-bit integer (LLVM ``ctpop``)."""
    if not (isinstance(x, types.Integer) and x.bitwidth == 64):
        return None

    def codegen(context, builder, signature, args):
        return builder.ctpop(args[0])

    return types.int64(x), codegen


@intrinsic
def _ctz(typingctx, x):
    """Index of the lowest set bit of a non-zero 64-bit integer (LLVM ``cttz``)."""
    if not (isinstance(x, types.Integer) and x.bitwidth == 64):
        return None

    def codegen(context, builder, signature, args):
        return builder.cttz(args[0], ir.Constant(ir.IntType(1), 0))

    return types.int64(x), codegen


def words_from_bool(rows: np.ndarray) -> np.ndarray:
    """``int64[n, ceil(c / 64)]`` words of a 2-D bool array ``[n, c]`` (bit ``j % 64`` of word ``j // 64``)."""
    n, c = rows.shape
    w = max((c + 63) // 64, 1)
    packed = np.zeros((n, 8 * w), dtype=np.uint8)
    if c:
        packed[:, :(c + 7) // 8] = np.packbits(rows, axis=1, bitorder="little")
    return np.ascontiguousarray(packed).view("<i8").astype(np.int64, copy=False).reshape(n, w)


# --------------------------------------------------------------------------
# small bitset helpers (W words)
# --------------------------------------------------------------------------


@njit(**NJIT_SEARCH_INLINE)
def _bit(a, j):
    return (a[j >> 6] >> (j & 63)) & 1


@njit(**NJIT_SEARCH_INLINE)
def _any_and(a, b):
    for w in range(a.size):
        if a[w] & b[w]:
            return True
    return False


@njit(**NJIT_SEARCH_INLINE)
def _any_andnot(a, b):
    """``a & ~b`` non-empty."""
    for w in range(a.size):
        if a[w] & ~b[w]:
            return True
    return False


@njit(**NJIT_SEARCH_INLINE)
def _popc_and(a, b):
    c = 0
    for w in range(a.size):
        c += _popc(a[w] & b[w])
    return c


@njit(**NJIT_SEARCH_INLINE)
def _popc_all(a):
    c = 0
    for w in range(a.size):
        c += _popc(a[w])
    return c


@njit(**NJIT_SEARCH_INLINE)
def _prefix_word(start, w):
    """Word ``w`` of the mask of bits ``0 .. start - 1``."""
    lo = w * 64
    if start >= lo + 64:
        return np.int64(-1)
    if start <= lo:
        return np.int64(0)
    return (np.int64(1) << (start - lo)) - 1


@njit(**NJIT_SEARCH_INLINE)
def _next_set(a, r, n_bits):
    """Lowest set bit of ``a`` at or after ``r`` (-1: none)."""
    if r >= n_bits:
        return -1
    w = r >> 6
    word = a[w] & (np.int64(-1) << (r & 63))
    while True:
        if word:
            return (w << 6) + _ctz(word)
        w += 1
        if w >= a.size:
            return -1
        word = a[w]


@njit(**NJIT_SEARCH_INLINE)
def _hash_slot(keys, tags, mask, tag):
    """Slot of (mask, tag) in the open-addressing table: where it is, or the empty slot it would take."""
    h = tag * np.int64(-7046029254386353131)  # 0x9E3779B97F4A7C15
    for w in range(mask.size):
        h = (h ^ mask[w]) * np.int64(-4658895280553007687)  # 0xBF58476D1CE4E5B9
        h ^= h >> 29
    cap1 = tags.size - 1
    i = h & cap1
    while True:
        t = tags[i]
        if t < 0:
            return i
        if t == tag:
            same = True
            for w in range(mask.size):
                if keys[i, w] != mask[w]:
                    same = False
                    break
            if same:
                return i
        i = (i + 1) & cap1


@njit(**NJIT_SEARCH)
def _grown(keys, tags, vals):
    """The table with twice the slots, every entry re-inserted."""
    cap, width = keys.shape
    keys2 = np.zeros((2 * cap, width), dtype=np.int64)
    tags2 = np.full(2 * cap, -1, dtype=np.int64)
    vals2 = np.zeros(2 * cap, dtype=np.float64)
    for i in range(cap):
        if tags[i] >= 0:
            s = _hash_slot(keys2, tags2, keys[i], tags[i])
            keys2[s] = keys[i]
            tags2[s] = tags[i]
            vals2[s] = vals[i]
    return keys2, tags2, vals2


@njit(**NJIT_SEARCH)
def _complete(prefix, n_prefix, mask, fill, m, out):
    """:func:`solvers.topk.bounds._complete` into ``out``; returns its length."""
    n = 0
    for p in range(n_prefix):
        out[n] = prefix[p]
        n += 1
    for i in range(fill.size):
        if n == m:
            break
        j = fill[i]
        if not _bit(mask, j):
            out[n] = j
            n += 1
    return n


@njit(**NJIT_SEARCH)
def _bound(g, pred, disc, pos, rem, rem_pos, skip, val, m, free):
    """:func:`solvers.topk.bounds._bound` at ``pos`` of the state ``rem`` less item ``skip``.

    ``rem_pos`` is the parent's positive remaining set (``skip`` is left out
    of it and of every ``pred & rem`` count); ``free`` is scratch space.
    Items are taken in increasing index (decreasing gain) and the sum runs
    in that order, as in the Python.
    """
    for w in range(free.size):
        free[w] = _prefix_word(m, w) & ~_prefix_word(pos, w)
    n_free = m - pos if m > pos else 0
    b = val
    s_word, s_bit = skip >> 6, np.int64(1) << (skip & 63)
    for w in range(rem_pos.size):
        q = rem_pos[w]
        if w == s_word:
            q &= ~s_bit
        while q:
            if n_free == 0:
                return b
            j = (w << 6) + _ctz(q)
            q &= q - 1
            pj = pred[j]
            release = pos + _popc_and(pj, rem) - ((pj[s_word] >> (skip & 63)) & 1)
            slot = _next_set(free, release, m)
            if slot >= 0:
                free[slot >> 6] ^= np.int64(1) << (slot & 63)
                n_free -= 1
                b += g[j] * disc[slot]
    return b


@njit(**NJIT_SEARCH)
def _unlock(j, avail, rem, pred, relevant_succ, out):
    """Available relevant items once ``j`` is placed (``rem`` still holds ``j``), into ``out``."""
    jw, jb = j >> 6, np.int64(1) << (j & 63)
    for w in range(out.size):
        out[w] = avail[w]
    out[jw] &= ~jb
    rs = relevant_succ[j]
    for w in range(out.size):
        q = rs[w] & rem[w]
        if w == jw:
            q &= ~jb
        while q:
            y = (w << 6) + _ctz(q)
            q &= q - 1
            py = pred[y]
            free = True
            for v in range(out.size):
                r2 = rem[v]
                if v == jw:
                    r2 &= ~jb
                if py[v] & r2:
                    free = False
                    break
            if free:
                out[w] |= np.int64(1) << (y & 63)


@njit(**NJIT_SEARCH)
def _greedy(g, pred, fill, m, positive, full, out):
    """:meth:`_Search._greedy`'s list (the available item of largest gain at each step) into ``out``."""
    nw = full.size
    mask = np.zeros(nw, dtype=np.int64)
    rem = np.zeros(nw, dtype=np.int64)
    path = np.zeros(m, dtype=np.int64)
    n_path = 0
    for _pos in range(m):
        if not _any_andnot(positive, mask):
            break
        for w in range(nw):
            rem[w] = full[w] & ~mask[w]
        j = -1
        found = False
        for w in range(nw):
            q = rem[w]
            while q:
                j = (w << 6) + _ctz(q)
                q &= q - 1
                if not _any_and(pred[j], rem):
                    found = True
                    break
            if found:
                break
        path[n_path] = j
        n_path += 1
        mask[j >> 6] |= np.int64(1) << (j & 63)
    return _complete(path, n_path, mask, fill, m, out)


@njit(**NJIT_SEARCH)
def search(g, pred, succ, fill, m, disc, max_nodes, strict, same):
    """:meth:`solvers.topk.search._Search.run`: (local list, its length, nodes, stopped).

    ``g`` float64[nc] (decreasing), ``pred``/``succ`` int64[nc, W] (the
    dominators of each item / the items it dominates), ``fill`` int64[nc]
    (local indices in ``(-lo, index)`` order), ``disc`` = ``discounts(m)``,
    ``strict`` = ``_STRICT``, ``same`` = ``_SAME``.
    """
    nc, nw = pred.shape
    out = np.full(m, -1, dtype=np.int64)
    full = np.zeros(nw, dtype=np.int64)
    positive = np.zeros(nw, dtype=np.int64)
    for j in range(nc):
        full[j >> 6] |= np.int64(1) << (j & 63)
        if g[j] > 0.0:
            positive[j >> 6] |= np.int64(1) << (j & 63)
    # zero-gain items dominating no positive item are never branched on
    relevant = positive.copy()
    for j in range(nc):
        if not _bit(positive, j) and _any_and(succ[j], positive):
            relevant[j >> 6] |= np.int64(1) << (j & 63)
    # items of strictly larger gain: bits 0 .. higher[j] - 1
    higher = np.zeros(nc, dtype=np.int64)
    start = 0
    for j in range(nc):
        while g[start] > g[j]:
            start += 1
        higher[j] = start
    loose = np.zeros(nc, dtype=np.bool_)
    relevant_succ = np.zeros((nc, nw), dtype=np.int64)
    for j in range(nc):
        loose[j] = g[j] > 0.0 and not _any_and(succ[j], relevant)
        for w in range(nw):
            relevant_succ[j, w] = succ[j, w] & relevant[w]
    last_pos = m - 1
    ddisc = np.zeros(max(m - 1, 1), dtype=np.float64)
    for r in range(m - 1):
        ddisc[r] = disc[r] - disc[r + 1]
    # per-depth state
    mask = np.zeros((m + 1, nw), dtype=np.int64)
    pend = np.zeros((m + 1, nw), dtype=np.int64)
    owe = np.zeros((m + 1, nw), dtype=np.int64)
    avail = np.zeros((m + 1, nw), dtype=np.int64)
    rem = np.zeros((m + 1, nw), dtype=np.int64)
    rem_pos = np.zeros((m + 1, nw), dtype=np.int64)
    val = np.zeros(m + 1, dtype=np.float64)
    path = np.zeros(m, dtype=np.int64)
    where = np.zeros(nc, dtype=np.int64)
    free = np.zeros((m + 63) // 64, dtype=np.int64)
    # the children of the open nodes, stacked (depth pos: base[pos] .. base[pos] + cnt[pos])
    cap = 4 * nc + 16
    cj = np.zeros(cap, dtype=np.int64)
    cv = np.zeros(cap, dtype=np.float64)
    cb = np.zeros(cap, dtype=np.float64)
    base = np.zeros(m + 1, dtype=np.int64)
    cnt = np.zeros(m + 1, dtype=np.int64)
    nxt = np.zeros(m + 1, dtype=np.int64)
    # memo (tag nc + 1) and memo-last (tag x) in one table
    keys = np.zeros((256, nw), dtype=np.int64)
    tags = np.full(256, -1, dtype=np.int64)
    vals = np.zeros(256, dtype=np.float64)
    n_keys = 0
    memo_tag = nc + 1
    best_val = -np.inf
    n_best = -1
    nodes = 0
    stopped = False
    for j in range(nc):
        if _bit(relevant, j) and not _any_and(pred[j], full):
            avail[0, j >> 6] |= np.int64(1) << (j & 63)
    pos = 0
    enter = True
    while pos >= 0:
        if enter:
            enter = False
            nodes += 1
            if nodes > max_nodes:
                stopped = True
                break
            mk, rm, rp = mask[pos], rem[pos], rem_pos[pos]
            for w in range(nw):
                rm[w] = full[w] & ~mk[w]
                rp[w] = positive[w] & rm[w]
            v = val[pos]
            if pos == m or not _any_and(rp, rp):
                if v > best_val:
                    best_val = v
                    n_best = _complete(path, pos, mk, fill, m, out)
                pos -= 1
                continue
            if pos:
                x = path[pos - 1]
                g_x = g[x]
            else:
                x = nc
                g_x = -1.0
            # memo: a set reached before with a strictly better value, or
            # with as good a value and the same last item, has nothing better below it
            s_here = _hash_slot(keys, tags, mk, memo_tag)
            here_found = tags[s_here] >= 0
            here = vals[s_here]
            if here_found and here > v + same:
                pos -= 1
                continue
            s_last = _hash_slot(keys, tags, mk, x)
            if tags[s_last] >= 0:
                if vals[s_last] >= v:
                    pos -= 1
                    continue
                vals[s_last] = v
            else:
                keys[s_last] = mk
                tags[s_last] = x
                vals[s_last] = v
                n_keys += 1
                if 2 * n_keys > tags.size:
                    keys, tags, vals = _grown(keys, tags, vals)
            if not here_found or v > here:
                # (looked up again: the memo-last entry may have taken the empty slot)
                s_here = _hash_slot(keys, tags, mk, memo_tag)
                if tags[s_here] < 0:
                    keys[s_here] = mk
                    tags[s_here] = memo_tag
                    n_keys += 1
                vals[s_here] = v
                if 2 * n_keys > tags.size:
                    keys, tags, vals = _grown(keys, tags, vals)
            # the children
            lw = 0
            while rm[lw] == 0:
                lw += 1
            top = g[(lw << 6) + _ctz(rm[lw])]
            pd, ow, av = pend[pos], owe[pos], avail[pos]
            b0 = base[pos]
            if b0 + nc > cj.size:
                cj2 = np.zeros(2 * (b0 + nc), dtype=np.int64)
                cv2 = np.zeros(2 * (b0 + nc), dtype=np.float64)
                cb2 = np.zeros(2 * (b0 + nc), dtype=np.float64)
                cj2[:b0] = cj[:b0]
                cv2[:b0] = cv[:b0]
                cb2[:b0] = cb[:b0]
                cj, cv, cb = cj2, cv2, cb2
            nch = 0
            owe_count = _popc_all(ow)
            left = last_pos - pos
            x_in = pos > 0
            done = False
            for w in range(nw):
                q = av[w]
                while q:
                    j = (w << 6) + _ctz(q)
                    q &= q - 1
                    pj = pred[j]
                    gj = g[j]
                    x_dominates_j = x_in and _bit(pj, x) == 1
                    if gj > 0.0:
                        if _any_andnot(pd, pj):
                            continue  # a zero placed earlier would sink below j: strictly better
                        # pull-up: moving j up to position r (after its last dominator)
                        first = 0
                        for u in range(nw):
                            d = pj[u]
                            while d:
                                y = (u << 6) + _ctz(d)
                                d &= d - 1
                                wy = where[y] + 1
                                if wy > first:
                                    first = wy
                        acc = 0.0
                        r = pos - 1
                        while r >= first:
                            acc += (gj - g[path[r]]) * ddisc[r]
                            if acc > strict:
                                break
                            r -= 1
                        if acc > strict or (gj == g_x and j < x and not x_dominates_j):
                            continue
                        c2 = 0
                        if loose[j]:
                            hj = higher[j]
                            for u in range(nw):
                                o2 = ow[u] | (av[u] & _prefix_word(hj, u))
                                if u == (j >> 6):
                                    o2 &= ~(np.int64(1) << (j & 63))
                                c2 += _popc(o2)
                        else:
                            c2 = owe_count - _bit(ow, j)
                        if c2 > left:
                            continue  # an item passed over for j could no longer be listed
                        cvj = v + gj * disc[pos]
                        if gj >= top or pos == last_pos:
                            cj[b0] = j  # exchange rule: the only branch
                            cv[b0] = cvj
                            nch = 1
                            done = True
                            break
                        cj[b0 + nch] = j
                        cv[b0 + nch] = cvj
                        nch += 1
                    elif _any_and(succ[j], rp):
                        if owe_count > left or (g_x == 0.0 and j < x and not x_dominates_j):
                            continue  # (adjacent independent zeros in index order)
                        cj[b0 + nch] = j
                        cv[b0 + nch] = v
                        nch += 1
                        if pos == last_pos:
                            done = True
                            break  # nothing positive fits the last slot: any item ends it
                if done:
                    break
            # children by decreasing bound (a stable sort: equal bounds keep their order)
            for i in range(nch):
                bi = _bound(g, pred, disc, pos + 1, rm, rp, cj[b0 + i], cv[b0 + i], m, free)
                ji, vi = cj[b0 + i], cv[b0 + i]
                t = i
                while t > 0 and cb[b0 + t - 1] < bi:
                    cj[b0 + t] = cj[b0 + t - 1]
                    cv[b0 + t] = cv[b0 + t - 1]
                    cb[b0 + t] = cb[b0 + t - 1]
                    t -= 1
                cj[b0 + t] = ji
                cv[b0 + t] = vi
                cb[b0 + t] = bi
            cnt[pos] = nch
            nxt[pos] = 0
        # the next child of the node at depth pos
        i = nxt[pos]
        b0 = base[pos]
        if i >= cnt[pos] or cb[b0 + i] <= best_val:
            pos -= 1
            continue
        nxt[pos] = i + 1
        j = cj[b0 + i]
        path[pos] = j
        where[j] = pos
        jw, jb = j >> 6, np.int64(1) << (j & 63)
        c = pos + 1
        ow, pd, pj = owe[pos], pend[pos], pred[j]
        for w in range(nw):
            mask[c, w] = mask[pos, w] | (jb if w == jw else 0)
        if g[j] > 0.0:
            hj = higher[j]
            for w in range(nw):
                pend[c, w] = 0
                o2 = (ow[w] | (avail[pos, w] & _prefix_word(hj, w))) if loose[j] else ow[w]
                owe[c, w] = o2 & ~jb if w == jw else o2
        else:
            for w in range(nw):
                p2 = pd[w] & ~pj[w]
                pend[c, w] = p2 | jb if w == jw else p2
                owe[c, w] = ow[w]
        val[c] = cv[b0 + i]
        _unlock(j, avail[pos], rem[pos], pred, relevant_succ, avail[c])
        base[c] = b0 + cnt[pos]
        pos = c
        enter = True
    if n_best < 0:  # stopped before the first leaf
        n_best = _greedy(g, pred, fill, m, positive, full, out)
    return out, n_best, nodes, stopped


@njit(**NJIT_SEARCH)
def _stable_argsort_desc(key):
    """Indices sorting ``key`` by decreasing value, equal values in index order (stable).

    Insertion sort for short arrays (the common case: tens of candidates),
    numba's merge sort (stable) beyond; the same permutation either way.
    """
    n = key.size
    if n > 64:
        return np.argsort(-key, kind="mergesort")
    idx = np.empty(n, dtype=np.int64)
    for i in range(n):
        v = key[i]
        t = i
        while t > 0 and key[idx[t - 1]] < v:
            idx[t] = idx[t - 1]
            t -= 1
        idx[t] = i
    return idx


@njit(**NJIT_SEARCH_INLINE)
def _count_at_most(sorted_a, v):
    """Number of entries of the sorted ``sorted_a`` that are ``<= v`` (``searchsorted(side="right")``)."""
    a, b = 0, sorted_a.size
    while a < b:
        c = (a + b) >> 1
        if sorted_a[c] <= v:
            a = c + 1
        else:
            b = c
    return a


@njit(**NJIT_SEARCH_INLINE)
def _count_below(sorted_a, v):
    """Number of entries of the sorted ``sorted_a`` that are ``< v`` (``searchsorted(side="left")``)."""
    a, b = 0, sorted_a.size
    while a < b:
        c = (a + b) >> 1
        if sorted_a[c] < v:
            a = c + 1
        else:
            b = c
    return a


@njit(**NJIT_SEARCH)
def solve_chunk(lo, hi, gain, offsets, k, max_nodes, disc_flat, disc_at, order_at, strict, same):
    """:func:`~solvers.topk.search._solve_one` and :func:`~solvers.dcg.dcg` over a ragged chunk.

    Sample ``s`` owns rows ``offsets[s]:offsets[s + 1]``; ``disc_flat[disc_at[m]:][:m]``
    is ``discounts(m)``; its list goes to ``order[order_at[s]:]`` (room for
    ``min(k, n)`` items). Returns (status codes, values, nodes, list lengths,
    order); a sample with a tie of interval ends among the items with fewer
    than ``m`` strict dominators gets :data:`NEEDS_PYTHON` and nothing else.
    """
    n_samples = offsets.size - 1
    status = np.zeros(n_samples, dtype=np.int8)
    value = np.zeros(n_samples, dtype=np.float64)
    nodes = np.zeros(n_samples, dtype=np.int64)
    length = np.zeros(n_samples, dtype=np.int64)
    order = np.zeros(order_at[-1], dtype=np.int64)
    for s in range(n_samples):
        r0, r1 = offsets[s], offsets[s + 1]
        n = r1 - r0
        m = min(k, n)
        if m == 0:
            continue
        lo_s, hi_s, gain_s = lo[r0:r1], hi[r0:r1], gain[r0:r1]
        lo_sorted = np.sort(lo_s)
        right = np.empty(n, dtype=np.int64)
        for i in range(n):
            right[i] = _count_at_most(lo_sorted, hi_s[i])
        # strict dominators (lo_y > hi_x) are at most the dominators: the items
        # with fewer than m of them hold every candidate and all of their dominators
        n_sup = 0
        sup = np.zeros(n, dtype=np.int64)
        for i in range(n):
            if n - right[i] < m:
                sup[n_sup] = i
                n_sup += 1
        sup = sup[:n_sup]
        # a tie: an item of sup whose upper end equals another item's lower end
        # (the Python search's test is on the candidates, a subset of sup: a
        # sample flagged here and not there is solved in Python all the same)
        tie = False
        for t in range(n_sup):
            i = sup[t]
            n_equal = right[i] - _count_below(lo_sorted, hi_s[i])
            if n_equal - (1 if lo_s[i] == hi_s[i] else 0) > 0:
                tie = True
                break
        if tie:
            status[s] = NEEDS_PYTHON
            continue
        # without ties every item of sup is a candidate: a strict dominator of
        # an item of sup is in sup (its own strict dominators are strictly
        # fewer), so its dominators within sup are all of its n - right < m
        # strict dominators, and nothing ties with it
        kept = np.arange(n_sup)
        nc = n_sup
        # local index = rank by gain (descending, ties by index)
        g_kept = np.empty(nc, dtype=np.float64)
        for t in range(nc):
            g_kept[t] = gain_s[sup[kept[t]]]
        rank = _stable_argsort_desc(g_kept)
        local_of = np.empty(nc, dtype=np.int64)
        cand = np.empty(nc, dtype=np.int64)
        g = np.empty(nc, dtype=np.float64)
        lo_l = np.empty(nc, dtype=np.float64)
        hi_l = np.empty(nc, dtype=np.float64)
        for t in range(nc):
            local_of[rank[t]] = t
            c = sup[kept[rank[t]]]
            cand[t] = c
            g[t] = g_kept[rank[t]]
            lo_l[t] = lo_s[c]
            hi_l[t] = hi_s[c]
        lo_kept = np.empty(nc, dtype=np.float64)
        for t in range(nc):
            lo_kept[t] = lo_s[sup[kept[t]]]
        by_lo = _stable_argsort_desc(lo_kept)
        fill = np.empty(nc, dtype=np.int64)
        for t in range(nc):
            fill[t] = local_of[by_lo[t]]
        nw = max((nc + 63) // 64, 1)
        pred = np.zeros((nc, nw), dtype=np.int64)
        succ = np.zeros((nc, nw), dtype=np.int64)
        for y in range(nc):
            ly, cy = lo_l[y], cand[y]
            for x in range(nc):
                hx = hi_l[x]
                if ly > hx or (ly == hx and cy < cand[x]):  # y dominates x
                    pred[x, y >> 6] |= np.int64(1) << (y & 63)
                    succ[y, x >> 6] |= np.int64(1) << (x & 63)
        d0 = disc_at[m]
        disc = disc_flat[d0:d0 + m]
        local, n_local, n_nodes, stopped = search(g, pred, succ, fill, m, disc, max_nodes, strict, same)
        o0 = order_at[s]
        total = 0.0
        for p in range(n_local):
            c = cand[local[p]]
            order[o0 + p] = c
            total += gain_s[c] * disc[p]
        status[s] = NODE_LIMIT if stopped else OPTIMAL
        value[s] = total
        nodes[s] = n_nodes
        length[s] = n_local
    return status, value, nodes, length, order
