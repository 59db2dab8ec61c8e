"""The parser of every command, and :func:`main` (errors, exit codes, the execution settings of a run)."""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

import solvers._jit as jit
from qmsr_oracle import __version__
from qmsr_oracle._util.atomic import OutputError, announce_replacements
from qmsr_oracle._util.lock import release_all
from qmsr_oracle.execution import Execution, get_backend, using
from qmsr_oracle.execution.journal import forget_open, kept_on_exit
from qmsr_oracle.cli import analyze, reduce, report, router, solve, synth, verify
from qmsr_oracle.cli._examples import epilog
from qmsr_oracle.cli._common import (EXIT_BROKEN_PIPE, EXIT_INTERRUPTED, EXIT_USAGE, HelpFormatter, Parser,
                                     UserError)

__all__ = ["main", "build_parser", "parsers", "reference"]

#: The command modules, in ``qmsr-oracle --help``'s order; each adds its parsers with ``add_parsers(parser)``.
COMMANDS = (solve, reduce, synth, report, verify, analyze, router)


def build_parser() -> Parser:
    p = Parser(prog="qmsr-oracle", description="Privileged ranking oracle for QMSR expert routing.",
               formatter_class=HelpFormatter)
    p.add_argument("--version", action="version", version=f"qmsr-oracle {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def parser(name, text, description=None):
        return sub.add_parser(name, help=text, description=description or text, formatter_class=HelpFormatter)

    for command in COMMANDS:
        command.add_parsers(parser)
    for words, q in parsers(p):
        q.epilog = epilog(" ".join(words))
    return p


def parsers(p, words=()):
    """Every (sub)command parser under ``p`` with its words (``()`` for ``p``), depth first."""
    yield words, p
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, q in action.choices.items():
                yield from parsers(q, words + (name,))


def execution_of(args) -> Execution:
    """The command's :class:`~qmsr_oracle.execution.Execution` from its chunk options (absent ones: the defaults)."""
    if getattr(args, "scheduler", None) is not None and getattr(args, "backend", None) != "dask":
        raise UserError(f"`--scheduler` {args.scheduler} needs `--backend dask`")
    given = {"jobs": getattr(args, "jobs", None), "chunk_size": getattr(args, "chunk_size", None),
             "backend": getattr(args, "backend", None), "scheduler": getattr(args, "scheduler", None)}
    return Execution(**{k: v for k, v in given.items() if v is not None})


#: The commands that run the solver's kernels (the others never compile anything).
SOLVING = ("solve", "reduce", "report", "verify", "analyze", "train", "evaluate")


def compiling(args) -> None:
    """Before a solving command: on an install whose kernels are not compiled yet, start their one-time
    compilation in the background (this run uses their exact twins, the same bits) and say so once; a
    kernel compiled in the foreground (a batch that pays for it) is announced with a moving bar."""
    if getattr(args, "command", None) not in SOLVING:
        return
    from qmsr_oracle.warmup import estimate_seconds, pending, start_background  # start-up cost: h5py, tqdm


    jit.ON_COMPILE = _announce_compile
    todo = pending()
    if todo and start_background():
        print(f"qmsr-oracle: compiling the solver's kernels in the background, once per install (about "
              f"{estimate_seconds(todo):.0f} s); until then this and other runs use their exact Python twins "
              f"(the same numbers, slower on large caches)", file=sys.stderr)


def _announce_compile(kernel, seconds) -> None:
    """One line, then (on a terminal) a bar that moves while numba compiles ``kernel``."""
    from qmsr_oracle._util.progress import interactive  # start-up cost: tqdm

    print(f"qmsr-oracle: compiling the solver's {kernel} kernel, once per install (about {seconds:.0f} s)",
          file=sys.stderr)
    if interactive():
        from qmsr_oracle._util.progress import progress_bar  # start-up cost: tqdm

        def tick():
            with progress_bar(total=round(seconds), desc=f"compiling {kernel}", unit="s") as bar:
                for _ in range(round(seconds)):
                    time.sleep(1.0)
                    bar.update()

        threading.Thread(target=tick, daemon=True).start()


def compiled_now() -> None:
    """Record the kernels this run compiled (their modules are loaded: numba has cached them)."""
    for kernel, t in jit.COMPILED_MIN_SIZE.items():
        if t.module and t.module in sys.modules:
            try:
                if not jit.is_cached(kernel):
                    jit.mark_compiled(kernel)
            except OSError:
                pass


def _stdout_gone() -> int:
    """stdout was closed by the reader (`| head`): silence further writes, exit like SIGPIPE."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass
    return EXIT_BROKEN_PIPE


def main(argv=None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 verify failed, 2 bad input)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        if not argv:  # bare `qmsr-oracle`: the command list, not an error
            build_parser().print_help()
            return 0
        args = build_parser().parse_args(argv)
    except BrokenPipeError:  # `--help | head -1`
        return _stdout_gone()
    except SystemExit:  # --help (exit 0) or an argument error (exit 2): flush the help text now
        try:
            sys.stdout.flush()
        except BrokenPipeError:
            return _stdout_gone()
        raise
    from qmsr_oracle.cache import CacheError  # start-up cost: h5py, not needed for `--help` or an argument error

    announce_replacements("qmsr-oracle")  # an output replacing a file says so on stderr
    try:
        return _run(args, CacheError)
    finally:
        announce_replacements(None)
        release_all()
        forget_open()  # the outputs' locks (one writer per output): the next command may write them


def _run(args, CacheError) -> int:
    try:
        compiling(args)
        # one execution for the whole command; its backend's session (Dask: one LocalCluster) spans it too
        with using(execution_of(args)) as ex, get_backend(ex.backend).session(jobs=ex.jobs, scheduler=ex.scheduler):
            code = args.func(args)
        compiled_now()
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        return _stdout_gone()
    except (CacheError, UserError, OutputError, ValueError, TypeError, FileNotFoundError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        if "cache" in vars(args) and args.cache is None:  # no error names an option the user did not give
            msg = msg.replace("`--cache`", "the built-in default data")
        print(f"qmsr-oracle: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        from qmsr_oracle._util.progress import interactive  # start-up cost: tqdm

        # what the interruption kept: each journal with its chunks (one without any is removed)
        kept = [f"{n}{'' if total is None else f' of {total}'} chunks kept in {path}"
                for path, n, total in kept_on_exit()]
        line = "qmsr-oracle: interrupted" + (f"; {'; '.join(kept)}: rerun the same command with --resume"
                                             if kept else "")
        # a bar may have left the cursor mid-line on a terminal
        print(("\n" if interactive() else "") + line, file=sys.stderr)
        return EXIT_INTERRUPTED


def reference() -> str:
    """Every command's options as Markdown, ``docs/cli.md``'s reference (``tests/test_cli_help.py`` compares them)."""
    out = []
    for words, p in parsers(build_parser()):
        if not words:
            continue
        formatter = p._get_formatter()
        rows = []
        for action in p._actions:
            if not action.option_strings or action.help is argparse.SUPPRESS:
                continue
            if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                continue
            text = " ".join(formatter._expand_help(action).split()) if action.help else ""
            text = text.replace("|", "\\|")
            rows.append(f"| `{', '.join(action.option_strings)}` | {text} |")
        if not rows:
            continue
        out += [f"### `qmsr-oracle {' '.join(words)}`", "", " ".join((p.description or "").split()), "",
                "| option | meaning |", "|---|---|", *rows, ""]
    return "\n".join(out)
