"""``qmsr-oracle report baselines|coverage|all|router``: the reports (:mod:`qmsr_oracle.reports`)."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from qmsr_oracle._util.atomic import check_out_dir
from qmsr_oracle.cli._common import (CACHE_HELP, QUIET_HELP, SEED, SPLITS, UserError, add_chunk_options,
                                     add_surrogate_options, command_line, int_at_least, progress, resolve_input,
                                     surrogate_options)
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
    runs = args.which == "all" or (args.which == "coverage" and args.solvers is not None
                                   and "surrogate" in [s.strip() for s in args.solvers.split(",")])
    sur = surrogate_options(args, runs=runs, why="report all, or report coverage --solvers with surrogate")
    if args.which == "router":
        return _cmd_report_router(args, out_dir)
    if router_only:
        raise UserError(f"`{router_only[0]}` applies to `report router` only")
    if args.which == "all":
        return _cmd_report_all(args, resolve_input(args), out_dir, sur)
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
        paths = coverage_report(src, out_dir, solvers=solvers, surrogate=sur or None, **kw)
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


def _cmd_report_all(args, src, out_dir, surrogate) -> int:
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
                        command=command_line(), log=lambda line: print(line, file=sys.stderr), surrogate=surrogate)
    summary = json.loads(pathlib.Path(paths["json"]).read_text())["summary"]["text"]
    print("\n".join(summary + [f"report: {paths['html']}"]))
    print("written: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


#: Each report's one-line help and its description (``report NAME --help``).
_HELP = {
    "baselines": ("Table 1 rows: Raw, each fixed expert, Uniform",
                  "Table 1's baseline rows (Raw, each fixed expert, Uniform) on a cache: report.md-style "
                  "Markdown on stdout, baselines.md and baselines.json in --out."),
    "coverage": ("Table 4: gain coverage of the single-expert and unrestricted spaces",
                 "Table 4: the NDCG@10 of Raw, the single-expert and the unrestricted oracle and the share of "
                 "the unrestricted gain each keeps, for the exact oracle and optionally the surrogate; "
                 "coverage.md, coverage.json and coverage.png in --out."),
    "all": ("one self-contained HTML page with every table and analysis",
            "One HTML page with its figures embedded (no network needed): Table 1 baselines, Table 4 (exact "
            "and surrogate), the removal curves, Shapley values, complementary rescue, expert use and rho, "
            "and the Fig. 7 view; also report.md, report.json and the PNGs. Prints a short summary and the "
            "page's path."),
    "router": ("a trained router's Tables 1-3, expert use and rho distribution",
               "A trained router's Table 1 (with the image-query shared row from --shared), Table 2 (seen and "
               "unseen categories, on a category-disjoint cache), Table 3 (routing transfer, from --analysis), "
               "its expert use and the distribution of its rho: router.md, router.json, router.png in --out. "
               "What cannot be made is listed as missing, never filled in."),
}

#: The reports each option applies to; given to another report it is accepted and refused with one line.
_ONLY = {"--solvers": ("coverage",), "--router": ("router",), "--shared": ("router",), "--analysis": ("router",),
         "--bootstrap": ("router",), "--seed": ("router",), "--shapley-budget": ("all",),
         "--shapley-permutations": ("all",), "--removal": ("all",), "--coverage": ("all",)}


def add_parsers(parser) -> None:
    """Add ``report`` and its four reports with the command line's ``parser(name, help, description)`` factory."""
    top = parser("report", "write a report (Markdown, JSON, PNG)",
                 "Write one report as Markdown, JSON and PNG files in --out (`all`: one self-contained HTML "
                 "page); `qmsr-oracle report REPORT --help` gives its options.")
    which = top.add_subparsers(dest="which", required=True, metavar="REPORT")
    for name in REPORTS:
        q = which.add_parser(name, help=_HELP[name][0], description=_HELP[name][1],
                             formatter_class=top.formatter_class)
        _add_options(_Only(q, name))
        q.set_defaults(func=cmd_report)


class _Only:
    """``add_argument`` of one report: an option of another report is accepted but hidden from its help."""

    def __init__(self, q, name):
        self.q, self.name = q, name

    def add_argument(self, *names, **kw):
        only = _ONLY.get(names[0])
        if only is not None and self.name not in only:
            kw["help"] = argparse.SUPPRESS
        return self.q.add_argument(*names, **kw)

    def __getattr__(self, attr):
        return getattr(self.q, attr)


def _add_options(q) -> None:
    """The options of a report (``q``: its parser, through :class:`_Only`)."""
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
    add_surrogate_options(q, where="report all, and report coverage --solvers with surrogate")
