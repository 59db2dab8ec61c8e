"""The built-in default data: the `small` synthetic preset, generated once.

It lives in ``$QMSR_ORACLE_HOME`` (default ``~/.cache/qmsr-oracle``) and is
reused by every command that is given no ``--cache``.
"""

from __future__ import annotations

import os
import pathlib
import sys

__all__ = ["data_home", "default_cache"]

DEFAULT_PRESET = "small"
DEFAULT_SEED = 0


def data_home() -> pathlib.Path:
    home = os.environ.get("QMSR_ORACLE_HOME")
    return pathlib.Path(home) if home else pathlib.Path.home() / ".cache" / "qmsr-oracle"


def default_cache(*, progress: bool = True, statistics: bool = True) -> pathlib.Path:
    """Path of the default data, generating it on first use.

    With ``statistics`` (what the oracle commands use), the path of its
    statistics file, reduced once next to the cache (whose path it records).
    """
    from qmsr_oracle import synth

    home = data_home()
    version = getattr(synth, "GENERATOR_VERSION", 1)
    path = home / f"{DEFAULT_PRESET}-seed{DEFAULT_SEED}-v{version}.h5"
    if not path.exists():
        home.mkdir(parents=True, exist_ok=True)
        if progress:
            print(f"qmsr-oracle: generating the built-in default data (`{DEFAULT_PRESET}` preset, seed {DEFAULT_SEED}) "
                  f"into {path} (once)", file=sys.stderr)
        synth.generate(DEFAULT_PRESET, seed=DEFAULT_SEED, out=path, progress=progress)
    if not statistics:
        return path
    stats_path = path.with_name(path.stem + ".stats.h5")
    if not stats_path.exists():
        from qmsr_oracle._stats import reduce_cache, write_stats

        write_stats(reduce_cache(path, progress=progress), stats_path)
    return stats_path
