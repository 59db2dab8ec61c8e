"""The one execution setting: an :class:`Execution` value, passed to a call or taken from the context.

A command builds one from its options (``--jobs``, ``--chunk-size``,
``--backend``, ``--scheduler``) and its journal, and runs inside
:func:`using`; library code reached from it (the analyses' many solves)
takes it from the context with :func:`current` unless a caller passes one.
A function never takes both an ``execution`` and loose copies of its fields.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from dataclasses import dataclass
from typing import Any

from qmsr_oracle.execution._backends import backend_names
from qmsr_oracle.execution._plan import DEFAULT_CHUNK_SIZE

__all__ = ["Execution", "current", "using"]


@dataclass(frozen=True)
class Execution:
    """How chunked work runs.

    Attributes
    ----------
    jobs : int
        Worker processes (``--jobs``); 1: in this process (with the ``loky`` backend).
    chunk_size : int
        Images (reduce) or samples (solvers) per chunk (``--chunk-size``): the
        unit of work, memory and journal; chunk boundaries depend on it alone.
    backend : str
        A registered backend (:func:`~qmsr_oracle.execution.backend_names`): ``loky`` or ``dask``.
    scheduler : str or None
        ``dask`` only: the address of an existing scheduler; None: a local cluster of ``jobs`` workers.
    journal : object or None
        Where finished chunks are kept for ``--resume``
        (:class:`~qmsr_oracle.execution.journal.Journal`, a
        :class:`~qmsr_oracle.execution.journal.JournalPart`, or any object
        with ``get(i)`` and ``put(i, result)``).

    >>> Execution(jobs=2).chunked, Execution().chunked
    (True, False)
    """

    jobs: int = 1
    chunk_size: int = DEFAULT_CHUNK_SIZE
    backend: str = "loky"
    scheduler: str | None = None
    journal: Any = None

    def __post_init__(self):
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1:
            raise ValueError(f"`--jobs` must be an integer >= 1; found {self.jobs!r}")
        if isinstance(self.chunk_size, bool) or not isinstance(self.chunk_size, int) or self.chunk_size < 1:
            raise ValueError(f"`--chunk-size` must be an integer >= 1; found {self.chunk_size!r}")
        if self.backend not in backend_names():
            raise ValueError(f"`--backend` must be one of {', '.join(backend_names())}; found `{self.backend}`")
        if self.scheduler is not None and self.backend != "dask":
            raise ValueError("`--scheduler` needs `--backend dask`")

    def replace(self, **changes) -> "Execution":
        """A copy with ``changes`` (field names as above)."""
        return dataclasses.replace(self, **changes)

    @property
    def chunked(self) -> bool:
        """Whether a solve goes through the chunk engine (several workers, a journal, or a remote backend)."""
        return self.jobs > 1 or self.journal is not None or self.backend == "dask"


_CURRENT: contextvars.ContextVar[Execution] = contextvars.ContextVar("qmsr_oracle_execution", default=Execution())


def current() -> Execution:
    """The execution in force (:func:`using`; ``Execution()`` outside any)."""
    return _CURRENT.get()


@contextlib.contextmanager
def using(execution: Execution | None = None, /, **changes):
    """Run a block with ``execution`` (default: the current one) updated by ``changes`` as the context's.

    >>> with using(jobs=3):
    ...     current().jobs
    3
    >>> current().jobs
    1
    """
    value = (current() if execution is None else execution)
    if changes:
        value = value.replace(**changes)
    token = _CURRENT.set(value)
    try:
        yield value
    finally:
        _CURRENT.reset(token)
