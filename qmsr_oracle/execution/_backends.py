"""The backend registry: how a list of chunk tasks runs (``--backend``).

A backend is an object with

- ``name``;
- ``remote``: whether even one worker runs outside this process (then every
  solve of a command goes through the chunk engine, as with ``--jobs 2``);
- ``supports_scheduler``: whether ``--scheduler ADDRESS`` means something to it;
- ``run(fn, tasks, *, jobs, scheduler, on_result, keep)``: call
  ``on_result(i, fn(tasks[i]))`` in this process for every task, in any
  order (``keep``: whether the caller keeps the results, a hint for memory);
- ``session(*, jobs, scheduler)``: a context manager held for a whole
  command (the Dask backend keeps one local cluster open in it).

:data:`BACKENDS` holds the backends that need nothing beyond the package's
own dependencies at import time (``loky``: joblib's process pool); backends
whose libraries are heavy register lazily through :data:`EXTERNAL_BACKENDS`
(name -> a function that registers it on first use, joblib's own pattern),
as ``dask`` does: ``qmsr-oracle --help`` imports no Dask. A new backend is
one module with such an object and one entry here (or a
:func:`register_backend` call); the command line's ``--backend`` choices
come from :func:`backend_names`.
"""

from __future__ import annotations

from typing import Callable, Protocol

__all__ = ["Backend", "BACKENDS", "EXTERNAL_BACKENDS", "register_backend", "get_backend", "backend_names"]


class Backend(Protocol):
    name: str
    remote: bool
    supports_scheduler: bool

    def run(self, fn, tasks, *, jobs: int, scheduler, on_result, keep: bool) -> None: ...

    def session(self, *, jobs: int, scheduler): ...


BACKENDS: dict[str, Backend] = {}


def _register_loky():
    from qmsr_oracle.execution._loky import LOKY

    register_backend(LOKY)


def _register_dask():
    from qmsr_oracle.execution._dask import DASK  # dask + distributed: imported by the first dask run only

    register_backend(DASK)


#: name -> a function registering that backend when it is first asked for.
EXTERNAL_BACKENDS: dict[str, Callable[[], None]] = {"loky": _register_loky, "dask": _register_dask}


def register_backend(backend: Backend) -> None:
    """Add ``backend`` to :data:`BACKENDS` under ``backend.name`` (replacing one of that name)."""
    BACKENDS[backend.name] = backend


def backend_names() -> list[str]:
    """Every backend a command may name, registered or registrable (sorted)."""
    return sorted(set(BACKENDS) | set(EXTERNAL_BACKENDS))


def get_backend(name: str) -> Backend:
    """The backend called ``name``, registering it first if it registers lazily."""
    if name not in BACKENDS and name in EXTERNAL_BACKENDS:
        EXTERNAL_BACKENDS[name]()
    try:
        return BACKENDS[name]
    except KeyError:
        raise ValueError(f"`--backend` must be one of {', '.join(backend_names())}; found `{name}`") from None
