"""The execution layer: how chunked work runs, in one place.

- :class:`Execution` (``_config``): the one setting (jobs, chunk size,
  backend, scheduler, journal), passed to a call or taken from the context
  (:func:`current`, :func:`using`), never both;
- :func:`plan_chunks` (``_plan``): fixed chunk boundaries;
- :func:`map_chunks` (``_map``): a list of picklable tasks run by the
  execution's backend, with journal replay, streaming and a progress bar;
- the backend registry (``_backends``): :data:`BACKENDS`, lazily registered
  :data:`EXTERNAL_BACKENDS` (``dask``), :func:`register_backend`; the
  backends themselves in ``_loky`` and ``_dask``;
- :mod:`.journal`: what ``--resume`` continues from.

Every task runs with one thread (``_pinned``) and every value depends on its
own rows, so the numbers are the same bit for bit whatever the execution.
Nothing here imports the domain (statistics, oracle, analyses).
"""

from qmsr_oracle.execution._backends import (BACKENDS, EXTERNAL_BACKENDS, Backend, backend_names, get_backend,
                                             register_backend)
from qmsr_oracle.execution._config import Execution, current, using
from qmsr_oracle.execution._map import map_chunks
from qmsr_oracle.execution._pinned import run_pinned
from qmsr_oracle.execution._plan import DEFAULT_CHUNK_SIZE, plan_chunks

__all__ = ["Execution", "current", "using", "map_chunks", "plan_chunks", "DEFAULT_CHUNK_SIZE", "run_pinned",
           "Backend", "BACKENDS", "EXTERNAL_BACKENDS", "register_backend", "get_backend", "backend_names"]
