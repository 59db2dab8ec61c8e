"""The ``qmsr-oracle`` command line (``python -m qmsr_oracle`` runs it too).

Subcommands, one module each: ``solve`` (:mod:`.solve`), ``reduce``
(:mod:`.reduce`), ``synth`` (:mod:`.synth`), ``report baselines|coverage|all|router``
(:mod:`.report`), ``verify`` (:mod:`.verify`), ``analyze`` (:mod:`.analyze`,
built from the analyses' registries), ``train`` and ``evaluate`` (the student
router, :mod:`.router`). What they share (the parser, its help format, value
types, :class:`UserError`, the exit codes, input and output checks) is the leaf
:mod:`._common`; :mod:`._main` builds the parser and runs a command.

* Every user error (a bad argument, an invalid cache, an output path that
  cannot be written) prints **one line** on stderr and exits with status 2;
  never a traceback. Argument errors name the subcommand and its ``--help``
  instead of printing the usage block.
* Output paths are checked before any work starts, and nothing is created
  when a command fails (see :mod:`qmsr_oracle._util.atomic`).
* Progress bars are drawn only when stderr is a terminal (``--quiet``: never).
* A closed stdout (``qmsr-oracle solve ... | head -1``) ends the command
  quietly with status 141, what a shell reports for a program killed by
  SIGPIPE (``yes | head -1``); Ctrl-C prints ``interrupted`` on its own line
  and exits with 130.
* Importing it, and ``--help``, load neither torch nor h5py nor scipy nor
  matplotlib nor numba: a command imports them when it runs.
"""

from qmsr_oracle.cli._common import EXIT_BROKEN_PIPE, EXIT_INTERRUPTED, EXIT_USAGE, UserError
from qmsr_oracle.cli._main import build_parser, main

__all__ = ["main", "build_parser", "UserError", "EXIT_USAGE", "EXIT_BROKEN_PIPE", "EXIT_INTERRUPTED"]
