"""``python -m qmsr_oracle.cli``: the command line."""

import sys

from qmsr_oracle.cli import main

if __name__ == "__main__":
    sys.exit(main())
