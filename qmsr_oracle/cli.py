"""The ``qmsr-oracle`` command line.

Subcommands: ``synth``, ``reduce``, ``solve``, ``report baselines``,
``report coverage``, ``report all``, ``report router``, ``verify``, ``analyze`` (``_cli_analyze``),
``train``, ``evaluate`` (the student router, ``_cli_router``).

* Every user error (a bad argument, an invalid cache, an output path that
  cannot be written) prints **one line** on stderr and exits with status 2;
  never a traceback. Argument errors name the subcommand and its ``--help``
  instead of printing the usage block.
* Output paths are checked before any work starts, and nothing is created
  when a command fails (see :mod:`qmsr_oracle._util.atomic`).
* Progress bars are drawn only when stderr is a terminal (``--quiet``: never).
* A closed stdout (``qmsr-oracle solve ... | head -1``) ends the command
  quietly with status 141, what a shell reports for a program killed by
  SIGPIPE (``yes | head -1``); Ctrl-C prints ``interrupted`` on its own line
  and exits with 130.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import time

from qmsr_oracle._util.jsonutil import clean_json

__all__ = ["main", "build_parser"]

EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 128 + 13  # SIGPIPE, as the shell reports for `yes | head -1`
EXIT_INTERRUPTED = 130
SPLITS = ("test", "train", "val", "all")


class UserError(ValueError):
    """An error in the command's arguments (printed as one line, exit 2)."""


def _progress(args) -> bool:
    """Progress bars: not with ``--quiet``, and only when stderr is a terminal."""
    from qmsr_oracle._util.progress import interactive

    return not getattr(args, "quiet", False) and interactive()


def _resolve_input(args) -> pathlib.Path:
    from qmsr_oracle.datasets import default_cache

    if getattr(args, "cache", None):
        return pathlib.Path(args.cache)
    return default_cache(progress=_progress(args))


def _check_out(out, *inputs) -> pathlib.Path | None:
    """``--out`` as a file: writable, and not one of the inputs (checked before any work)."""
    from qmsr_oracle._util.atomic import check_out_file

    if out is None:
        return None
    out = check_out_file(out)
    for inp in inputs:
        if inp is not None and pathlib.Path(inp).exists() and out.exists() and out.resolve() == pathlib.Path(inp).resolve():
            raise UserError(f"`--out` {out} is an input of this command; refusing to overwrite it")
    return out


def _check_split(stats, split: str, src) -> None:
    if stats.select(split).size == 0:
        raise UserError(f"`--split`: split '{split}' has no samples in {src}")


def _check_space_args(args) -> None:
    """Space name syntax and ``--experts`` combinations, before any data is read."""
    from qmsr_oracle.spaces import SPACES, space_names

    base = args.space.partition(":")[0]
    if base not in SPACES:
        raise UserError(f"`--space`: unknown space `{args.space}`; choose one of {', '.join(space_names())}")
    if args.experts is None:
        return
    names = [e.strip() for e in args.experts.split(",") if e.strip()]
    if not names:
        raise UserError(f"`--experts`: empty expert list `{args.experts}`; give one or more comma-separated expert names")
    if base in ("raw", "fixed"):
        raise UserError(f"`--experts` does not apply to `--space {args.space}` "
                        f"({'Raw uses no expert' if base == 'raw' else 'it names its one expert'}); "
                        "it restricts single, unrestricted and uniform")


def _check_device(device: str) -> None:
    """A torch device this machine can use (before any work)."""
    if device == "cpu":
        return
    import torch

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


