"""``qmsr-oracle verify``: re-score a targets file from the cache's full features and check it (exit 0 / 1 / 2)."""

from __future__ import annotations

import json
import pathlib

from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.cli._common import UserError, tolerance

__all__ = ["add_parsers", "cmd_verify"]


def _recorded_cache(targets) -> str:
    """The cache path a targets file records (attribute ``cache``; ``""`` if none)."""
    import h5py  # start-up cost: not for --help

    try:
        with h5py.File(targets, "r") as f:
            value = f.attrs.get("cache", "")
    except OSError:
        return ""
    return value.decode() if isinstance(value, bytes) else str(value)


def _same_file(a, b) -> bool:
    try:
        return pathlib.Path(a).resolve() == pathlib.Path(b).resolve()
    except OSError:
        return False


def cmd_verify(args) -> int:
    # start-up cost: h5py, not for --help
    from qmsr_oracle.stats import STATS_FORMAT, file_format
    from qmsr_oracle.verify import verify_targets

    if file_format(args.cache) == STATS_FORMAT:
        rec = _recorded_cache(args.targets) if pathlib.Path(args.targets).is_file() else ""
        raise UserError(f"`--cache` {args.cache} is a statistics file: verify re-scores every pair from the "
                        "cache's full features, which statistics do not hold; pass the feature cache"
                        + (f" (the targets file records `{rec}`)" if rec else ""))
    report = verify_targets(args.cache, args.targets, tol=args.tol)
    verdict, data = report.verdict, report.as_dict()
    rec = _recorded_cache(args.targets)
    if rec:
        data["targets_cache"] = rec
        if not report.ok and not _same_file(rec, args.cache):
            verdict += f"; the targets were computed from `{rec}`, not `{args.cache}`"
            data["verdict"] = verdict
    if args.json:
        print(json.dumps(clean_json(data)))
    elif not args.quiet:
        print(verdict)
    return 0 if report.ok else 1


def add_parsers(parser) -> None:
    """Add ``verify`` with the command line's ``parser(name, help, description)`` factory."""
    q = parser("verify", "re-score a targets file from the cache and check it",
               "Re-score every pair of a targets file from the cache's full D-dimensional features and check "
               "feasibility, consistency and the stated NDCG@10. Needs the feature cache (a statistics file "
               "does not hold the features). Exit status 0: OK, 1: problems found, 2: bad input.")
    q.add_argument("--cache", required=True, help="the v1 feature cache the targets were computed from")
    q.add_argument("--targets", required=True, help="targets file written by `solve --out`")
    q.add_argument("--tol", type=tolerance, default=1e-9,
                   help="absolute tolerance (finite, >= 0) for weights, scores and NDCG@10")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the verdict")
    q.add_argument("--quiet", action="store_true", help="print nothing; the exit status tells the verdict")
    q.set_defaults(func=cmd_verify)
