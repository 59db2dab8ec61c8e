"""``qmsr-oracle analyze removal|shapley|complementarity|transfer`` and ``report all``: the analyses.

Each prints a table (or one JSON object with ``--json``) and, with
``--out DIR``, writes ``DIR/<analysis>.json`` and ``DIR/<analysis>.md``
(the Markdown states the command that made it). User errors are
``ValueError`` with one line (``qmsr_oracle.cli.main`` turns them into exit 2).
"""

from __future__ import annotations

import json
import math
import pathlib
import shlex
import sys
import time

from qmsr_oracle._util.jsonutil import clean_json

__all__ = ["add_analyze_parser"]

SPLITS = ["test", "train", "val", "all"]


def _f(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"


def _out_dir(args) -> pathlib.Path | None:
    """``--out``, checked before any work (nothing is created until the results are written)."""
    from qmsr_oracle._util.atomic import check_out_dir

    return None if args.out is None else check_out_dir(args.out)


def _load(args, split=None, *, journal=None, name=None, **options):
    """The input and its statistics for ``split`` (default ``--split``: only its rows are read).

    With a ``journal`` (``analyze NAME --out DIR``), it is opened first (``options``: what the
    analysis records in it), and a cache that has to be reduced (no valid statistics file
    beside it) is reduced as the journal's first step, so ``--resume`` does not reduce again.
    """
    from qmsr_oracle.stats import load_stats
    from qmsr_oracle.cli import _progress, _resolve_input

    src = _resolve_input(args)
    _open_journal(journal, args, name, src, **options)
    with _journalled(journal):
        return src, load_stats(src, split=split or args.split, progress=_progress(args))


def _bars(args) -> bool:
    from qmsr_oracle.cli import _progress

    return _progress(args)


def _command() -> str:
    return "qmsr-oracle " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "qmsr-oracle analyze"


def _journal(args, name: str):
    """The journal of ``analyze NAME`` in ``--out`` (``DIR/NAME.journal/``; None without ``--out``), checked now."""
    from qmsr_oracle.cli import UserError

    out = _out_dir(args)
    if out is None:
        if getattr(args, "resume", False):
            raise UserError("`--resume` needs `--out`: the journal of a run is kept beside its output")
        return None
    from qmsr_oracle.execution.journal import Journal

    return Journal(out / name, resume=getattr(args, "resume", False), command="qmsr-oracle")


def _open_journal(journal, args, name: str, src, **options):
    """Record (or, with ``--resume``, check) what this analysis is: input, its identity and the options."""
    if journal is None:
        return None
    from qmsr_oracle.execution import current
    from qmsr_oracle.stats import cache_identity

    journal.path.parent.mkdir(parents=True, exist_ok=True)
    return journal.open({"command": f"analyze {name}", "input": str(pathlib.Path(src).resolve()),
                         "input_identity": cache_identity(src), "split": args.split,
                         "seed": getattr(args, "seed", None), "chunk_size": current().chunk_size, **options})


def _journalled(journal):
    """The chunk settings of an analysis: its solves are the steps of ``journal``."""
    from qmsr_oracle.execution import using

    return using(journal=journal)


def _emit(args, name: str, data: dict, md: str, journal=None) -> None:
    from qmsr_oracle._util.atomic import atomic_output

    data = clean_json(data)
    out = _out_dir(args)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        with atomic_output(out / f"{name}.json") as tmp:
            tmp.write_text(json.dumps(data, indent=2) + "\n")
        with atomic_output(out / f"{name}.md") as tmp:
            tmp.write_text(md)
        if journal is not None:
            journal.remove()
        print(f"written: {out / (name + '.json')}, {out / (name + '.md')}", file=sys.stderr)
    if args.json:
        print(json.dumps(data))
    else:
        print(md, end="")


# ----------------------------------------------------------------------------
# removal


def removal_markdown(data: dict, *, experts, command: str) -> str:
    """Markdown tables of ``analyze removal``'s JSON object."""
    lines = ["# Expert removal", "", f"`{command}`"]
    for space, d in (("unrestricted", data), ("single", data.get("single"))):
        if d is None:
            continue
        lines += ["", f"## {space}", "", f"all experts: {_f(d['full'])}; Raw alone: {_f(d.get('raw'))}",
                  "", "| expert | without it | backward: removed | after | forward: added | after |",
                  "|---|---|---|---|---|---|"]
        for i, e in enumerate(experts):
            b, f = d["backward"][i], d["forward"][i]
            lines.append(f"| {e} | {_f(d['leave_one_out'][e])} | {b['removed']} | {_f(b['ndcg@10'])} | "
                         f"{f['added']} | {_f(f['ndcg@10'])} |")
        lines.append(f"\n{d.get('subsets_solved')} subsets, {d.get('interval_solves')} interval solves, "
                     f"{d.get('search_solves')} search solves, {d.get('seconds', 0):.1f} s")
    return "\n".join(lines) + "\n"


def cmd_removal(args) -> int:
    from qmsr_oracle.analyses.removal import expert_removal

    journal = _journal(args, "removal")
    src, stats = _load(args, journal=journal, name="removal", solver=args.solver, experts=args.experts,
                       reuse=not args.no_reuse)
    t0 = time.perf_counter()
    with _journalled(journal):
        curves = expert_removal(stats, solver=args.solver, split=args.split, experts=args.experts,
                                reuse=not args.no_reuse, rng=args.seed, progress=_bars(args))
    data = curves["unrestricted"].as_dict()
    data["single"] = curves["single"].as_dict()
    data.update(solver=args.solver, split=args.split, experts=list(curves["unrestricted"].players),
                seconds_total=time.perf_counter() - t0, cache=str(src))
    _emit(args, "removal", data, removal_markdown(data, experts=curves["unrestricted"].players, command=_command()),
          journal)
    return 0


# ----------------------------------------------------------------------------
# shapley


def shapley_markdown(data: dict, *, command: str) -> str:
    ci = data.get("ci")
    lines = ["# Shapley values of the experts", "", f"`{command}`", "",
             f"method: {data['method']} ({data.get('choice', '')})", "",
             f"v(all) = {_f(data['v_all'])}, v(Raw) = {_f(data['v_raw'])}; the values sum to "
             f"{_f(sum(data['values'].values()))} (v(all) - v(Raw) = {_f(data['v_all'] - data['v_raw'])})", "",
             "| expert | Shapley value |" + (" 95% interval |" if ci else ""),
             "|---|---|" + ("---|" if ci else "")]
    for e, v in sorted(data["values"].items(), key=lambda kv: -kv[1]):
        lines.append(f"| {e} | {_f(v)} |" + (f" [{_f(ci[e][0])}, {_f(ci[e][1])}] |" if ci else ""))
    extra = f", {data['n_permutations']} permutations" if data.get("n_permutations") else ""
    lines.append(f"\n{data['subsets_solved']} subsets solved{extra}, {data['seconds']:.1f} s")
    return "\n".join(lines) + "\n"


def cmd_shapley(args) -> int:
    from qmsr_oracle.analyses.shapley import expert_shapley

    from qmsr_oracle.cli import UserError

    if args.resume and args.method != "exact" and args.permutations is None:
        raise UserError("`--resume`: a Shapley run bounded by --budget is not reproducible (how far it gets depends "
                        "on time); give --permutations N or --method exact to journal it")
    journal = _journal(args, "shapley") if (args.method == "exact" or args.permutations is not None) else None
    src, stats = _load(args, journal=journal, name="shapley", solver=args.solver, experts=args.experts,
                       space=args.space, method=args.method, permutations=args.permutations,
                       reuse=not args.no_reuse)
    with _journalled(journal):
        res = expert_shapley(stats, space=args.space, solver=args.solver, split=args.split, experts=args.experts,
                             method=args.method, budget=args.budget, n_permutations=args.permutations, seed=args.seed,
                             reuse=not args.no_reuse, progress=_bars(args),
                             log=lambda line: print(line, file=sys.stderr))
    data = res.as_dict()
    data.update(space=args.space, solver=args.solver, split=args.split, budget=args.budget, cache=str(src))
    _emit(args, "shapley", data, shapley_markdown(data, command=_command()), journal)
    return 0


# ----------------------------------------------------------------------------
# complementarity


def complementarity_markdown(data: dict, *, command: str) -> str:
    lines = ["# Complementary rescue", "", f"`{command}`", "",
             f"targets: {data['space']} ({data['solver']}); events with weight >= {data['min_weight']:g}", "",
             f"{data['events']} events, {data['harmful_alone']} harmful alone, {data['rescued']} rescued "
             f"(rate {_f(data['rate'])})", "",
             "| expert | events | harmful alone | rescued | rate |", "|---|---|---|---|---|"]
    for e, d in data["per_expert"].items():
        rate = d["rescued"] / d["harmful_alone"] if d["harmful_alone"] else float("nan")
        lines.append(f"| {e} | {d['events']} | {d['harmful_alone']} | {d['rescued']} | {_f(rate)} |")
    return "\n".join(lines) + "\n"


def cmd_complementarity(args) -> int:
    from qmsr_oracle.analyses.complementarity import complementarity
    from qmsr_oracle.targets import read_targets, targets_of_run

    _out_dir(args)
    journal = _journal(args, "complementarity") if args.targets is None else None
    if args.targets is not None and args.resume:
        from qmsr_oracle.cli import UserError

        raise UserError("`--resume` applies to complementarity with --solver (it solves first); with --targets "
                        "there is nothing long to resume")
    targets = None if args.targets is None else read_targets(args.targets)
    # a targets file's samples are those of its split (every sample where it names none of them)
    split = args.split if targets is None else targets.attrs.get("split")
    src, stats = _load(args, split=split if split in ("test", "train", "val") else "all", journal=journal,
                       name="complementarity", solver=args.solver)
    if targets is None:
        from qmsr_oracle.oracle import solve_space
        from qmsr_oracle.spaces import parse_space

        with _journalled(journal):
            run = solve_space(stats, parse_space("unrestricted", stats.experts), solver=args.solver,
                              split=args.split, rng=args.seed, progress=_bars(args))
        targets = targets_of_run(run)
    data = complementarity(stats, targets, min_weight=args.min_weight)
    data.update(targets=args.targets, cache=str(src))
    _emit(args, "complementarity", data, complementarity_markdown(data, command=_command()), journal)
    return 0


# ----------------------------------------------------------------------------
# transfer (issue 11 §3, paper Table 3)


def cmd_transfer(args) -> int:
    from qmsr_oracle._util.atomic import atomic_output
    from qmsr_oracle.analyses.router_report import table3_markdown
    from qmsr_oracle.analyses.transfer import transfer_of_router
    from qmsr_oracle.cli import _resolve_input

    out = _out_dir(args)
    src = _resolve_input(args)
    t0 = time.perf_counter()
    res = transfer_of_router(src, args.router, split=args.split, n_boot=args.bootstrap, seed=args.seed,
                             progress=_bars(args))
    data = res.as_json()
    data.update(split=args.split, router=str(args.router), cache=str(src), seconds=time.perf_counter() - t0)
    data = clean_json(data)
    md = "\n".join(["# Routing transfer (Table 3)", "", f"`{_command()}`", ""] + table3_markdown(data)) + "\n"
    if out is not None:   # written atomically, after every computation
        out.mkdir(parents=True, exist_ok=True)
        for name, text in (("transfer.json", json.dumps(data, indent=2) + "\n"), ("transfer.md", md)):
            with atomic_output(out / name) as tmp:
                tmp.write_text(text)
        print(f"written: {out / 'transfer.json'}, {out / 'transfer.md'}", file=sys.stderr)
    print(json.dumps(data) if args.json else md, end="\n" if args.json else "")
    return 0


# ----------------------------------------------------------------------------
# report all


def cmd_report_all(args, src, out_dir) -> int:
    """``report all``: the self-contained HTML page (called by ``cli.cmd_report``)."""
    from qmsr_oracle.stats import load_stats
    from qmsr_oracle.analyses.report import full_report

    if args.solvers is not None:
        raise ValueError("`--solvers` applies to `report coverage` only (`report all` uses exact and surrogate)")
    stats = load_stats(src, split=args.split, progress=_bars(args))  # only the split's rows
    budget, orders = getattr(args, "shapley_budget", None), getattr(args, "shapley_permutations", None)
    if budget is not None and not budget > 0:
        raise ValueError(f"`--shapley-budget` must be a positive number of seconds; found {budget!r}")
    if orders is not None and orders < 2:
        raise ValueError(f"`--shapley-permutations` must be an integer >= 2; found {orders!r}")
    paths = full_report(stats, src, out_dir, split=args.split, progress=_bars(args),
                        shapley_budget=900.0 if budget is None else budget, shapley_permutations=orders,
                        removal_from=getattr(args, "removal", None), coverage_from=getattr(args, "coverage", None),
                        command=_command(), log=lambda line: print(line, file=sys.stderr))
    print(pathlib.Path(paths["markdown"]).read_text())
    print("written: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------


def add_analyze_parser(sub, parser) -> None:
    """Add the ``analyze`` subcommand and its three analyses to ``sub`` (``parser``: ``cli``'s factory)."""
    from qmsr_oracle.oracle import SOLVERS  # the registry: choices never go stale
    from qmsr_oracle.cli import _HelpFormatter, _SEED, _int_at_least, add_chunk_options

    _BOOT = _int_at_least(1, "the number of bootstrap replicates")

    p = parser("analyze", "analyses: removal, shapley, complementarity (action space), transfer (router)",
               "Which experts the oracle needs, and together (paper Sec. IV-E). Each analysis prints a table "
               "(or one JSON object with --json) and writes <analysis>.json and <analysis>.md with --out.")
    which = p.add_subparsers(dest="analysis", required=True, metavar="ANALYSIS")

    def analysis(name, text):
        return which.add_parser(name, help=text, description=text, formatter_class=_HelpFormatter)

    def common(q, *, solver=True):
        q.add_argument("--cache", help="v1 feature cache or statistics file (from `reduce`) "
                       "(default: the built-in `small` synthetic data in $QMSR_ORACLE_HOME)")
        if solver:
            q.add_argument("--solver", default="exact", choices=sorted(SOLVERS),
                           help="oracle of every subset: exact (certified) or surrogate")
        q.add_argument("--split", default="test", choices=SPLITS, help="samples to analyse")
        q.add_argument("--out", help="folder for <analysis>.json and <analysis>.md (default: none written)")
        q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the table")
        add_chunk_options(q)
        q.add_argument("--seed", type=_SEED, default=0, help="seed of the surrogate (and of Shapley's sampling)")
        q.add_argument("--quiet", action="store_true", help="no progress bars")

    q = analysis("removal", "leave-one-out, backward elimination and forward selection of experts")
    common(q)
    q.add_argument("--experts", help="comma-separated experts to analyse; the others are never used (default: all)")
    q.add_argument("--no-reuse", action="store_true", help="solve every subset from scratch (same numbers, slower)")
    q.set_defaults(func=cmd_removal)

    q = analysis("shapley", "Shapley values of the experts (exact, or permutation sampling with confidence intervals)")
    common(q)
    q.add_argument("--experts", help="comma-separated experts of the game; the others are never used (default: all)")
    q.add_argument("--space", default="unrestricted", choices=["unrestricted", "single"], help="the game's space")
    q.add_argument("--method", default="auto", choices=["auto", "exact", "permutation"],
                   help="auto: exact when a timed pilot predicts it fits --budget, else sampling")
    q.add_argument("--budget", type=float, default=900.0,
                   help="seconds allowed to auto's exact computation and to the sampling")
    q.add_argument("--permutations", type=int, help="sampled orders (permutation; reproducible, overrides --budget)")
    q.add_argument("--no-reuse", action="store_true", help="solve every subset from scratch (same numbers, slower)")
    q.set_defaults(func=cmd_shapley)

    q = analysis("complementarity", "expert events harmful alone and rescued in combination")
    common(q, solver=False)
    src = q.add_mutually_exclusive_group(required=True)
    src.add_argument("--targets", help="targets file (`solve --out`) whose weights W are analysed")
    src.add_argument("--solver", choices=sorted(SOLVERS), help="solve the unrestricted targets first")
    q.add_argument("--min-weight", type=float, default=0.05, help="smallest weight W[c, e] that makes an event")
    q.set_defaults(func=cmd_complementarity)

    q = analysis("transfer", "routing transfer (paper Table 3): cross-mask and cross-query, rho, q or both")
    q.description = (
        "Routing transfer (paper Table 3). Targets: candidates with IoU strictly above their sample's median "
        "positive IoU. Each target's routing parameters (rho, q or both) are replaced by those of every other "
        "candidate of the sample (cross-mask) or of the same mask under every other query of the same image "
        "(cross-query); its features and the other candidates' scores stay. Reports the mean rank increase and "
        "the share of events leaving the top 10, with image-grouped bootstrap 95% intervals.")
    q.add_argument("--cache", help="v1 feature cache (or its statistics file; the Raw features are read from the "
                   "cache it was reduced from) (default: the built-in `small` synthetic data in $QMSR_ORACLE_HOME)")
    q.add_argument("--router", required=True, help="analysis router folder (`train --variant analysis`)")
    q.add_argument("--split", default="test", choices=SPLITS, help="samples to analyse (and to draw donor queries from)")
    q.add_argument("--bootstrap", type=_BOOT, default=1000, help="bootstrap replicates (images resampled)")
    q.add_argument("--seed", type=_SEED, default=0, help="seed of the bootstrap's image draws")
    q.add_argument("--out", help="folder for transfer.json and transfer.md (default: none written)")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the table")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    q.set_defaults(func=cmd_transfer)
