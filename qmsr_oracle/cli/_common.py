"""What the commands share: the parser, its help format, value types, errors, exit codes, input and output checks.

The leaf of the command line (every command module imports it; it imports
no command). Nothing here loads a heavy module at import: the helpers that
need one (torch for ``--device``, tqdm for the progress bars) import it when
called.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import re
import shlex
import sys
import textwrap

from qmsr_oracle._util.atomic import check_out_file
from qmsr_oracle.execution import DEFAULT_CHUNK_SIZE, backend_names
from qmsr_oracle.datasets import default_cache
from qmsr_oracle import __version__
from qmsr_oracle.execution.journal import Journal

__all__ = ["EXIT_USAGE", "EXIT_BROKEN_PIPE", "EXIT_INTERRUPTED", "SPLITS", "UserError", "Parser", "HelpFormatter",
           "int_at_least", "tolerance", "JOBS", "CHUNK", "SEED", "progress", "resolve_input", "check_out",
           "check_device", "fmt", "journal", "add_chunk_options", "add_surrogate_options", "surrogate_options",
           "positive", "command_line", "CACHE_HELP", "QUIET_HELP"]

EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 128 + 13  # SIGPIPE, as the shell reports for `yes | head -1`
EXIT_INTERRUPTED = 130
SPLITS = ("test", "train", "val", "all")

CACHE_HELP = ("v1 feature cache or statistics file (from `reduce`) "
              "(default: the built-in `small` synthetic data in $QMSR_ORACLE_HOME, generated on first use)")
QUIET_HELP = "no progress bars (bars are drawn only when stderr is a terminal)"


class UserError(ValueError):
    """An error in the command's arguments (printed as one line, exit 2)."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors that name the subcommand and its ``--help`` (exit 2)."""

    def error(self, message):
        message = " ".join(str(message).split())
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but an unknown argument is reported by the subcommand it was given to."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            self.chosen(ns).error("unrecognized arguments: " + " ".join(extras))
        return ns

    def chosen(self, ns) -> argparse.ArgumentParser:
        """The innermost (sub)command parser that ``ns`` selects."""
        parser = self
        while True:
            sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
            name = None if sub is None else getattr(ns, sub.dest, None)
            if name not in getattr(sub, "choices", {}):
                return parser
            parser = sub.choices[name]

    def format_help(self):
        for group in self._mutually_exclusive_groups:  # a required choice between options: say so in each
            if group.required:
                names = [a.option_strings[0] for a in group._group_actions]
                for action in group._group_actions:
                    action.one_of = names
        return super().format_help()


def _hang(line: str, width: int) -> str:
    """An indented line (a table row ``  name   text``) wrapped under its text column; a command is kept whole."""
    if len(line) <= width or line.lstrip().startswith("qmsr-oracle "):
        return line
    m = re.match(r"^(\s*\S+(?:\s\S+)*?\s{2,})", line) or re.match(r"^(\s*)", line)
    hang = " " * len(m.group(1))
    return "\n".join(textwrap.wrap(line, width, subsequent_indent=hang, break_on_hyphens=False))


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default (or says it is required); descriptions are wrapped.

    A paragraph of a description or epilog whose lines are indented (examples, tables) is kept as
    written; the others are wrapped to the terminal's width.
    """

    def _fill_text(self, text, width, indent):
        paragraphs = text.split("\n\n")
        out = []
        for para in paragraphs:
            lines = para.splitlines()
            if any(line.startswith(" ") for line in lines):
                out.append("\n".join(_hang(indent + line, width) for line in lines))
            else:
                out.append(super()._fill_text(para, width, indent))
        return "\n\n".join(out)

    def _get_help_string(self, action):
        text = action.help or ""
        if not action.option_strings or "default" in text or action.default is argparse.SUPPRESS:
            return text
        if getattr(action, "one_of", None):
            return text + f" (one of {', '.join(action.one_of)} is required)"
        if action.required:
            return text + " (required)"
        if isinstance(action, argparse._StoreTrueAction):
            return text + " (default: off)"
        if action.default is None:
            return text + " (default: none)"
        return text + " (default: %(default)s)"

    def _split_lines(self, text, width):
        # never break inside a hyphenated name (`paper-test`, `raw-normalised`): it is one word
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


def int_at_least(low: int, what: str):
    """The ``type=`` of an integer option >= ``low`` (``what`` names it in the error)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer >= {low}; found `{text}`") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{what} must be an integer >= {low}; found {value}")
        return value
    return parse


