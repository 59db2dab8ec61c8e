"""Compile the solver's numba kernels once per install, out of the user's way.

Every compiled kernel has an exact twin (numpy or Python) that gives the same bits
(:mod:`solvers._jit`). Until a kernel's machine code is in numba's cache, ``compiled=None`` runs
the twin for any batch too small to pay for compiling it (:attr:`solvers._jit.MinSize.uncompiled`),
so the first runs of an install are never held up by the compiler. The machine code is made here:
:func:`warm` solves a tiny synthetic cache with every kernel forced onto its compiled path and
records each kernel as compiled (:func:`solvers._jit.mark_compiled`); the command line starts it
once in the background (:func:`start_background`, a low-priority process of its own), and later
runs load the kernels from the cache.

    python -m qmsr_oracle.warmup          # compile now (about a minute on 2 cores), with a bar

``QMSR_ORACLE_NO_WARMUP=1`` stops the command line from starting it.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tempfile
import time

from qmsr_oracle import synth
from qmsr_oracle._util.progress import progress_bar
from qmsr_oracle.oracle import solve_spaces
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.stats import reduce_cache
from solvers._jit import COMPILED_MIN_SIZE, compiled_marker, is_compiled, mark_compiled

__all__ = ["warm", "pending", "start_background", "estimate_seconds"]

#: A background warm-up that started less than this long ago is still running (or failed: try again later).
LOCK_SECONDS = 1800


def pending() -> list[str]:
    """The kernels whose machine code is not in numba's cache yet (in the table's order)."""
    return [k for k in COMPILED_MIN_SIZE if COMPILED_MIN_SIZE[k].module and not is_compiled(k)]


def estimate_seconds(kernels=None) -> float:
    """About how long compiling ``kernels`` (default: the pending ones) takes on 2 idle cores."""
    return float(sum(COMPILED_MIN_SIZE[k].seconds for k in (pending() if kernels is None else kernels)))


def warm(*, progress: bool = False) -> dict:
    """Compile every kernel (a tiny synthetic cache reduced and solved on the compiled paths); seconds per step."""
    saved = dict(COMPILED_MIN_SIZE)
    times = {}
    try:
        for k, t in saved.items():  # every batch on its compiled path, whatever its size
            COMPILED_MIN_SIZE[k] = t._replace(cold=0, warm=0, uncompiled=0)
        with tempfile.TemporaryDirectory(prefix="qmsr-warmup-") as tmp, \
                progress_bar(total=3, desc="compiling the solver's kernels", unit="step", enable=progress) as bar:
            cache = pathlib.Path(tmp) / "tiny.h5"
            t0 = time.perf_counter()
            synth.generate("tiny", seed=0, out=cache)
            stats = reduce_cache(cache)
            times["reduce"] = time.perf_counter() - t0
            bar.update()
            for space in ("single", "unrestricted"):
                t0 = time.perf_counter()
                solve_spaces(stats, [parse_space(space, stats.experts)], split="all")
                times[space] = time.perf_counter() - t0
                bar.update()
    finally:
        COMPILED_MIN_SIZE.clear()
        COMPILED_MIN_SIZE.update(saved)
    for k, t in COMPILED_MIN_SIZE.items():
        if t.module and t.module in sys.modules:
            mark_compiled(k)
    return times


def _lock() -> pathlib.Path:
    marker, _ = compiled_marker("search")
    return marker.with_name("qmsr-warmup.lock")


def start_background() -> bool:
    """Start :func:`warm` in a low-priority background process, once (a lock file beside the cache).

    Returns whether one was started: not when every kernel is compiled, when one started less than
    :data:`LOCK_SECONDS` ago, when ``QMSR_ORACLE_NO_WARMUP=1``, or when the cache folder is not writable.
    """
    if os.environ.get("QMSR_ORACLE_NO_WARMUP") == "1" or not pending():
        return False
    lock = _lock()
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        if lock.exists() and time.time() - lock.stat().st_mtime < LOCK_SECONDS:
            return False
        lock.write_text(str(os.getpid()))
    except OSError:
        return False
    cmd = [sys.executable, "-c", "import os; os.nice(10)\nfrom qmsr_oracle.warmup import main; main(['--quiet'])"]
    env = dict(os.environ, QMSR_ORACLE_NO_WARMUP="1")
    try:
        subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True, env=env, close_fds=True)
    except OSError:
        return False
    return True


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    quiet = "--quiet" in argv
    todo = pending()
    if not quiet:
        print(f"compiling the solver's kernels, once per install (about {estimate_seconds(todo):.0f} s)"
              if todo else "the solver's kernels are compiled already; loading them", file=sys.stderr)
    t0 = time.perf_counter()
    warm(progress=not quiet)
    try:
        _lock().unlink()
    except OSError:
        pass
    if not quiet:
        print(f"compiled in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
