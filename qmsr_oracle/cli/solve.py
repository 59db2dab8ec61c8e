"""``qmsr-oracle solve``: the oracle of one or several action spaces (or the score of a fixed one)."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

from qmsr_oracle._util.atomic import check_out_dir
from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.cli._common import (CACHE_HELP, QUIET_HELP, SEED, SPLITS, UserError, add_chunk_options,
                                     add_surrogate_options, check_device, check_out, fmt, journal, progress,
                                     resolve_input, surrogate_options)
from qmsr_oracle.execution import current
from qmsr_oracle.oracle import SEPARATION_TOL, SOLVERS
from qmsr_oracle.spaces import SPACE_KIND, SPACES, parse_space, space_names

__all__ = ["add_parsers", "cmd_solve", "run_json", "space_file_name"]


def _check_space_args(args) -> None:
    """Space name syntax and ``--experts`` combinations, before any data is read."""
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


def run_json(run, *, seconds, cache) -> dict:
    """The ``--json`` object of ``solve`` (contract keys first, extras after)."""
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
    if run.solver == "surrogate":
        out["surrogate_options"] = surrogate_record(run.options)
    out["status"] = run.status
    out["timings"] = {k: round(v, 6) for k, v in run.timings.items()}
    out["cache"] = str(cache)
    return clean_json(out)


def surrogate_record(options: dict) -> dict:
    """The surrogate's options a run used, as its ``--json`` prints them: the preset and every field."""
    from qmsr_oracle.targets import surrogate_attrs  # start-up cost: h5py, not for --help

    return surrogate_attrs(options, json=True)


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
    * several spaces: ``--out`` is a folder, existing or ``DIR/`` (created; its parent must exist),
      holding ``DIR/targets-{space}.h5``
      or a template containing ``{space}``; the files must differ.
    """
    if out is None:
        return [None] * len(names)
    text = str(out)
    if "{space}" in text:
        paths = [text.replace("{space}", space_file_name(n)) for n in names]
    elif len(names) == 1:
        paths = [text]
    elif pathlib.Path(text).is_dir() or text.endswith(os.sep):
        folder = check_out_dir(text)
        folder.mkdir(exist_ok=True)  # `--out DIR/`: created like a report folder (its parent exists)
        paths = [str(folder / f"targets-{space_file_name(n)}.h5") for n in names]
    else:
        raise UserError(f"`--out` {text}: several spaces ({', '.join(names)}) need an existing folder or "
                        "DIR/ (created; files targets-SPACE.h5 in it) or a file name containing {space}")
    if len({str(pathlib.Path(p_).resolve()) for p_ in paths}) != len(paths):
        raise UserError(f"`--out` {text}: the spaces {', '.join(names)} would write the same file")
    return [check_out(p_, *inputs) for p_ in paths]


def cmd_solve(args) -> int:
    from qmsr_oracle.stats import resolve_source
    from qmsr_oracle.oracle import solve_streamed

    t_start = time.perf_counter()
    names = _solve_spaces_arg(args.space)
    for name in names:
        _check_space_args(argparse.Namespace(space=name, experts=args.experts))
    check_device(args.device)
    sur = surrogate_options(args, runs=args.solver == "surrogate"
                            and any(SPACE_KIND[n.partition(":")[0]] != "fixed" for n in names),
                            why="--solver surrogate with a searched space")
    _solve_outs(args.out, names, args.cache)
    src = resolve_input(args)
    outs = _solve_outs(args.out, names, src)
    run_journal = journal(args, outs[0])  # beside the (first) targets file
    t0 = time.perf_counter()
    source = resolve_source(src, args.split, progress=progress(args))  # the split's rows and index only
    t_read = time.perf_counter() - t0
    if source.rows.size == 0:
        raise UserError(f"`--split`: split '{args.split}' has no samples in {src}")
    spaces = [parse_space(name, source.experts, experts=args.experts) for name in names]
    options = {}
    if args.solver == "surrogate":
        options.update(device=args.device, **sur)
    manifest = dict(source.manifest(), command="solve", split=args.split, experts=args.experts, options=options,
                    outputs=[str(o) for o in outs])
    # streamed: each chunk's pairs go into the targets files as the chunk finishes (peak memory: one chunk)
    runs = solve_streamed(source.task_source, source.rows, spaces, solver=args.solver, split=args.split,
                          iou=source.iou, iou_offsets=source.iou_offsets, cache_rows=source.cache_rows, outs=outs,
                          cache_path=source.cache_path, rng=args.seed,
                          execution=current().replace(journal=run_journal), manifest=manifest,
                          progress=progress(args), **options)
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
    if run_journal is not None:
        run_journal.remove()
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
        print(" ".join(f"{fmt(m[key]):>8}" for key in ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")))
        if run.bound is not None:
            n_cert = run.n_certified
            print(f"certified optimum NDCG@10 {fmt(run.mean_bound)} (mean over {n_cert} certified samples); "
                  f"samples with separations < {SEPARATION_TOL:g}: {run.n_tight}"
                  + (f"; uncertified (search limit): {run.n_uncertified}" if run.n_uncertified else ""))
            print(f"certified {run.n_certified}, bounded {run.n_bounded} (mean gap {fmt(run.mean_gap)})")
        if run.n_degenerate:
            print(f"warning: {run.n_degenerate} degenerate samples not proven optimal (bounded: the best weights "
                  f"found, the origin near their action set)")
        if out is not None:
            print(f"targets written to {out}")
    print(f"solved in {total:.2f} s")
    return 0


def add_parsers(parser) -> None:
    """Add ``solve`` with the command line's ``parser(name, help, description)`` factory."""
    q = parser("solve", "solve the oracle of an action space (or score a fixed one)")
    q.add_argument("--cache", help=CACHE_HELP)
    q.add_argument("--space", required=True, help="action space: one of " + ", ".join(space_names())
                   + "; or several, comma-separated (e.g. single,unrestricted: one statistics load, "
                   "one targets file per space)")
    q.add_argument("--solver", default="exact", choices=sorted(SOLVERS),
                   help="exact (certified optimum) or surrogate (the LambdaNDCG@10 surrogate, a lower bound; "
                        "`--surrogate paper`: the paper's options)")
    q.add_argument("--experts", help="comma-separated subset of experts that single, unrestricted or uniform "
                   "may use; not allowed with raw or fixed:NAME (default: all experts)")
    q.add_argument("--split", default="test", choices=SPLITS, help="samples to solve (`all`: every sample)")
    q.add_argument("--out", help="targets file to write (HDF5), replaced atomically (default: none written); "
                   "with several spaces an existing folder (DIR/targets-SPACE.h5; DIR/ creates it) or a name "
                   "containing {space} (replaced by the space, fixed:NAME as fixed-NAME)")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the table "
                   "(several spaces: {\"runs\": [one object per space], \"seconds\", \"timings\", \"cache\"})")
    add_chunk_options(q)
    q.add_argument("--seed", type=SEED, default=0, help="seed (integer >= 0) of the surrogate's restarts")
    q.add_argument("--device", default="cpu", help="torch device of the surrogate (cpu, cuda, cuda:1)")
    q.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    add_surrogate_options(q)
    q.set_defaults(func=cmd_solve)