def tolerance(text: str) -> float:
    """The ``type=`` of a tolerance: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; found `{text}`") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; found `{text}`")
    return value


def positive(what: str):
    """The ``type=`` of a finite number > 0 (``what`` names it in the error)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a finite number > 0; found `{text}`") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{what} must be a finite number > 0; found `{text}`")
        return value
    return parse


JOBS = int_at_least(1, "the number of workers")
CHUNK = int_at_least(1, "the chunk size")
SEED = int_at_least(0, "the seed")  # one rule for `solve` and `synth` (numpy seeds are >= 0)


def progress(args) -> bool:
    """Progress bars: not with ``--quiet``, and only when stderr is a terminal."""
    from qmsr_oracle._util.progress import interactive  # start-up cost: tqdm, not for --help

    return not getattr(args, "quiet", False) and interactive()


def resolve_input(args) -> pathlib.Path:
    """``--cache``, or the built-in data (generated on first use)."""
    if getattr(args, "cache", None):
        return pathlib.Path(args.cache)
    return default_cache(progress=progress(args))


def check_out(out, *inputs) -> pathlib.Path | None:
    """``--out`` as a file: writable, and not one of the inputs (checked before any work)."""
    if out is None:
        return None
    out = check_out_file(out)
    for inp in inputs:
        if inp is not None and pathlib.Path(inp).exists() and out.exists() and out.resolve() == pathlib.Path(inp).resolve():
            raise UserError(f"`--out` {out} is an input of this command; refusing to overwrite it")
    return out


def check_device(device: str) -> None:
    """A torch device this machine can use (before any work)."""
    if device == "cpu":
        return
    import torch  # start-up cost: only a command given another device than cpu loads torch here

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise UserError(f"`--device`: `{device}` is not a torch device (cpu, cuda, cuda:1, ...)") from None
    if dev.type == "cuda":
        if not torch.backends.cuda.is_built():
            raise UserError(f"`--device {device}`: this torch build has no CUDA support; use --device cpu "
                            "or install a CUDA build of torch")
        if not torch.cuda.is_available():
            raise UserError(f"`--device {device}`: no CUDA GPU is visible to torch; use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UserError(f"`--device {device}`: only {torch.cuda.device_count()} CUDA device(s) visible")
    try:
        torch.empty(1, device=dev)
    except Exception as exc:  # noqa: BLE001 - any backend failure is the user's device choice
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"`--device {device}`: cannot use it ({reason})") from None


def fmt(x) -> str:
    """A metric in a printed table: 4 decimals, "—" when missing."""
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"


def journal(args, out):
    """The journal of this run beside ``out`` (``--resume``; None without an output), checked before any work."""
    resume = getattr(args, "resume", False)
    if out is None:
        if resume:
            raise UserError("`--resume` needs `--out`: the journal of a run is kept beside its output")
        return None
    return Journal(out, resume=resume, command="qmsr-oracle", version=__version__)


def add_chunk_options(q, *, resume: bool = True) -> None:
    """``--jobs``, ``--chunk-size``, ``--backend``, ``--scheduler`` and (``resume``) ``--resume`` of a command over chunks."""
    q.add_argument("--jobs", type=JOBS, default=1,
                   help="worker processes over the chunks (results do not depend on it, bit for bit)")
    q.add_argument("--chunk-size", type=CHUNK, default=DEFAULT_CHUNK_SIZE, metavar="N",
                   help="images (reduce) or samples (solvers; the surrogate rounds it to whole groups of 512 "
                   "samples) per chunk: the unit of work, of memory and of the journal; chunk boundaries depend on "
                   "it alone, and the numbers on neither it nor --jobs")
    q.add_argument("--backend", choices=backend_names(), default="loky",
                   help="how chunks run: `loky` (joblib worker processes on this machine, with --jobs > 1) or "
                   "`dask` (tasks on a Dask distributed cluster: a LocalCluster of --jobs worker processes started "
                   "for the command and closed after it, or the cluster of --scheduler); the same numbers, bit for bit")
    q.add_argument("--scheduler", metavar="ADDRESS",
                   help="with --backend dask: an existing Dask scheduler (e.g. tcp://host:8786, from `dask scheduler`); "
                   "its workers need qmsr-oracle installed and read access to the cache path (default: none; with "
                   "--backend dask, a LocalCluster started for the command)")
    if resume:
        q.add_argument("--resume", action="store_true",
                       help="continue a killed run from its journal beside the output (OUT.journal/; analyze: "
                       "DIR/ANALYSIS.journal/); without it, a run refuses to start over an existing journal")


