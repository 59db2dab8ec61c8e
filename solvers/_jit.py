"""The compiled twins' numba options and the one table of sizes that choose them.

Every numba kernel of :mod:`solvers` is a twin of a numpy (or Python)
reference beside it (``X_compiled.py`` next to ``X.py``, or ``_compiled.py``
inside a family package) and gives the reference's numbers bit for bit. The
options each twin is compiled with are named here, so that one place says
which kernels may re-associate sums and which follow the reference's order;
the flags are those each kernel was written and tested with
(``tests/test_*_compiled.py``, ``tests/test_fused_gram.py``): changing one
changes machine code, and can change bits.

Every entry point with a compiled twin takes ``compiled: bool | None = None``:
True or False forces the twin or the reference, None chooses by the size of
the batch from :data:`COMPILED_MIN_SIZE` (:func:`use_compiled`). The two
paths give the same bits, so the choice is one of start-up cost only:
importing numba and loading the cached machine code takes 0.6-0.8 s in a
fresh process, which small batches (tests, tiny caches, ``--help``-sized
runs) and a ``--jobs N`` parent that only evaluates its workers' chunks do
not pay.

This module imports no numba (the reference paths read the table); the
compiled modules import numba at their top and are themselves imported
inside functions, only when a compiled path runs.
"""

from __future__ import annotations

import os
import sys
from typing import NamedTuple

import numpy as np

__all__ = [
    "COMPILED_MIN_SIZE",
    "MinSize",
    "ON_COMPILE",
    "compiled_marker",
    "is_cached",
    "is_compiled",
    "mark_compiled",
    "NJIT_FUSED",
    "NJIT_FUSED_INLINE",
    "NJIT_INTERVALS",
    "NJIT_ROWS",
    "NJIT_SEARCH",
    "NJIT_SEARCH_INLINE",
    "use_compiled",
]

# ----------------------------------------------------------------------------
# numba.njit options (pass as ``@njit(**NJIT_...)``; do not mutate)

#: ``cache=True`` everywhere: compiled once, the machine code kept in the
#: module's ``__pycache__`` and loaded from there by later processes, loky
#: and Dask workers included.
_CACHE = {"cache": True}

#: Row kernels that repeat a numpy reference's operations in its order
#: (:mod:`solvers.realise_compiled`, :mod:`solvers.ranking_compiled`): no
#: fast-math (LLVM neither re-associates nor contracts ``a * b + c`` into a
#: fused multiply-add unless asked to), the GIL released (loky/Dask threads).
NJIT_ROWS = {**_CACHE, "nogil": True}

#: :mod:`solvers.intervals._compiled`: as :data:`NJIT_ROWS`, with numpy's
#: error model (a division by zero gives ``inf``/``NaN`` as in numpy, where
#: the reference's ``np.where`` then discards it, instead of raising).
NJIT_INTERVALS = {**NJIT_ROWS, "error_model": "numpy"}

#: :func:`solvers.fused_gram_compiled.fused` (the reduction's Gram and dots):
#: re-association and contraction allowed, so the sums vectorise. Exact only
#: where :mod:`solvers.exact_dots` certifies the rows (every order gives the
#: exact value there); the caller recomputes every other entry in the fixed
#: order (``solvers/fused_gram.py``'s notes).
NJIT_FUSED = {**NJIT_ROWS, "fastmath": {"reassoc", "contract"}}

#: The fused pass's row loader, inlined into it (a table lookup or a cast:
#: exact, no arithmetic).
NJIT_FUSED_INLINE = {**NJIT_ROWS, "inline": "always"}

#: :mod:`solvers.topk._compiled` (the top-k search: comparisons and sums of a
#: few products in the Python search's order; no fast-math), the GIL released
#: while it runs (it touches no Python object): a one-job solve reads and
#: reduces its next chunk in another thread meanwhile (``qmsr_oracle/oracle/_chunked.py``).
NJIT_SEARCH = {**_CACHE, "nogil": True}

#: The search's small helpers, inlined into their callers.
NJIT_SEARCH_INLINE = {**_CACHE, "inline": "always"}


# ----------------------------------------------------------------------------
# the sizes from which ``compiled=None`` runs the compiled twin


class MinSize(NamedTuple):
    """From which batch size ``compiled=None`` runs a kernel's compiled twin.

    ``cold`` in a process that has not imported ``paid`` yet, ``warm`` once
    it has (numba's start-up, or the kernel's own module, is paid then);
    ``unit`` says what the size counts. ``uncompiled``: from which size the
    twin runs while its machine code is not in numba's cache yet (the first
    runs of an install, :func:`is_compiled`): compiling then costs seconds
    (:data:`COMPILE_SECONDS`), so only a batch whose saving exceeds that
    pays for it; the default, never, leaves the compiling to the background
    warm-up (:mod:`qmsr_oracle.warmup`). ``module``: the compiled twin's
    module, ``seconds``: about how long compiling it takes once.
    """

    cold: int
    warm: int
    unit: str
    paid: str = "numba"
    module: str = ""
    uncompiled: int = 1 << 62
    seconds: float = 0.0


