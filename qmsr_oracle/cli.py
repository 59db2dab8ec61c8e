"""The ``qmsr-oracle`` command line.

Subcommands: ``synth``, ``reduce``, ``solve``, ``report baselines``,
``report coverage``, ``verify``, ``analyze``. User errors (bad input, invalid caches)
print one line on stderr and exit with status 2; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np

from qmsr_oracle._jsonutil import clean_json

__all__ = ["main", "build_parser"]

EXIT_USAGE = 2


class UserError(ValueError):
    """An error in the command's arguments (printed as one line, exit 2)."""


def _resolve_input(args) -> pathlib.Path:
    from qmsr_oracle._defaults import default_cache

    if getattr(args, "cache", None):
        return pathlib.Path(args.cache)
    return default_cache(progress=not getattr(args, "quiet", False))


def _check_out(out, *inputs) -> pathlib.Path | None:
    if out is None:
        return None
    out = pathlib.Path(out)
    for inp in inputs:
        if inp is not None and pathlib.Path(inp).exists() and out.exists() and out.resolve() == pathlib.Path(inp).resolve():
            raise UserError(f"`--out` {out} is an input of this command; refusing to overwrite it")
    if not out.parent.exists():
        raise UserError(f"`--out`: folder {out.parent} does not exist")
    return out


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
        out["n_certified"] = int(np.isfinite(run.bound).sum())
        out["n_uncertified"] = run.n_uncertified
    out["n_degenerate"] = run.n_degenerate
    out["status"] = run.status
    out["timings"] = {k: round(v, 6) for k, v in run.timings.items()}
    out["cache"] = str(cache)
    return clean_json(out)


