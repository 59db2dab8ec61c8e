"""``qmsr-oracle reduce``: a cache's sufficient statistics (Gram matrices and text dots), streamed to a file."""

from __future__ import annotations

import sys
import time

from qmsr_oracle.cli._common import QUIET_HELP, SPLITS, add_chunk_options, check_out, journal, progress
from qmsr_oracle.execution import current

__all__ = ["add_parsers", "cmd_reduce"]


def cmd_reduce(args) -> int:
    from qmsr_oracle.stats import reduce_to_file  # start-up cost: h5py, not for --help

    out = check_out(args.out, args.cache)
    run_journal = journal(args, out)
    t0 = time.perf_counter()
    # streamed: each chunk's rows go into the output as the chunk finishes (peak memory: one chunk)
    done = reduce_to_file(args.cache, out, split=args.split, progress=progress(args),
                          execution=current().replace(journal=run_journal))
    run_journal.remove()
    what = "" if args.split == "all" else f" (split '{args.split}' only)"
    print(f"statistics of {done['n_samples']} samples{what} written to {out} ({time.perf_counter() - t0:.2f} s)",
          file=sys.stderr)
    return 0


def add_parsers(parser) -> None:
    """Add ``reduce`` with the command line's ``parser(name, help, description)`` factory."""
    q = parser("reduce", "reduce a cache to its sufficient statistics",
               "Reduce a v1 feature cache to its sufficient statistics (Gram matrices and text dots): "
               "`solve` and `report` accept the result as --cache; `verify` needs the feature cache.")
    q.add_argument("--cache", required=True, help="v1 feature cache to reduce")
    q.add_argument("--out", required=True, help="statistics file to write (HDF5), replaced atomically")
    q.add_argument("--split", default="all", choices=SPLITS,
                   help="samples to reduce: one split (only its images are read; the file then answers that "
                   "split only) or all")
    add_chunk_options(q)
    q.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    q.set_defaults(func=cmd_reduce)