#: The one table of thresholds.
COMPILED_MIN_SIZE: dict[str, MinSize] = {
    # solvers.reduction.slab_statistics (the fused pass) for a whole reduction: a cache of at least this
    # many candidates (importing numba and loading its machine code takes ~0.6 s, what the fused pass
    # saves on some 25,000 candidates); decided once per reduction, the workers get it with their task
    "reduce": MinSize(32768, 32768, "candidates of the cache", module="solvers.fused_gram_compiled",
                      uncompiled=1 << 19, seconds=8.0),
    # segment_intervals / hull_intervals and the checked scores and quadratic forms of
    # realisation and the oracle: ~0.8 s to start in a fresh process (benchmarks/intervals_speed.py);
    # a 256-sample chunk of paper-test has ~21,000 rows
    "intervals": MinSize(1 << 14, 1 << 14, "rows", module="solvers.intervals._compiled", seconds=15.0),
    # solvers.ranking.descending_order (the metrics' per-sample sort): from 16,384 rows where numba
    # is loaded already (its ~0.6 s start-up paid); a process without it (a --jobs parent evaluating
    # its workers' chunks, ~21,000 rows on paper-test) keeps np.lexsort up to 2**18 rows
    "ranking": MinSize(1 << 18, 16384, "rows", module="solvers.ranking_compiled", seconds=2.0),
    # solvers.realise.hit_scores' bisection
    "realise": MinSize(4096, 4096, "bisected rows", module="solvers.realise_compiled", seconds=4.0),
    # solvers.topk.solve_top_k_batch: a batch of one chunk (the default --chunk-size, 256 samples)
    # pays the ~0.7 s start-up (benchmarks/search_speed.py; the Python search costs ~0.5 ms per
    # sample), and every search does once the compiled search is loaded
    "search": MinSize(256, 1, "samples", paid="solvers.topk._compiled", module="solvers.topk._compiled",
                      seconds=18.0),
}

#: Called with ``(kernel, seconds)`` just before a kernel is compiled in the foreground (a batch large
#: enough to pay for it on an install whose cache lacks it); the command line announces it. None: silent.
ON_COMPILE = None

_COMPILED: set = set()


def compiled_marker(kernel: str):
    """The file that says ``kernel``'s machine code is in numba's cache (written by the warm-up).

    It lies in numba's cache folder of the twin's module (``__pycache__`` beside it, or under
    ``NUMBA_CACHE_DIR``) and holds the module source's modification time and the Python version, so
    an edited module or another interpreter reads as not compiled.
    """
    import importlib.util
    import os
    import pathlib

    spec = importlib.util.find_spec(COMPILED_MIN_SIZE[kernel].module)
    src = pathlib.Path(spec.origin)
    base = os.environ.get("NUMBA_CACHE_DIR")
    folder = (pathlib.Path(base) / src.parent.relative_to(src.anchor)) if base else src.parent / "__pycache__"
    stamp = f"{src.stat().st_mtime_ns} py{sys.version_info[0]}{sys.version_info[1]}"
    return folder / f"{src.stem}.qmsr-compiled", stamp


def is_compiled(kernel: str) -> bool:
    """Whether ``kernel``'s compiled twin is loaded in this process or its machine code is cached on disk."""
    t = COMPILED_MIN_SIZE[kernel]
    if kernel in _COMPILED or t.module in sys.modules or os.environ.get("QMSR_ORACLE_ASSUME_COMPILED") == "1":
        return True
    ok = is_cached(kernel)
    if ok:
        _COMPILED.add(kernel)
    return ok


def is_cached(kernel: str) -> bool:
    """Whether the marker of ``kernel`` (:func:`compiled_marker`) says its machine code is in numba's cache."""
    try:
        marker, stamp = compiled_marker(kernel)
        return marker.read_text() == stamp
    except (OSError, AttributeError, TypeError, ValueError):
        return False


def mark_compiled(kernel: str) -> None:
    """Record that ``kernel``'s machine code is in numba's cache (after compiling it)."""
    marker, stamp = compiled_marker(kernel)
    marker.parent.mkdir(parents=True, exist_ok=True)
    tmp = marker.with_name(marker.name + f".{os.getpid()}.tmp")
    tmp.write_text(stamp)
    os.replace(tmp, marker)
    _COMPILED.add(kernel)


def use_compiled(compiled: bool | None, kernel: str, size: int) -> bool:
    """Whether a call of ``kernel`` on a batch of ``size`` runs the compiled twin.

    ``compiled``: True or False forces it; None chooses by
    :data:`COMPILED_MIN_SIZE` (``size >= warm`` once the entry's ``paid``
    module is imported in this process, else ``size >= cold``).

    Examples
    --------
    >>> use_compiled(None, "realise", 10), use_compiled(True, "realise", 10)
    (False, True)
    """
    if compiled is None:
        t = COMPILED_MIN_SIZE[kernel]
        if size < (t.warm if t.paid in sys.modules else t.cold):
            return False
        if not t.module or is_compiled(kernel):  # an entry without a module: the size rule alone
            return True
        if size < t.uncompiled:  # compiling would cost more than this batch saves: the twin, same bits
            return False
        if ON_COMPILE is not None:
            ON_COMPILE(kernel, t.seconds)
        _COMPILED.add(kernel)  # announced once; numba compiles it now and caches it
        return True
    if isinstance(compiled, (bool, np.bool_)):
        return bool(compiled)
    raise ValueError(f"`compiled` must be True, False or None; found {compiled!r}")