def command_line(default: str = "qmsr-oracle analyze") -> str:
    """This process' command line as a report states it (``default`` when it has no arguments)."""
    return "qmsr-oracle " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else default


#: ``--FLAG``s of the surrogate's tunable options (:data:`solvers.surrogate.TUNABLE`), by field.
_SURROGATE_FLAGS = {"restarts": "--restarts", "max_iter": "--max-iter", "gamma": "--gamma",
                    "gamma_final": "--gamma-final", "lr": "--lr", "vertex_starts": "--vertex-starts"}


def add_surrogate_options(q, *, where: str = "with --solver surrogate") -> None:
    """``--surrogate PRESET`` and the surrogate's tunable options (each overrides the preset's field).

    ``where`` says in the help which runs use them. Their defaults are
    None (not given): :func:`surrogate_options` fills in the preset's.
    """
    from solvers.surrogate.options import SURROGATE_PRESETS  # numpy only: the options load no torch

    d = SURROGATE_PRESETS["default"]
    p = SURROGATE_PRESETS["paper"]
    g = q.add_argument_group("surrogate options", f"the surrogate's optimisation ({where}); each option overrides "
                             "the field of --surrogate's preset; the targets file records every field")
    g.add_argument("--surrogate", choices=list(SURROGATE_PRESETS), default="default",
                   help=f"options preset: default (restarts {d.restarts}, max-iter {d.max_iter}, gamma {d.gamma:g}"
                   + (f" -> {d.gamma_final:g}" if d.gamma_final is not None else "")
                   + f", lr {d.lr:g}) or paper (the paper's plain method: one run from Raw, max-iter {p.max_iter}, "
                   f"gamma {p.gamma:g}, lr {p.lr:g})")
    g.add_argument("--restarts", type=int_at_least(0, "the number of restarts"), metavar="N",
                   help="extra runs from seeded random starts (default: the preset's)")
    g.add_argument("--max-iter", type=int_at_least(0, "the number of steps"), metavar="N",
                   help="gradient steps per run (default: the preset's)")
    g.add_argument("--gamma", type=positive("gamma"), metavar="G",
                   help="pairwise score scale of the loss (default: the preset's)")
    g.add_argument("--gamma-final", type=positive("the final gamma"), metavar="G",
                   help="anneal gamma geometrically to G over the steps (default: the preset's)")
    g.add_argument("--lr", type=positive("the step size"), metavar="X", help="Adam step size (default: the preset's)")
    g.add_argument("--vertex-starts", action="store_true", default=None,
                   help="also run from every allowed expert vertex (about K+1 times the time) "
                   "(default: the preset's)")


def surrogate_options(args, *, runs: bool, why: str = "--solver surrogate") -> dict:
    """The surrogate's options of this command: every :class:`~solvers.surrogate.SurrogateOptions` field.

    ``runs``: whether the command runs the surrogate; if not, giving any
    surrogate option is an error naming it (``why``: what would run it).
    Returns the keyword arguments of ``solve_space`` (all the fields but
    ``track_loss``, which the oracle sets), ``{}`` when ``runs`` is False.
    """
    from solvers.surrogate.options import surrogate_preset  # numpy only: the options load no torch

    given = {field: getattr(args, field) for field in _SURROGATE_FLAGS if getattr(args, field, None) is not None}
    preset = getattr(args, "surrogate", "default")
    if not runs:
        if given:
            raise UserError(f"`{_SURROGATE_FLAGS[next(iter(given))]}` applies to the surrogate only ({why})")
        if preset != "default":
            raise UserError(f"`--surrogate {preset}` applies to the surrogate only ({why})")
        return {}
    try:
        opts = surrogate_preset(preset, **given)
    except (TypeError, ValueError) as err:
        raise UserError(str(err)) from None
    out = opts.as_dict()
    out.pop("track_loss")
    return out
