"""What both top-k searches share: admissible bounds and the completion of a list.

State: the items placed so far (a prefix of the list), its value, and the
unplaced items as ``int`` bitmasks in gain order. :func:`_bound` is the
release-time relaxation (an item with ``r`` unplaced dominators cannot sit
before position ``pos + r``), solved exactly; :func:`_prunes` tries a
cheaper bound first. The argument is in ``docs/theory/exact-oracle.md`` ("Search").
:func:`_complete` fills the free positions once no positive gain is left.
"""

from __future__ import annotations

__all__ = []


#: A list within this of an upper bound of the optimum counts as optimal
#: (the bound and the list's value are sums of at most k products <= 1).
_SAME = 1e-13


def _complete(prefix, mask, fill, m):
    """``prefix`` completed to ``m`` items by the unplaced ones (not in ``mask``) in ``fill`` order.

    ``fill`` is the order ``(-lo, index)``: the ranking of the scores
    :math:`t_j = l_j`, reachable below any reachable prefix.
    """
    out = list(prefix)
    for j in fill:
        if len(out) == m:
            break
        if not (mask >> j) & 1:
            out.append(j)
    return out


def _first(item):
    return item[0]


def _bound(g, pred, disc, pos, rem, rem_pos, val, all_slots):
    """Admissible bound on the value of any completion of a state.

    The release-time relaxation: an unplaced item with ``r`` unplaced
    dominators cannot sit before position ``pos + r``. Giving each positive
    item, by decreasing gain, the earliest free slot at or after its release
    solves that relaxation exactly (exchange argument: in an optimal
    assignment the largest gain can take the earliest slot it may use,
    swapping with the occupant, who may use the later slot, at no loss since
    the discounts decrease; then recurse on the other items and slots).
    """
    free = all_slots >> pos << pos
    b, q = val, rem_pos
    while q and free:
        low = q & -q
        q ^= low
        j = low.bit_length() - 1
        release = pos + (pred[j] & rem).bit_count()
        f = free >> release
        if f:
            slot = release + (f & -f).bit_length() - 1
            free ^= 1 << slot
            b += g[j] * disc[slot]
    return b


def _prunes(g, pred, disc, m, pos, rem, rem_pos, val, best_val, all_slots):
    """Whether no completion of the state can beat ``best_val``.

    First the cheap bound (largest remaining gains on the remaining slots,
    precedence ignored), then :func:`_bound`.
    """
    b, r, q = val, pos, rem_pos
    while q and r < m:
        low = q & -q
        b += g[low.bit_length() - 1] * disc[r]
        r += 1
        q ^= low
    return b <= best_val or _bound(g, pred, disc, pos, rem, rem_pos, val, all_slots) <= best_val