def _fmt(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"


def run_json(run, *, seconds, cache) -> dict:
    """The ``--json`` object of ``solve`` (contract keys first, extras after)."""
    from qmsr_oracle.oracle import SEPARATION_TOL

    out = {
        "space": run.space.name,
        "solver": run.solver,
        "experts": list(run.space.allowed),
        "split": run.split,
        "n_samples": run.summary.n_samples,
        "n_scored": run.summary.n_scored,
        "metrics": dict(run.summary.metrics),
        "seconds": seconds,
    }
    if run.bound is not None:
        out["bound@10"] = run.mean_bound
        out["n_tight"] = run.n_tight
        out["separation_tol"] = SEPARATION_TOL
        out["n_certified"] = run.n_certified
        out["n_uncertified"] = run.n_uncertified
        out["n_bounded"] = run.n_bounded
        out["mean_gap"] = run.mean_gap
    out["n_degenerate"] = run.n_degenerate
    out["status"] = run.status
    out["timings"] = {k: round(v, 6) for k, v in run.timings.items()}
    out["cache"] = str(cache)
    return clean_json(out)


def _solve_spaces_arg(text: str) -> list[str]:
    """``--space A[,B,...]``: the space names, in order (one at least, none twice).

    A name without a comma is returned as given (one space: today's checks and messages).
    """
    if "," not in text:
        return [text]
    names = [t.strip() for t in text.split(",")]
    if any(not t for t in names):
        raise UserError(f"`--space`: empty name in `{text}`; give one space or a comma-separated list, "
                        "e.g. single,unrestricted")
    seen = set()
    for t in names:
        if t in seen:
            raise UserError(f"`--space`: `{t}` is given twice in `{text}`")
        seen.add(t)
    return names


def space_file_name(name: str) -> str:
    """A space's name as a file-name part: ``fixed:UColor`` -> ``fixed-UColor``."""
    return name.replace(":", "-").replace("/", "-")


def _solve_outs(out, names, *inputs) -> list:
    """The targets file of each space of ``solve`` (None: none written), checked before any work.

    * one space: ``--out FILE`` as always (``{space}`` in it, if any, is
      replaced by the space's file name);
    * several spaces: ``--out`` is an existing folder (``DIR/targets-{space}.h5``)
      or a template containing ``{space}``; the files must differ.
    """
    from qmsr_oracle._util.atomic import check_out_dir

    if out is None:
        return [None] * len(names)
    text = str(out)
    if "{space}" in text:
        paths = [text.replace("{space}", space_file_name(n)) for n in names]
    elif len(names) == 1:
        paths = [text]
    elif pathlib.Path(text).is_dir():
        folder = check_out_dir(text)
        paths = [str(folder / f"targets-{space_file_name(n)}.h5") for n in names]
    else:
        raise UserError(f"`--out` {text}: several spaces ({', '.join(names)}) need an existing folder "
                        "(files targets-SPACE.h5 in it) or a file name containing {space}")
    if len({str(pathlib.Path(p_).resolve()) for p_ in paths}) != len(paths):
        raise UserError(f"`--out` {text}: the spaces {', '.join(names)} would write the same file")
    return [_check_out(p_, *inputs) for p_ in paths]


def cmd_solve(args) -> int:
    from qmsr_oracle.execution import current
    from qmsr_oracle.oracle._chunked import solve_streamed
    from qmsr_oracle.stats import resolve_source
    from qmsr_oracle.oracle import SEPARATION_TOL
    from qmsr_oracle.spaces import parse_space

    t_start = time.perf_counter()
    names = _solve_spaces_arg(args.space)
    for name in names:
        _check_space_args(argparse.Namespace(space=name, experts=args.experts))
    _check_device(args.device)
    _solve_outs(args.out, names, args.cache)
    src = _resolve_input(args)
    outs = _solve_outs(args.out, names, src)
    journal = _journal(args, outs[0])  # beside the (first) targets file
    t0 = time.perf_counter()
    source = resolve_source(src, args.split, progress=_progress(args))  # the split's rows and index only
    t_read = time.perf_counter() - t0
    if source.rows.size == 0:
        raise UserError(f"`--split`: split '{args.split}' has no samples in {src}")
    spaces = [parse_space(name, source.experts, experts=args.experts) for name in names]
    options = {}
    if args.solver == "surrogate":
        options.update(device=args.device)
    manifest = dict(source.manifest(), command="solve", split=args.split, experts=args.experts, options=options,
                    outputs=[str(o) for o in outs])
    # streamed: each chunk's pairs go into the targets files as the chunk finishes (peak memory: one chunk)
    runs = solve_streamed(source.task_source, source.rows, spaces, solver=args.solver, split=args.split,
                          iou=source.iou, iou_offsets=source.iou_offsets, cache_rows=source.cache_rows, outs=outs,
                          cache_path=source.cache_path, rng=args.seed, execution=current().replace(journal=journal),
                          manifest=manifest,
                          progress=_progress(args), **options)
    # the chunks' shared stages (each chunk read and reduced once for every space): in the first run's
    # timings, moved to the shared ones
    shared = {"load": t_read}
    for key in ("read", "reduce", "chunks_wall"):
        if key in runs[0].timings:
            shared[key] = runs[0].timings.pop(key)
    seconds = []
    for run in runs:
        if len(runs) == 1:
            run.timings.update(shared)
        seconds.append(sum(run.timings.values()))
    if journal is not None:
        journal.remove()
    total = time.perf_counter() - t_start
    if args.json:
        if len(runs) == 1:
            print(json.dumps(run_json(runs[0], seconds=total, cache=src)))
        else:
            print(json.dumps(clean_json({
                "runs": [run_json(run, seconds=sec, cache=src) for run, sec in zip(runs, seconds)],
                "seconds": total,
                "timings": {k: round(v, 6) for k, v in shared.items()},
                "cache": str(src),
            })))
        return 0
    for run, out in zip(runs, outs):
        m = run.summary.metrics
        print(f"space {run.space.label}  solver {run.solver}  split {run.split}  "
              f"samples {run.summary.n_samples} (scored {run.summary.n_scored})")
        print(f"{'N@5':>8} {'N@10':>8} {'Top1':>8} {'R@1':>8} {'R@3':>8}")
        print(" ".join(f"{_fmt(m[key]):>8}" for key in ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")))
        if run.bound is not None:
            n_cert = run.n_certified
            print(f"certified optimum NDCG@10 {_fmt(run.mean_bound)} (mean over {n_cert} certified samples); "
                  f"samples with separations < {SEPARATION_TOL:g}: {run.n_tight}"
                  + (f"; uncertified (search limit): {run.n_uncertified}" if run.n_uncertified else ""))
            print(f"certified {run.n_certified}, bounded {run.n_bounded} (mean gap {_fmt(run.mean_gap)})")
        if run.n_degenerate:
            print(f"warning: {run.n_degenerate} degenerate samples kept Raw (origin in the hull)")
        if out is not None:
            print(f"targets written to {out}")
    print(f"solved in {total:.2f} s")
    return 0


def cmd_reduce(args) -> int:
    from qmsr_oracle.execution import current
    from qmsr_oracle.stats import reduce_to_file

    out = _check_out(args.out, args.cache)
    journal = _journal(args, out)
    t0 = time.perf_counter()
    # streamed: each chunk's rows go into the output as the chunk finishes (peak memory: one chunk)
    done = reduce_to_file(args.cache, out, split=args.split, progress=_progress(args),
                          execution=current().replace(journal=journal))
    journal.remove()
    what = "" if args.split == "all" else f" (split '{args.split}' only)"
    print(f"statistics of {done['n_samples']} samples{what} written to {out} ({time.perf_counter() - t0:.2f} s)",
          file=sys.stderr)
    return 0


def _journal(args, out):
    """The journal of this run beside ``out`` (``--resume``; None without an output), checked before any work."""
    from qmsr_oracle.execution.journal import Journal

    resume = getattr(args, "resume", False)
    if out is None:
        if resume:
            raise UserError("`--resume` needs `--out`: the journal of a run is kept beside its output")
        return None
    return Journal(out, resume=resume, command="qmsr-oracle")


def _execution(args):
    """The command's :class:`~qmsr_oracle.execution.Execution` from its chunk options (absent ones: the defaults)."""
    from qmsr_oracle.execution import Execution

    if getattr(args, "scheduler", None) is not None and getattr(args, "backend", None) != "dask":
        raise UserError(f"`--scheduler` {args.scheduler} needs `--backend dask`")
    given = {"jobs": getattr(args, "jobs", None), "chunk_size": getattr(args, "chunk_size", None),
             "backend": getattr(args, "backend", None), "scheduler": getattr(args, "scheduler", None)}
    return Execution(**{k: v for k, v in given.items() if v is not None})


def add_chunk_options(q, *, resume: bool = True) -> None:
    """``--jobs``, ``--chunk-size`` and (``resume``) ``--resume`` of a command that runs over chunks."""
    from qmsr_oracle.execution import DEFAULT_CHUNK_SIZE, backend_names

    q.add_argument("--jobs", type=_JOBS, default=1,
                   help="worker processes over the chunks (results do not depend on it, bit for bit)")
    q.add_argument("--chunk-size", type=_CHUNK, default=DEFAULT_CHUNK_SIZE, metavar="N",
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


def cmd_synth(args) -> int:
    from qmsr_oracle import synth

    out = _check_out(args.out)
    t0 = time.perf_counter()
    synth.generate(args.preset, seed=args.seed, split_mode=args.split_mode, out=out, progress=_progress(args))
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


def cmd_report(args) -> int:
    from qmsr_oracle import reports
    from qmsr_oracle._util.atomic import check_out_dir

    out_dir = check_out_dir(args.out if args.out else "reports")
    kw = dict(progress=_progress(args), split=args.split)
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
        from qmsr_oracle._cli_analyze import cmd_report_all
        return cmd_report_all(args, _resolve_input(args), out_dir)
    if args.which == "baselines":
        if args.solvers is not None:
            raise UserError("`--solvers` applies to `report coverage` only")
        src = _resolve_input(args)
        paths = reports.baselines_report(src, out_dir, **kw)
    else:
        solvers = reports.solvers_iv("exact" if args.solvers is None else args.solvers)
        src = _resolve_input(args)
        paths = reports.coverage_report(src, out_dir, solvers=solvers, **kw)
    md = paths["markdown"]
    print(pathlib.Path(md).read_text(), end="")
    print("written: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def _cmd_report_router(args, out_dir) -> int:
    """``report router`` (issue 11 §5): Tables 1-3, expert use and rho (``analyses/router_report.py``)."""
    from qmsr_oracle._cli_analyze import _command
    from qmsr_oracle.analyses.router_report import router_report

    if args.router is None:
        raise UserError("`report router` needs `--router ROUTER` (a router folder written by `train`)")
    if args.solvers is not None:
        raise UserError("`--solvers` applies to `report coverage` only")
    paths = router_report(_resolve_input(args), out_dir, router=args.router, shared=args.shared,
                          analysis=args.analysis, split=args.split,
                          n_boot=1000 if args.bootstrap is None else args.bootstrap,
                          seed=0 if args.seed is None else args.seed, progress=_progress(args), command=_command())
    print(pathlib.Path(paths["markdown"]).read_text(), end="")
    print("written: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def _recorded_cache(targets) -> str:
    """The cache path a targets file records (attribute ``cache``; ``""`` if none)."""
    import h5py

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


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors that name the subcommand (exit 2)."""

    def error(self, message):
        message = " ".join(str(message).split())
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's help ends with its default (or says it is required)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if not action.option_strings or "default" in text or action.default is argparse.SUPPRESS:
            return text
        if action.required:
            return text + " (required)"
        if isinstance(action, argparse._StoreTrueAction):
            return text + " (default: off)"
        if action.default is None:
            return text
        return text + " (default: %(default)s)"


def _int_at_least(low: int, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer >= {low}; found `{text}`") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{what} must be an integer >= {low}; found {value}")
        return value
    return parse


def _tolerance(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; found `{text}`") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; found `{text}`")
    return value


_JOBS = _int_at_least(1, "the number of workers")
_CHUNK = _int_at_least(1, "the chunk size")
_SEED = _int_at_least(0, "the seed")  # one rule for `solve` and `synth` (numpy seeds are >= 0)


def build_parser() -> argparse.ArgumentParser:
    from qmsr_oracle import synth
    from qmsr_oracle.oracle import SOLVERS
    from qmsr_oracle.spaces import space_names

    p = _Parser(prog="qmsr-oracle", description="Privileged ranking oracle for QMSR expert routing.",
                formatter_class=_HelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def parser(name, text, description=None):
        return sub.add_parser(name, help=text, description=description or text, formatter_class=_HelpFormatter)

    cache_help = ("v1 feature cache or statistics file (from `reduce`) "
                  "(default: the built-in `small` synthetic data in $QMSR_ORACLE_HOME, generated on first use)")
    quiet_help = "no progress bars (bars are drawn only when stderr is a terminal)"

    q = parser("solve", "solve the oracle of an action space (or score a fixed one)")
    q.add_argument("--cache", help=cache_help)
    q.add_argument("--space", required=True, help="action space: one of " + ", ".join(space_names())
                   + "; or several, comma-separated (e.g. single,unrestricted: one statistics load, "
                   "one targets file per space)")
    q.add_argument("--solver", default="exact", choices=sorted(SOLVERS),
                   help="exact (certified optimum) or surrogate (the paper's LambdaNDCG method)")
    q.add_argument("--experts", help="comma-separated subset of experts that single, unrestricted or uniform "
                   "may use; not allowed with raw or fixed:NAME (default: all experts)")
    q.add_argument("--split", default="test", choices=SPLITS, help="samples to solve (`all`: every sample)")
    q.add_argument("--out", help="targets file to write (HDF5), replaced atomically (default: none written); "
                   "with several spaces an existing folder (DIR/targets-SPACE.h5) or a name containing "
                   "{space} (replaced by the space, fixed:NAME as fixed-NAME)")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the table "
                   "(several spaces: {\"runs\": [one object per space], \"seconds\", \"timings\", \"cache\"})")
    add_chunk_options(q)
    q.add_argument("--seed", type=_SEED, default=0, help="seed (integer >= 0) of the surrogate's restarts")
    q.add_argument("--device", default="cpu", help="torch device of the surrogate (cpu, cuda, cuda:1)")
    q.add_argument("--quiet", action="store_true", help=quiet_help)
    q.set_defaults(func=cmd_solve)

    q = parser("reduce", "reduce a cache to its sufficient statistics",
               "Reduce a v1 feature cache to its sufficient statistics (Gram matrices and text dots): "
               "`solve` and `report` accept the result as --cache; `verify` needs the feature cache.")
    q.add_argument("--cache", required=True, help="v1 feature cache to reduce")
    q.add_argument("--out", required=True, help="statistics file to write (HDF5), replaced atomically")
    q.add_argument("--split", default="all", choices=SPLITS,
                   help="samples to reduce: one split (only its images are read; the file then answers that "
                   "split only) or all")
    add_chunk_options(q)
    q.add_argument("--quiet", action="store_true", help=quiet_help)
    q.set_defaults(func=cmd_reduce)

    q = parser("synth", "generate a calibrated synthetic cache",
               "Generate a calibrated synthetic v1 cache.\n\npresets:\n" + "\n".join(
                   f"  {name:<12} {synth.PRESETS[name].description}" for name in sorted(synth.PRESETS)))
    q.add_argument("--preset", required=True, choices=sorted(synth.PRESETS), metavar="PRESET",
                   help=f"size preset, one of {', '.join(sorted(synth.PRESETS))} (see above)")
    q.add_argument("--seed", type=_SEED, default=0, help="seed (integer >= 0) of the generator")
    q.add_argument("--split-mode", default="random", choices=list(synth.SPLIT_MODES),
                   help="how samples are assigned to train/val/test")
    q.add_argument("--out", required=True, help="cache file to write (HDF5), replaced atomically")
    q.add_argument("--quiet", action="store_true", help=quiet_help)
    q.set_defaults(func=cmd_synth)

    q = parser("report", "write a report (Markdown, JSON, PNG)")
    q.add_argument("which", choices=["baselines", "coverage", "all", "router"],
                   help="baselines: Table 1 rows (Raw, fixed experts, Uniform); coverage: Table 4 gain coverage; "
                   "all: one self-contained HTML page with every table and the analyses; router: a trained "
                   "router's Tables 1-3, expert use and rho distribution (router.md, router.json, router.png)")
    q.add_argument("--cache", help=cache_help)
    q.add_argument("--out", help="output folder, created when the report is written (default: reports/)")
    q.add_argument("--split", default="test", choices=SPLITS, help="samples to report on")
    add_chunk_options(q, resume=False)
    q.add_argument("--solvers", help="coverage only: comma-separated solvers, from "
                   + ", ".join(sorted(SOLVERS)) + " (default: exact)")
    q.add_argument("--router", help="router only: the router folder of Table 1 (required by `report router`; default: none)")
    q.add_argument("--shared", help="router only: image-query shared router (`train --variant shared`) for "
                   "Table 1's shared row (default: the row is reported missing)")
    q.add_argument("--analysis", help="router only: analysis router (`train --variant analysis`) for Table 3 "
                   "(default: Table 3 is reported missing)")
    q.add_argument("--bootstrap", type=_int_at_least(1, "the number of bootstrap replicates"),
                   help="router only: Table 3's image-grouped bootstrap replicates (default: 1000)")
    q.add_argument("--seed", type=_SEED, help="router only: seed of Table 3's bootstrap (default: 0)")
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
    q.add_argument("--quiet", action="store_true", help=quiet_help)
    q.set_defaults(func=cmd_report)

    q = parser("verify", "re-score a targets file from the cache and check it",
               "Re-score every pair of a targets file from the cache's full D-dimensional features and check "
               "feasibility, consistency and the stated NDCG@10. Needs the feature cache (a statistics file "
               "does not hold the features). Exit status 0: OK, 1: problems found, 2: bad input.")
    q.add_argument("--cache", required=True, help="the v1 feature cache the targets were computed from")
    q.add_argument("--targets", required=True, help="targets file written by `solve --out`")
    q.add_argument("--tol", type=_tolerance, default=1e-9,
                   help="absolute tolerance (finite, >= 0) for weights, scores and NDCG@10")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the verdict")
    q.add_argument("--quiet", action="store_true", help="print nothing; the exit status tells the verdict")
    q.set_defaults(func=cmd_verify)

    from qmsr_oracle._cli_analyze import add_analyze_parser
    add_analyze_parser(sub, parser)
    from qmsr_oracle._cli_router import add_parsers
    add_parsers(parser)
    return p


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
    from qmsr_oracle._util.atomic import OutputError

    try:
        args = build_parser().parse_args(argv)
    except BrokenPipeError:  # `--help | head -1`
        return _stdout_gone()
    except SystemExit:  # --help (exit 0) or an argument error (exit 2): flush the help text now
        try:
            sys.stdout.flush()
        except BrokenPipeError:
            return _stdout_gone()
        raise
    from qmsr_oracle.cache import CacheError  # h5py: not needed for `--help` or an argument error

    from qmsr_oracle.execution import get_backend, using

    try:
        # one execution for the whole command; a backend's session (Dask: one LocalCluster) spans it too
        with using(_execution(args)) as ex, get_backend(ex.backend).session(jobs=ex.jobs, scheduler=ex.scheduler):
            code = args.func(args)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        return _stdout_gone()
    except (CacheError, UserError, OutputError, ValueError, TypeError, FileNotFoundError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"qmsr-oracle: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        from qmsr_oracle._util.progress import interactive

        # a bar may have left the cursor mid-line on a terminal
        print(("\n" if interactive() else "") + "qmsr-oracle: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
