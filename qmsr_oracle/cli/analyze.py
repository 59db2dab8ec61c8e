"""``qmsr-oracle analyze NAME``: the analyses, built from their registries.

The subcommands, their help and their options come from
:data:`qmsr_oracle.analyses.ANALYSES` (the action space's analyses) and
:data:`qmsr_oracle.router.studies.ROUTER_ANALYSES` (the router's studies),
in that order. Every analysis runs the same way: its runner returns the
JSON object (given a :class:`Session`: input, statistics, journal,
progress), its report writer makes the Markdown; this module prints one of
them (``--json``) and, with ``--out DIR``, writes ``DIR/NAME.json`` and
``DIR/NAME.md`` (atomically; the Markdown states the command that made it),
then removes the run's journal.
"""

from __future__ import annotations

import json
import pathlib
import sys

from qmsr_oracle._util.atomic import check_out_dir
from qmsr_oracle.execution import current, using
from qmsr_oracle import __version__
from qmsr_oracle.execution.journal import Journal
from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.analyses.registry import ANALYSES, OptionKit
from qmsr_oracle.cli._common import (SEED, SPLITS, HelpFormatter, UserError, add_chunk_options,
                                     add_surrogate_options, command_line, int_at_least, progress, resolve_input,
                                     surrogate_options)
from qmsr_oracle.oracle import SOLVERS
from qmsr_oracle.reports.analyses import write_analysis
from qmsr_oracle.router.studies import ROUTER_ANALYSES

__all__ = ["add_parsers", "Session"]

#: Every ``analyze`` subcommand, in its help's order.
_ALL = {**ANALYSES, **ROUTER_ANALYSES}


class Session:
    """What an analysis' runner gets from the command line (:class:`qmsr_oracle.analyses.registry.Session`)."""

    def __init__(self, args):
        self.args = args
        self.run_journal = None

    @property
    def progress(self) -> bool:
        return progress(self.args)

    def out_dir(self) -> pathlib.Path | None:
        return None if self.args.out is None else check_out_dir(self.args.out)

    def journal(self, name: str):
        """The journal of ``analyze NAME`` in ``--out`` (``DIR/NAME.journal/``; None without ``--out``), checked now."""
        out = self.out_dir()
        resume = getattr(self.args, "resume", False)
        if out is None:
            if resume:
                raise UserError("`--resume` needs `--out`: the journal of a run is kept beside its output")
            return None
        out.mkdir(exist_ok=True)  # the lock and the journal live in it (its parent exists: check_out_dir)
        self.run_journal = Journal(out / name, resume=resume, command="qmsr-oracle", version=__version__)
        return self.run_journal

    def load(self, split=None, *, name, **options):
        """The input and its statistics for ``split`` (default ``--split``: only its rows are read).

        With a journal (``analyze NAME --out DIR``), it is opened first (``options``: what the
        analysis records in it), and a cache that has to be reduced (no valid statistics file
        beside it) is reduced as the journal's first step, so ``--resume`` does not reduce again.
        """
        from qmsr_oracle.stats import cache_identity, load_stats  # start-up cost: h5py, not for --help

        src = resolve_input(self.args)
        if self.run_journal is not None:
            self.run_journal.path.parent.mkdir(parents=True, exist_ok=True)
            self.run_journal.open({"command": f"analyze {name}", "input": str(pathlib.Path(src).resolve()),
                                   "input_identity": cache_identity(src), "split": self.args.split,
                                   "seed": getattr(self.args, "seed", None), "chunk_size": current().chunk_size,
                                   **options})
        with self.journalled():
            return src, load_stats(src, split=split or self.args.split, progress=self.progress)

    def journalled(self):
        """The chunk settings of the analysis: its solves are the steps of its journal."""
        return using(journal=self.run_journal)

    def input(self) -> pathlib.Path:
        return resolve_input(self.args)

    def surrogate(self, runs: bool) -> dict:
        """The surrogate's options (``--surrogate``, ``--restarts``, ...): ``{}`` unless ``runs``."""
        return surrogate_options(self.args, runs=runs)

    def log(self, line: str) -> None:
        print(line, file=sys.stderr)


def cmd_analyze(args) -> int:
    """Run ``analyze NAME``: its runner, its report, then print and (``--out``) write both."""
    analysis = _ALL[args.analysis]
    session = Session(args)
    data = analysis.run(args, session)
    md = analysis.report(data, command=command_line())
    data = clean_json(data)
    out = session.out_dir()
    if out is not None:
        json_path, md_path = write_analysis(out, analysis.name, data, md)
        if session.run_journal is not None:
            session.run_journal.remove()
        print(f"written: {json_path}, {md_path}", file=sys.stderr)
    if args.json:
        print(json.dumps(data))
    else:
        print(md, end="")
    return 0


def _common_options(q, *, solver=True):
    """The options of every analysis of the statistics (:attr:`OptionKit.common`)."""
    q.add_argument("--cache", help="v1 feature cache or statistics file (from `reduce`) "
                   "(default: the built-in `small` synthetic data in $QMSR_ORACLE_HOME)")
    if solver:
        q.add_argument("--solver", default="exact", choices=sorted(SOLVERS),
                       help="oracle of every subset: exact (certified) or surrogate")
    q.add_argument("--split", default="test", choices=SPLITS, help="samples to analyse")
    q.add_argument("--out", help="folder for <analysis>.json and <analysis>.md (default: none written)")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the table")
    add_chunk_options(q)
    q.add_argument("--seed", type=SEED, default=0, help="seed of the surrogate (and of Shapley's sampling)")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    add_surrogate_options(q)


def add_parsers(parser) -> None:
    """Add ``analyze`` and one subcommand per registered analysis (``parser``: the command line's factory)."""
    p = parser("analyze", f"analyses: {', '.join(ANALYSES)} (action space), {', '.join(ROUTER_ANALYSES)} (router)",
               "Which experts the oracle needs, and together (paper Sec. IV-E). Each analysis prints a table "
               "(or one JSON object with --json) and writes <analysis>.json and <analysis>.md with --out.")
    which = p.add_subparsers(dest="analysis", required=True, metavar="ANALYSIS")
    kit = OptionKit(common=_common_options, seed=SEED, at_least=int_at_least, splits=SPLITS)
    for analysis in _ALL.values():
        q = which.add_parser(analysis.name, help=analysis.help, description=analysis.description or analysis.help,
                             formatter_class=HelpFormatter)
        analysis.add_options(q, kit)
        q.set_defaults(func=cmd_analyze)
