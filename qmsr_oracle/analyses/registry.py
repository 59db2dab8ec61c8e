"""The analyses' registry: what ``qmsr-oracle analyze NAME`` runs, in one place.

:data:`ANALYSES` maps each analysis of the action space to an
:class:`Analysis`: its one-line help, its options, its runner and its
report writer. The command line builds ``analyze``'s subcommands from it
(choices, help and options, in this order) and from the router's studies,
:data:`qmsr_oracle.router.studies.ROUTER_ANALYSES` (``transfer``: a study of
a trained router, registered on the router's side so that this package
knows nothing of the router); ``analyze`` runs every entry the same way:

1. ``run(args, session)`` returns the analysis' JSON object;
2. ``report(data, command=...)`` makes its Markdown
   (:mod:`qmsr_oracle.reports.analyses`);
3. the command line prints one of them and, with ``--out DIR``, writes
   ``DIR/NAME.json`` and ``DIR/NAME.md``, then removes the run's journal.

The registry imports nothing of the command line: the command line hands
each entry what it needs, an :class:`OptionKit` (its shared options and
value types) when the parser is built and a :class:`Session` (input,
statistics, journal, progress) when the analysis runs. User errors are
``ValueError`` with one line (the command line prints it, exit 2).

To add an analysis: write its module here (a function of the statistics,
as :mod:`.removal`), its Markdown writer in :mod:`qmsr_oracle.reports.analyses`,
and one entry below.
"""

from __future__ import annotations

import argparse
import contextlib
import pathlib
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple, Protocol

from qmsr_oracle.analyses._game import GAME_SPACES
from qmsr_oracle.analyses.complementarity import complementarity
from qmsr_oracle.analyses.removal import expert_removal
from qmsr_oracle.analyses.shapley import expert_shapley
from qmsr_oracle.oracle import SOLVERS, solve_space
from qmsr_oracle.reports.analyses import complementarity_markdown, removal_markdown, shapley_markdown
from qmsr_oracle.spaces import parse_space

__all__ = ["Analysis", "ANALYSES", "OptionKit", "Session"]


class OptionKit(NamedTuple):
    """The command line's shared options and value types, handed to :attr:`Analysis.add_options`.

    Attributes
    ----------
    common : callable
        ``common(parser, *, solver=True)`` adds the options every analysis of
        the statistics takes: ``--cache``, ``--solver`` (unless
        ``solver=False``), ``--split``, ``--out``, ``--json``, the chunk
        options, ``--seed`` and ``--quiet``.
    seed : callable
        The ``type=`` of a seed option (an integer >= 0).
    at_least : callable
        ``at_least(low, what)``: the ``type=`` of an integer option >= ``low``.
    splits : sequence of str
        The split names (``--split`` choices).
    """

    common: Callable
    seed: Callable
    at_least: Callable
    splits: tuple


class Session(Protocol):
    """What the command line provides to a running analysis (``analyze``'s implementation)."""

    @property
    def progress(self) -> bool:
        """Draw progress bars (not with ``--quiet``; only on a terminal)."""

    def out_dir(self) -> pathlib.Path | None:
        """``--out``, checked (None without it); nothing is created before the results are written."""

    def journal(self, name: str):
        """Open this run's journal ``DIR/NAME.journal/`` (``--out``; ``--resume`` checks it), or None without ``--out``."""

    def load(self, split: str | None = None, *, name: str, **options) -> tuple:
        """``(input path, statistics of split)`` (default ``--split``), the journal's first step.

        ``options``: what the journal records of this analysis (a ``--resume``
        with other options is refused).
        """

    def journalled(self) -> contextlib.AbstractContextManager:
        """The context in which the analysis' solves are the steps of its journal."""

    def input(self) -> pathlib.Path:
        """The input path (``--cache``, or the built-in data)."""

    def surrogate(self, runs: bool) -> dict:
        """The surrogate's options of the command line (``SurrogateOptions`` fields for ``solve_space``).

        ``{}`` when ``runs`` is False (the analysis does not run the surrogate);
        a surrogate option given then is a one-line error.
        """

    def log(self, line: str) -> None:
        """One line for the user (stderr)."""


@dataclass(frozen=True)
class Analysis:
    """One ``analyze NAME`` subcommand.

    Attributes
    ----------
    name : str
        The subcommand, the journal's and the output files' name.
    help : str
        One line: its entry in ``analyze --help`` (and its description, unless ``description``).
    add_options : callable
        ``add_options(parser, kit)`` adds its options (``kit``: :class:`OptionKit`).
    run : callable
        ``run(args, session) -> dict``: the JSON object (``session``: :class:`Session`).
    report : callable
        ``report(data, *, command) -> str``: the Markdown of that object.
    description : str, optional
        The text of ``analyze NAME --help`` (default: ``help``).
    """

    name: str
    help: str
    add_options: Callable[[argparse.ArgumentParser, OptionKit], None]
    run: Callable[[argparse.Namespace, Session], dict]
    report: Callable[..., str]
    description: str | None = None


def _journal_options(sur: dict) -> dict:
    """What a journal records of the surrogate's options (none for the exact solver: its journals unchanged)."""
    return {"surrogate_options": sur} if sur else {}


def _surrogate_json(sur: dict) -> dict:
    """The surrogate's options in an analysis' JSON (``surrogate_options``; none for the exact solver)."""
    from qmsr_oracle.targets import surrogate_attrs  # start-up cost: h5py, not for --help

    return {"surrogate_options": surrogate_attrs(sur, json=True)} if sur else {}


# ----------------------------------------------------------------------------
# removal


