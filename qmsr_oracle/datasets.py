"""The built-in default data: the `small` synthetic preset, generated once.

It lives in ``$QMSR_ORACLE_HOME`` (default ``~/.cache/qmsr-oracle``) and is
reused by every command that is given no ``--cache``.
"""

from __future__ import annotations

import os
import pathlib
import sys

from qmsr_oracle._util.atomic import OutputError, check_out_dir, check_out_file, replacing_silently
from qmsr_oracle._util.lock import wait_lock

__all__ = ["data_home", "default_cache"]

DEFAULT_PRESET = "small"
DEFAULT_SEED = 0


def data_home() -> pathlib.Path:
    home = os.environ.get("QMSR_ORACLE_HOME")
    return pathlib.Path(home) if home else pathlib.Path.home() / ".cache" / "qmsr-oracle"


def _check_home(home: pathlib.Path, path: pathlib.Path) -> None:
    """Refuse, before generating anything, a home the default data cannot be written to."""
    try:
        check_out_dir(home, what="`QMSR_ORACLE_HOME`", parents=True)  # a data home, not an output
        if home.exists():
            check_out_file(path, what="`QMSR_ORACLE_HOME`: the default data")
    except OutputError as exc:
        raise OutputError(f"{exc}; set QMSR_ORACLE_HOME to a writable folder or pass --cache") from None


def default_cache(*, progress: bool = True, statistics: bool = True) -> pathlib.Path:
    """Path of the default data, generating it on first use.

    With ``statistics`` (what the oracle commands use), the path of its
    statistics file, reduced once next to the cache (whose path and identity
    it records; rebuilt, with a one-line notice, when it no longer matches).

    The one-line notice that the data is being generated is printed on
    stderr whatever ``progress`` says (it explains a long first run);
    ``progress`` only switches the bars. A home that cannot be written is
    refused (:class:`~qmsr_oracle._util.atomic.OutputError`) before any work.
    """
    from qmsr_oracle import synth

    home = data_home()
    version = getattr(synth, "GENERATOR_VERSION", 1)
    path = home / f"{DEFAULT_PRESET}-seed{DEFAULT_SEED}-v{version}.h5"
    stats_path = path.with_name(path.stem + ".stats.h5")
    if path.exists() and (not statistics or _stats_ready(stats_path, path)):
        return stats_path if statistics else path
    _check_home(home, path)
    home.mkdir(parents=True, exist_ok=True)
    # one generator at a time: a second first run waits for the first, then uses the file it made
    lock = wait_lock(home / ".default-data.lock", on_wait=lambda pid: print(
        f"qmsr-oracle: waiting for another qmsr-oracle{'' if pid is None else f' (pid {pid})'} generating the "
        f"built-in default data in {home}", file=sys.stderr))
    try:
        return _generate(home, path, stats_path, progress=progress, statistics=statistics)
    finally:
        lock.release()


def _stats_ready(stats_path: pathlib.Path, path: pathlib.Path) -> bool:
    from qmsr_oracle.stats import stale_reason

    return stats_path.exists() and stale_reason(stats_path, path) is None


def _generate(home, path, stats_path, *, progress, statistics) -> pathlib.Path:
    """The default data's cache (and statistics) made if missing; the caller holds the generation lock."""
    from qmsr_oracle import synth

    if not path.exists():
        print(f"qmsr-oracle: generating the built-in default data (`{DEFAULT_PRESET}` preset, seed {DEFAULT_SEED}) "
              f"into {path} (once)", file=sys.stderr)
        synth.generate(DEFAULT_PRESET, seed=DEFAULT_SEED, out=path, progress=progress)
    if not statistics:
        return path
    from qmsr_oracle.stats import reduce_to_file, stale_reason

    # statistics made from another version of the cache (or recording none) are rebuilt
    reason = stale_reason(stats_path, path) if stats_path.exists() else None
    if reason is not None or not stats_path.exists():
        _check_home(home, stats_path)
        if reason is not None:
            print(f"qmsr-oracle: {stats_path} is stale: {reason}; rebuilding it", file=sys.stderr)
        with replacing_silently():  # a stale file's rebuild is announced above
            reduce_to_file(path, stats_path, progress=progress)  # streamed: the same file as write_stats(reduce_cache())
    return stats_path
