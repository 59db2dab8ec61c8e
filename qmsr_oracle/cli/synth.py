"""``qmsr-oracle synth``: a calibrated synthetic cache (format version 1) of a size preset, generator version 1 or 2."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from qmsr_oracle import synth
from qmsr_oracle.cli._common import QUIET_HELP, SEED, UserError, check_out, progress

__all__ = ["add_parsers", "cmd_synth"]


def _share(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), found {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), found {text!r}")
    return value


def cmd_synth(args) -> int:
    preset = synth.PRESETS[args.preset]
    if args.visible_share is not None:
        if args.generator_version == 1:
            raise UserError("`--visible-share` needs `--generator-version 2` (version 1 has no visible part)")
        preset = dataclasses.replace(preset, model=preset.model + (("visible_share", args.visible_share),))
    out = check_out(args.out)
    t0 = time.perf_counter()
    synth.generate(preset, seed=args.seed, split_mode=args.split_mode, out=out, progress=progress(args),
                   generator_version=args.generator_version)
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


def add_parsers(parser) -> None:
    """Add ``synth`` with the command line's ``parser(name, help, description)`` factory."""
    q = parser("synth", "generate a calibrated synthetic cache",
               "Generate a calibrated synthetic cache (cache format version 1; latent model: generator version "
               f"{synth.GENERATOR_VERSION} by default, see --generator-version).\n\npresets:\n" + "\n".join(
                   f"  {name:<12} {synth.PRESETS[name].description}" for name in sorted(synth.PRESETS)))
    q.add_argument("--preset", required=True, choices=sorted(synth.PRESETS), metavar="PRESET",
                   help=f"size preset, one of {', '.join(sorted(synth.PRESETS))} (see above)")
    q.add_argument("--seed", type=SEED, default=0, help="seed (integer >= 0) of the generator")
    q.add_argument("--split-mode", default="random", choices=list(synth.SPLIT_MODES),
                   help="how samples are assigned to train/val/test")
    q.add_argument("--generator-version", type=int, default=synth.GENERATOR_VERSION,
                   choices=list(synth.GENERATOR_VERSIONS),
                   help=f"latent model version (default {synth.GENERATOR_VERSION}): 1, every per-mask expert "
                        "error invisible to a router (the first calibration); 2, part of it visible in Raw "
                        "and the query")
    q.add_argument("--visible-share", type=_share, default=None, metavar="V",
                   help="version 2: share in [0, 1) of the per-mask expert error that a router can see "
                        "(default: the calibrated one)")
    q.add_argument("--out", required=True, help="cache file to write (HDF5), replaced atomically")
    q.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    q.set_defaults(func=cmd_synth)