def _removal_options(q, kit: OptionKit) -> None:
    kit.common(q)
    q.add_argument("--experts", help="comma-separated experts to analyse; the others are never used (default: all)")
    q.add_argument("--no-reuse", action="store_true", help="solve every subset from scratch (same numbers, slower)")


def _run_removal(args, session: Session) -> dict:
    sur = session.surrogate(args.solver == "surrogate")
    session.journal("removal")
    src, stats = session.load(name="removal", solver=args.solver, experts=args.experts, reuse=not args.no_reuse,
                              **_journal_options(sur))
    t0 = time.perf_counter()
    with session.journalled():
        curves = expert_removal(stats, solver=args.solver, split=args.split, experts=args.experts,
                                reuse=not args.no_reuse, rng=args.seed, progress=session.progress, options=sur)
    data = curves["unrestricted"].as_dict()
    data["single"] = curves["single"].as_dict()
    data.update(solver=args.solver, split=args.split, experts=list(curves["unrestricted"].players),
                seconds_total=time.perf_counter() - t0, cache=str(src), **_surrogate_json(sur))
    return data


# ----------------------------------------------------------------------------
# shapley

_SHAPLEY_DEFAULT_SPACE = "unrestricted"


def _shapley_options(q, kit: OptionKit) -> None:
    kit.common(q)
    q.add_argument("--experts", help="comma-separated experts of the game; the others are never used (default: all)")
    q.add_argument("--space", default=_SHAPLEY_DEFAULT_SPACE,
                   choices=[_SHAPLEY_DEFAULT_SPACE] + [s for s in GAME_SPACES if s != _SHAPLEY_DEFAULT_SPACE],
                   help="the game's space")
    q.add_argument("--method", default="auto", choices=["auto", "exact", "permutation"],
                   help="auto: exact when a timed pilot predicts it fits --budget, else sampling")
    q.add_argument("--budget", type=float, default=900.0,
                   help="seconds allowed to auto's exact computation and to the sampling")
    q.add_argument("--permutations", type=int, help="sampled orders (permutation; reproducible, overrides --budget)")
    q.add_argument("--no-reuse", action="store_true", help="solve every subset from scratch (same numbers, slower)")


def _run_shapley(args, session: Session) -> dict:
    if args.resume and args.method != "exact" and args.permutations is None:
        raise ValueError("`--resume`: a Shapley run bounded by --budget is not reproducible (how far it gets depends "
                         "on time); give --permutations N or --method exact to journal it")
    sur = session.surrogate(args.solver == "surrogate")
    if args.method == "exact" or args.permutations is not None:
        session.journal("shapley")
    src, stats = session.load(name="shapley", solver=args.solver, experts=args.experts, space=args.space,
                              method=args.method, permutations=args.permutations, reuse=not args.no_reuse,
                              **_journal_options(sur))
    with session.journalled():
        res = expert_shapley(stats, space=args.space, solver=args.solver, split=args.split, experts=args.experts,
                             method=args.method, budget=args.budget, n_permutations=args.permutations, seed=args.seed,
                             reuse=not args.no_reuse, progress=session.progress, log=session.log, options=sur)
    data = res.as_dict()
    data.update(space=args.space, solver=args.solver, split=args.split, budget=args.budget, cache=str(src),
                **_surrogate_json(sur))
    return data


# ----------------------------------------------------------------------------
# complementarity


def _complementarity_options(q, kit: OptionKit) -> None:
    kit.common(q, solver=False)
    src = q.add_mutually_exclusive_group(required=True)
    src.add_argument("--targets", help="targets file (`solve --out`) whose weights W are analysed")
    src.add_argument("--solver", choices=sorted(SOLVERS), help="solve the unrestricted targets first")
    q.add_argument("--min-weight", type=float, default=0.05, help="smallest weight W[c, e] that makes an event")


def _run_complementarity(args, session: Session) -> dict:
    from qmsr_oracle.targets import read_targets, targets_of_run  # start-up cost: h5py, not for --help

    sur = session.surrogate(args.solver == "surrogate")
    session.out_dir()
    if args.targets is None:
        session.journal("complementarity")
    elif args.resume:
        raise ValueError("`--resume` applies to complementarity with --solver (it solves first); with --targets "
                         "there is nothing long to resume")
    targets = None if args.targets is None else read_targets(args.targets)
    # a targets file's samples are those of its split (every sample where it names none of them)
    split = args.split if targets is None else targets.attrs.get("split")
    src, stats = session.load(split=split if split in ("test", "train", "val") else "all", name="complementarity",
                              solver=args.solver, **_journal_options(sur))
    if targets is None:
        with session.journalled():
            run = solve_space(stats, parse_space("unrestricted", stats.experts), solver=args.solver,
                              split=args.split, rng=args.seed, progress=session.progress, **sur)
        targets = targets_of_run(run)
    data = complementarity(stats, targets, min_weight=args.min_weight)
    data.update(targets=args.targets, cache=str(src), **_surrogate_json(sur))
    return data


#: The analyses of the action space (paper Sec. IV-E), in ``analyze --help``'s order.
ANALYSES: dict[str, Analysis] = {a.name: a for a in (
    Analysis("removal", "leave-one-out, backward elimination and forward selection of experts",
             _removal_options, _run_removal, removal_markdown),
    Analysis("shapley", "Shapley values of the experts (exact, or permutation sampling with confidence intervals)",
             _shapley_options, _run_shapley, shapley_markdown),
    Analysis("complementarity", "expert events harmful alone and rescued in combination",
             _complementarity_options, _run_complementarity, complementarity_markdown),
)}
