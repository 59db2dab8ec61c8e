"""``python -m qmsr_oracle``: the command line (:mod:`qmsr_oracle.cli`)."""

import sys

from qmsr_oracle.cli import main

if __name__ == "__main__":
    sys.exit(main())
