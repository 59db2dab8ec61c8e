"""``qmsr-oracle report baselines|coverage|all|router``: the reports (:mod:`qmsr_oracle.reports`)."""

from __future__ import annotations

import pathlib
import sys

from qmsr_oracle._util.atomic import check_out_dir
from qmsr_oracle.cli._common import (CACHE_HELP, QUIET_HELP, SEED, SPLITS, UserError, add_chunk_options,
                                     command_line, int_at_least, progress, resolve_input)
from qmsr_oracle.oracle import SOLVERS
from qmsr_oracle.router.variants import variant_of_option

__all__ = ["add_parsers", "cmd_report"]

#: ``report``'s choices, in its help's order.
REPORTS = ("baselines", "coverage", "all", "router")


def cmd_report(args) -> int:
    out_dir = check_out_dir(args.out if args.out else "reports")
    kw = dict(progress=progress(args), split=args.split)
    router_only = [f"--{n}" for n in ("router", "shared", "analysis", "bootstrap", "seed")
                   if getattr(args, n) is not None]
    if args.which != "all" and any(getattr(args, k) is not None for k in
                                   ("shapley_budget", "shapley_permutations", "removal", "coverage")):
        raise UserError("`--shapley-budget`, `--shapley-permutations`, `--removal` and `--coverage` apply to "
                        "`report all` only")
    if args.which == "router":
        return _cmd_report_router(args, out_dir)
    if router_only:
        raise UserError(f"`{router_only[0]}` applies to `report router` only")
    if args.which == "all":
        return _cmd_report_all(args, resolve_input(args), out_dir)
    # start-up cost: h5py (statistics), matplotlib (the coverage figure), not for --help
    from qmsr_oracle.reports.tables import baselines_report, coverage_report, solvers_iv

    if args.which == "baselines":
        if args.solvers is not None:
            raise UserError("`--solvers` applies to `report coverage` only")
        src = resolve_input(args)
        paths = baselines_report(src, out_dir, **kw)
    else:
        solvers = solvers_iv("exact" if args.solvers is None else args.solvers)
        src = resolve_input(args)
        paths = coverage_report(src, out_dir, solvers=solvers, **kw)
    md = paths["markdown"]
    print(pathlib.Path(md).read_text(), end="")
    print("written: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def _cmd_report_router(args, out_dir) -> int:
    """``report router`` (issue 11 §5): Tables 1-3, expert use and rho (:mod:`qmsr_oracle.reports.router`)."""
    from qmsr_oracle.reports.router import router_report  # start-up cost: torch, h5py, matplotlib when it runs

    if args.router is None:
        raise UserError("`report router` needs `--router ROUTER` (a router folder written by `train`)")
    if args.solvers is not None:
        raise UserError("`--solvers` applies to `report coverage` only")
    paths = router_report(resolve_input(args), out_dir, router=args.router, shared=args.shared,
                          analysis=args.analysis, split=args.split,
                          n_boot=1000 if args.bootstrap is None else args.bootstrap,
                          seed=0 if args.seed is None else args.seed, progress=progress(args),
                          command=command_line())
    print(pathlib.Path(paths["markdown"]).read_text(), end="")
    print("written: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def _cmd_report_all(args, src, out_dir) -> int:
    """``report all``: the self-contained HTML page (:mod:`qmsr_oracle.reports.full`)."""
    # start-up cost: h5py (statistics), matplotlib (the page's figures), not for --help
    from qmsr_oracle.stats import load_stats
    from qmsr_oracle.reports.full import full_report

    if args.solvers is not None:
        raise ValueError("`--solvers` applies to `report coverage` only (`report all` uses exact and surrogate)")
    stats = load_stats(src, split=args.split, progress=progress(args))  # only the split's rows
    budget, orders = getattr(args, "shapley_budget", None), getattr(args, "shapley_permutations", None)
    if budget is not None and not budget > 0:
        raise ValueError(f"`--shapley-budget` must be a positive number of seconds; found {budget!r}")
    if orders is not None and orders < 2:
        raise ValueError(f"`--shapley-permutations` must be an integer >= 2; found {orders!r}")
    paths = full_report(stats, src, out_dir, split=args.split, progress=progress(args),
                        shapley_budget=900.0 if budget is None else budget, shapley_permutations=orders,
                        removal_from=getattr(args, "removal", None), coverage_from=getattr(args, "coverage", None),
                        command=command_line(), log=lambda line: print(line, file=sys.stderr))
    print(pathlib.Path(paths["markdown"]).read_text())
    print("written: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def add_parsers(parser) -> None:
    """Add ``report`` with the command line's ``parser(name, help, description)`` factory."""
    q = parser("report", "write a report (Markdown, JSON, PNG)")
    q.add_argument("which", choices=list(REPORTS),
                   help="baselines: Table 1 rows (Raw, fixed experts, Uniform); coverage: Table 4 gain coverage; "
                   "all: one self-contained HTML page with every table and the analyses; router: a trained "
                   "router's Tables 1-3, expert use and rho distribution (router.md, router.json, router.png)")
    q.add_argument("--cache", help=CACHE_HELP)
    q.add_argument("--out", help="output folder, created when the report is written (default: reports/)")
    q.add_argument("--split", default="test", choices=SPLITS, help="samples to report on")
    add_chunk_options(q, resume=False)
    q.add_argument("--solvers", help="coverage only: comma-separated solvers, from "
                   + ", ".join(sorted(SOLVERS)) + " (default: exact)")
    q.add_argument("--router", help="router only: the router folder of Table 1 (required by `report router`; default: none)")
    q.add_argument("--shared", help="router only: image-query shared router "
                   f"(`train --variant {variant_of_option('--shared').name}`) for "
                   "Table 1's shared row (default: the row is reported missing)")
    q.add_argument("--analysis", help="router only: analysis router "
                   f"(`train --variant {variant_of_option('--analysis').name}`) for Table 3 "
                   "(default: Table 3 is reported missing)")
    q.add_argument("--bootstrap", type=int_at_least(1, "the number of bootstrap replicates"),
                   help="router only: Table 3's image-grouped bootstrap replicates (default: 1000)")
    q.add_argument("--seed", type=SEED, help="router only: seed of Table 3's bootstrap (default: 0)")
    q.add_argument("--shapley-budget", type=float, metavar="SECONDS",
                   help="all only: seconds for the Shapley values (auto: exact if predicted to fit, else "
                   "sampled orders; default 900)")
    q.add_argument("--shapley-permutations", type=int, metavar="N",
                   help="all only: sample exactly N orders for the Shapley values (reproducible; overrides the budget; "
                   "default: none, the budget decides)")
    q.add_argument("--removal", metavar="FILE",
                   help="all only: removal.json of an earlier `analyze removal --out` on this cache and split "
                   "(checked), instead of solving the curves again (default: solve them)")
    q.add_argument("--coverage", metavar="FILE",
                   help="all only: coverage.json of an earlier `report coverage --solvers exact,surrogate --out` "
                   "on this cache and split (checked; coverage.png beside it) (default: solve it)")
    q.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    q.set_defaults(func=cmd_report)