def cmd_solve(args) -> int:
    from qmsr_oracle._stats import load_stats
    from qmsr_oracle.oracle import SEPARATION_TOL, solve_space
    from qmsr_oracle.spaces import parse_space
    from qmsr_oracle.targets import targets_of_run, write_targets

    t_start = time.perf_counter()
    src = _resolve_input(args)
    out = _check_out(args.out, src)
    t0 = time.perf_counter()
    stats = load_stats(src, progress=not args.quiet)
    t_read = time.perf_counter() - t0
    space = parse_space(args.space, stats.experts, experts=args.experts)
    options = {}
    if args.solver == "surrogate":
        options.update(device=args.device)
    run = solve_space(stats, space, solver=args.solver, split=args.split, n_jobs=args.jobs,
                      progress=not args.quiet, rng=args.seed, **options)
    run.timings.update(stats.timings)
    run.timings["load"] = t_read
    if out is not None:
        t0 = time.perf_counter()
        write_targets(targets_of_run(run, cache_path=stats.cache_path), out)
        run.timings["write"] = time.perf_counter() - t0
    seconds = time.perf_counter() - t_start
    if args.json:
        print(json.dumps(run_json(run, seconds=seconds, cache=src)))
    else:
        m = run.summary.metrics
        print(f"space {run.space.label}  solver {run.solver}  split {run.split}  "
              f"samples {run.summary.n_samples} (scored {run.summary.n_scored})")
        print(f"{'N@5':>8} {'N@10':>8} {'Top1':>8} {'R@1':>8} {'R@3':>8}")
        print(" ".join(f"{_fmt(m[key]):>8}" for key in ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")))
        if run.bound is not None:
            n_cert = int(np.isfinite(run.bound).sum())
            print(f"certified optimum NDCG@10 {_fmt(run.mean_bound)} (mean over {n_cert} certified samples); "
                  f"samples with separations < {SEPARATION_TOL:g}: {run.n_tight}"
                  + (f"; uncertified (search limit): {run.n_uncertified}" if run.n_uncertified else ""))
        if run.n_degenerate:
            print(f"warning: {run.n_degenerate} degenerate samples kept Raw (origin in the hull)")
        if out is not None:
            print(f"targets written to {out}")
        print(f"{seconds:.2f} s")
    return 0


def cmd_reduce(args) -> int:
    from qmsr_oracle._stats import reduce_cache, write_stats

    out = _check_out(args.out, args.cache)
    if out is None:
        raise UserError("`--out` is required")
    t0 = time.perf_counter()
    stats = reduce_cache(args.cache, progress=not args.quiet)
    write_stats(stats, out)
    print(f"statistics of {stats.n_samples} samples written to {out} ({time.perf_counter() - t0:.2f} s)", file=sys.stderr)
    return 0


def cmd_synth(args) -> int:
    from qmsr_oracle import synth

    if args.preset not in synth.PRESETS:
        raise UserError(f"`--preset`: unknown preset `{args.preset}`; choose one of {', '.join(sorted(synth.PRESETS))}")
    out = _check_out(args.out)
    t0 = time.perf_counter()
    synth.generate(args.preset, seed=args.seed, split_mode=args.split_mode, out=out, progress=not args.quiet)
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


def cmd_report(args) -> int:
    from qmsr_oracle import reports

    src = _resolve_input(args)
    out_dir = pathlib.Path(args.out) if args.out else pathlib.Path("reports")
    out_dir.mkdir(parents=True, exist_ok=True)
    kw = dict(n_jobs=args.jobs, progress=not args.quiet, split=args.split)
    if args.which == "all":
        from qmsr_oracle._cli_analyze import cmd_report_all
        return cmd_report_all(args, src, out_dir)
    if args.which == "baselines":
        paths = reports.baselines_report(src, out_dir, **kw)
    else:
        paths = reports.coverage_report(src, out_dir, solvers=args.solvers, **kw)
    md = paths["markdown"]
    print(pathlib.Path(md).read_text())
    print("written: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def cmd_verify(args) -> int:
    from qmsr_oracle.verify import verify_targets

    report = verify_targets(args.cache, args.targets, tol=args.tol)
    print(report.verdict)
    if args.json:
        print(json.dumps(clean_json(report.as_dict())))
    return 0 if report.ok else 1


def build_parser() -> argparse.ArgumentParser:
    from qmsr_oracle.spaces import space_names

    p = argparse.ArgumentParser(prog="qmsr-oracle", description="Privileged ranking oracle for QMSR expert routing.")
    sub = p.add_subparsers(dest="command", required=True)

    def common(q, *, cache=True):
        if cache:
            q.add_argument("--cache", help="v1 feature cache or statistics file (default: the built-in `small` synthetic data)")
        q.add_argument("--quiet", action="store_true", help="no progress bars")

    q = sub.add_parser("solve", help="solve the oracle of an action space (or score a fixed one)")
    common(q)
    q.add_argument("--space", required=True, help="one of: " + ", ".join(space_names()))
    q.add_argument("--solver", default="exact", choices=["exact", "surrogate"])
    q.add_argument("--experts", help="comma-separated subset of experts the space may use")
    q.add_argument("--split", default="test", choices=["test", "train", "val", "all"])
    q.add_argument("--out", help="targets file to write (HDF5), replaced atomically")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    q.add_argument("--jobs", type=int, default=1, help="parallel workers (results do not depend on it)")
    q.add_argument("--seed", type=int, default=0, help="seed of the surrogate's restarts")
    q.add_argument("--device", default="cpu", help="torch device of the surrogate (cpu, cuda)")
    q.set_defaults(func=cmd_solve)

    q = sub.add_parser("reduce", help="reduce a cache to its sufficient statistics")
    q.add_argument("--cache", required=True)
    q.add_argument("--out", required=True)
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=cmd_reduce)

    q = sub.add_parser("synth", help="generate a calibrated synthetic cache")
    q.add_argument("--preset", required=True)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--split-mode", default="random", choices=["random", "category-disjoint"])
    q.add_argument("--out", required=True)
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=cmd_synth)

    q = sub.add_parser("report", help="write a report (Markdown, JSON, PNG)")
    q.add_argument("which", choices=["baselines", "coverage", "all"])
    common(q)
    q.add_argument("--out", help="output folder (default: reports/)")
    q.add_argument("--split", default="test", choices=["test", "train", "val", "all"])
    q.add_argument("--jobs", type=int, default=1)
    q.add_argument("--solvers", default="exact", help="coverage: comma-separated solvers (exact,surrogate)")
    q.set_defaults(func=cmd_report)

    q = sub.add_parser("verify", help="re-score a targets file from the cache and check it")
    q.add_argument("--cache", required=True)
    q.add_argument("--targets", required=True)
    q.add_argument("--tol", type=float, default=1e-9)
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_verify)

    from qmsr_oracle._cli_analyze import add_analyze_parser
    add_analyze_parser(sub)
    return p


def main(argv=None) -> int:
    from qmsr_oracle.cache import CacheError

    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "jobs", 1) is not None and getattr(args, "jobs", 1) < 1:
        parser.error("`--jobs` must be >= 1")
    try:
        return args.func(args)
    except (CacheError, UserError, ValueError, TypeError, FileNotFoundError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"qmsr-oracle: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("qmsr-oracle: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
