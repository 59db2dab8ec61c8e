"""``qmsr-oracle synth``: a calibrated synthetic v1 cache of a size preset."""

from __future__ import annotations

import sys
import time

from qmsr_oracle import synth
from qmsr_oracle.cli._common import QUIET_HELP, SEED, check_out, progress

__all__ = ["add_parsers", "cmd_synth"]


def cmd_synth(args) -> int:
    out = check_out(args.out)
    t0 = time.perf_counter()
    synth.generate(args.preset, seed=args.seed, split_mode=args.split_mode, out=out, progress=progress(args))
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


def add_parsers(parser) -> None:
    """Add ``synth`` with the command line's ``parser(name, help, description)`` factory."""
    q = parser("synth", "generate a calibrated synthetic cache",
               "Generate a calibrated synthetic v1 cache.\n\npresets:\n" + "\n".join(
                   f"  {name:<12} {synth.PRESETS[name].description}" for name in sorted(synth.PRESETS)))
    q.add_argument("--preset", required=True, choices=sorted(synth.PRESETS), metavar="PRESET",
                   help=f"size preset, one of {', '.join(sorted(synth.PRESETS))} (see above)")
    q.add_argument("--seed", type=SEED, default=0, help="seed (integer >= 0) of the generator")
    q.add_argument("--split-mode", default="random", choices=list(synth.SPLIT_MODES),
                   help="how samples are assigned to train/val/test")
    q.add_argument("--out", required=True, help="cache file to write (HDF5), replaced atomically")
    q.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    q.set_defaults(func=cmd_synth)
