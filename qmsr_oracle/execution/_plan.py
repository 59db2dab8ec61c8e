"""Fixed chunk boundaries: they depend on ``--chunk-size`` alone, never on ``--jobs`` or the backend."""

from __future__ import annotations

__all__ = ["DEFAULT_CHUNK_SIZE", "plan_chunks"]

#: ``--chunk-size`` when none is given: images per chunk for ``reduce``, samples per chunk for the solvers.
DEFAULT_CHUNK_SIZE = 256


def plan_chunks(n: int, chunk_size: int) -> list[tuple[int, int]]:
    """Fixed ``[start, stop)`` boundaries covering ``range(n)`` in chunks of ``chunk_size`` (the last may be short).

    >>> plan_chunks(5, 2)
    [(0, 2), (2, 4), (4, 5)]
    >>> plan_chunks(0, 3)
    []
    """
    n, chunk_size = int(n), int(chunk_size)
    if n < 0:
        raise ValueError(f"cannot plan chunks over {n} rows")
    if chunk_size < 1:
        raise ValueError(f"`--chunk-size` must be an integer >= 1; found {chunk_size}")
    return [(s, min(s + chunk_size, n)) for s in range(0, n, chunk_size)]
