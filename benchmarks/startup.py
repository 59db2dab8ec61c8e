"""Start-up time of the command line, against a plain ``import torch`` timed in the same run.

Each source tree (this working tree, and with ``--before REV`` that git
revision, exported with ``git archive``) is timed as a user runs it, one
fresh interpreter per run (``python -m qmsr_oracle.cli``):

* ``--help``: wall time of ``--runs`` runs after one warm-up (median, min);
  the heavy modules it leaves in ``sys.modules``; the cumulative import time
  of the whole command and of its heaviest packages (``-X importtime``);
* ``solve --space single`` of a ``tiny`` synthetic cache (generated once, in
  a temporary folder): the whole process, where start-up is most of the
  work. The answer is checked: every tree prints the same ``--json``
  metrics, bit for bit.

Baselines in the same run: ``python -c "import torch"`` and ``python -c
pass`` (the interpreter alone).

    python -m benchmarks.startup [--runs 5] [--before REV]
    python -m benchmarks.startup first-run      # the first solve on an install with nothing compiled

Prints the Markdown table and writes ``benchmarks/results/startup.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
HEAVY = ("torch", "scipy", "scipy.special", "h5py", "numpy", "tqdm", "matplotlib")
CHECK = ("import contextlib, io, sys, qmsr_oracle.cli as c\n"
         "with contextlib.redirect_stdout(io.StringIO()):\n"
         "    try:\n        c.main({argv!r})\n    except SystemExit:\n        pass\n"
         "print(repr((c.__file__, sorted(m for m in {heavy!r} if m in sys.modules))))")


def _env(tree: pathlib.Path, home: pathlib.Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), QMSR_ORACLE_HOME=str(home))
    env.pop("PYTHONSTARTUP", None)
    return env


def _wall(cmd, *, env, cwd, runs: int) -> list[float]:
    """Wall seconds of ``runs`` runs of ``cmd`` (after one warm-up), each in a fresh process."""
    subprocess.run(cmd, env=env, cwd=cwd, check=True, capture_output=True)
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, cwd=cwd, check=True, capture_output=True)
        out.append(time.perf_counter() - t0)
    return out


def _import_times(tree, env, runs: int) -> tuple[float, dict]:
    """Median over ``runs`` of the import seconds of ``--help`` (all, and per heavy package)."""
    samples = [_import_time(tree, env) for _ in range(runs)]
    total = statistics.median(t for t, _ in samples)
    per = {m: statistics.median(p[m] for _, p in samples) for m in samples[0][1]}
    return total, per


def _import_time(tree, env) -> tuple[float, dict]:
    """Import seconds of one ``--help`` (top-level modules' cumulative) and per heavy package."""
    err = subprocess.run([sys.executable, "-X", "importtime", "-m", "qmsr_oracle.cli", "--help"],
                         env=env, cwd=tree, check=True, capture_output=True, text=True).stderr
    total, per = 0.0, {}
    for line in err.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _, _, cum, name = (part for part in line.replace("import time:", "|", 1).split("|"))
        depth = (len(name) - len(name.lstrip(" ")) - 1) // 2
        mod = name.strip()
        if depth == 0:
            total += int(cum) / 1e6
        if mod in HEAVY and mod not in per:
            per[mod] = int(cum) / 1e6
    return total, per


def _loaded(tree, env, argv) -> tuple[str, list[str]]:
    """Where ``qmsr_oracle.cli`` came from, and the heavy modules loaded after ``main(argv)``."""
    out = subprocess.run([sys.executable, "-c", CHECK.format(argv=list(argv), heavy=HEAVY)], env=env, cwd=tree,
                         check=True, capture_output=True, text=True).stdout
    return eval(out.strip().splitlines()[-1])  # noqa: S307 - our own repr


def _export(rev: str, dest: pathlib.Path) -> pathlib.Path:
    dest.mkdir(parents=True)
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def _stats(xs) -> str:
    return f"{statistics.median(xs):.3f} (min {min(xs):.3f})"


def _timed(cmd, env) -> tuple[float, str, str]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, cwd=ROOT, check=True, capture_output=True, text=True)
    return time.perf_counter() - t0, out.stdout, out.stderr


def first_run(argv) -> int:
    """The first solve of the default data on an install whose kernels are not compiled (``first-run``).

    Each flow runs in fresh processes against an empty numba cache (``NUMBA_CACHE_DIR`` in a temporary
    folder), the default data already present (``$QMSR_ORACLE_HOME``, generated first if missing):

    * ``compile first``: every kernel compiled in the foreground before it is used (what a cold install
      did before: ``QMSR_ORACLE_ASSUME_COMPILED=1``);
    * ``twins first`` (the choice): the exact twins run while the kernels are not compiled; the command
      line starts the compilation in the background (here run in the foreground afterwards, timed
      alone: ``python -m qmsr_oracle.warmup``);
    * ``compiled``: the same solve once the warm-up is done (every later run).

    The answer is checked: the three solves print the same metrics, bit for bit.
    """
    p = argparse.ArgumentParser(prog="python -m benchmarks.startup first-run")
    p.add_argument("--space", default="single", help="space of the solve (default: %(default)s)")
    p.add_argument("--out", default=str(RESULTS / "first-run.json"), help="JSON file to write (and .md beside it)")
    args = p.parse_args(argv)
    solve = [sys.executable, "-m", "qmsr_oracle.cli", "solve", "--space", args.space, "--json", "--quiet"]
    load0 = os.getloadavg()
    rows, answers = {}, {}
    with tempfile.TemporaryDirectory(prefix="qmsr-firstrun-") as tmp:
        base = dict(os.environ, PYTHONPATH=str(ROOT), QMSR_ORACLE_NO_WARMUP="1")
        base.pop("QMSR_ORACLE_ASSUME_COMPILED", None)
        subprocess.run(solve, env=dict(base, NUMBA_CACHE_DIR=str(pathlib.Path(tmp) / "data")), cwd=ROOT,
                       check=True, capture_output=True)  # the default data present (generated if missing)
        old = dict(base, NUMBA_CACHE_DIR=str(pathlib.Path(tmp) / "old"), QMSR_ORACLE_ASSUME_COMPILED="1")
        new = dict(base, NUMBA_CACHE_DIR=str(pathlib.Path(tmp) / "new"))
        for label, cmd, env in (("compile first: first solve", solve, old),
                                ("twins first: first solve", solve, new),
                                ("twins first: the one-time warm-up", [sys.executable, "-m", "qmsr_oracle.warmup",
                                                                       "--quiet"], new),
                                ("compiled: a later solve", solve, new)):
            wall, out, _ = _timed(cmd, env)
            rows[label] = {"wall_s": wall}
            if cmd is solve:
                d = json.loads(out)
                rows[label]["solve_s"] = d["seconds"]
                answers[label] = d["metrics"]
    first = next(iter(answers.values()))
    if any(v != first for v in answers.values()):
        raise SystemExit(f"the flows disagree: {answers}")
    load1 = os.getloadavg()
    result = {"command": "python -m benchmarks.startup first-run" + (f" --space {args.space}" if args.space != "single" else ""),
              "machine": _machine(), "load_start": load0[0], "load_end": load1[0], "space": args.space,
              "ndcg@10": first["ndcg@10"], "flows": rows}
    out = pathlib.Path(args.out)
    out.write_text(json.dumps(result, indent=2) + "\n")
    md = first_run_table(result)
    out.with_suffix(".md").write_text(md)
    print(md)
    return 0


def first_run_table(result) -> str:
    """The Markdown table of a ``first-run`` results object."""
    lines = [f"{result['machine']}; load average {result['load_start']:.1f} at the start, "
             f"{result['load_end']:.1f} at the end. Seconds, one fresh process each, empty numba cache.", "",
             "| flow | whole process | the solve (`seconds`) |", "|---|---|---|"]
    for label, r in result["flows"].items():
        lines.append(f"| {label} | {r['wall_s']:.1f} | {r['solve_s']:.2f} |" if "solve_s" in r
                     else f"| {label} | {r['wall_s']:.1f} | — |")
    lines += ["", f"Answer checked: the three solves give the same metrics, bit for bit (NDCG@10 "
              f"{result['ndcg@10']!r}).", "", f"Command: `{result['command']}`", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["first-run"]:
        return first_run(argv[1:])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5, help="timed runs of each command (default 5)")
    p.add_argument("--before", help="git revision to time as the 'before' tree (default: none)")
    p.add_argument("--out", default=str(RESULTS / "startup.md"), help="Markdown file to write")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="qmsr-startup-") as tmp:
        tmp = pathlib.Path(tmp)
        trees = {}
        if args.before:
            rev = subprocess.run(["git", "rev-parse", "--short", args.before], cwd=ROOT, check=True,
                                 capture_output=True, text=True).stdout.strip()
            trees[f"before ({rev})"] = _export(args.before, tmp / "before")
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        trees[f"after ({head}{'+edits' if dirty else ''})"] = ROOT
        home = tmp / "home"
        home.mkdir()
        cache = tmp / "tiny.h5"
        subprocess.run([sys.executable, "-m", "qmsr_oracle.cli", "synth", "--preset", "tiny", "--out", str(cache),
                        "--quiet"], env=_env(ROOT, home), cwd=ROOT, check=True, capture_output=True)
        solve = [sys.executable, "-m", "qmsr_oracle.cli", "solve", "--cache", str(cache), "--space", "single",
                 "--json", "--quiet"]
        base_env = _env(tmp, home)
        torch_t = _wall([sys.executable, "-c", "import torch"], env=base_env, cwd=tmp, runs=args.runs)
        bare_t = _wall([sys.executable, "-c", "pass"], env=base_env, cwd=tmp, runs=args.runs)
        rows, answers = [], {}
        for label, tree in trees.items():
            env = _env(tree, home)
            where, loaded = _loaded(tree, env, ["--help"])
            loaded_solve = _loaded(tree, env, solve[3:])[1]
            if not pathlib.Path(where).resolve().is_relative_to(tree.resolve()):
                raise SystemExit(f"{label}: imported {where}, not the tree {tree}")
            help_t = _wall([sys.executable, "-m", "qmsr_oracle.cli", "--help"], env=env, cwd=tree, runs=args.runs)
            imp, per = _import_times(tree, env, args.runs)
            solve_t = _wall(solve, env=env, cwd=tree, runs=args.runs)
            out = json.loads(subprocess.run(solve, env=env, cwd=tree, check=True, capture_output=True,
                                            text=True).stdout)
            answers[label] = (out["n_samples"], out["metrics"])
            rows.append((label, help_t, imp, per, loaded, solve_t, loaded_solve))
        first = next(iter(answers.values()))
        if any(v != first for v in answers.values()):
            raise SystemExit(f"the trees disagree on the tiny solve: {answers}")
    load = os.getloadavg()
    lines = [
        "# Start-up of the command line",
        "",
        f"{_machine()}; load average {load[0]:.1f} during the run (2 cores shared with other jobs: "
        "the medians, not single runs, are the figures). Seconds, median of "
        f"{args.runs} fresh processes after a warm-up (min in brackets).",
        "",
        f"Baselines in the same run: `python -c \"import torch\"` **{_stats(torch_t)}**, "
        f"`python -c pass` {_stats(bare_t)}.",
        "",
        "| tree | `--help` | import time of `--help` | heavy modules after `--help` | "
        "`solve --space single` (tiny cache, whole process) | heavy modules after the solve |",
        "|---|---|---|---|---|---|",
    ]
    for label, help_t, imp, per, loaded, solve_t, loaded_solve in rows:
        heavy = ", ".join(f"{m} ({per[m]:.2f})" if m in per else m for m in loaded) or "none"
        lines.append(f"| {label} | {_stats(help_t)} | {imp:.3f} | {heavy} | {_stats(solve_t)} | "
                     f"{', '.join(loaded_solve) or 'none'} |")
    n, metrics = first
    lines += ["", f"Answer checked: every tree's tiny solve gives the same {n} samples and metrics, bit for bit "
              f"(NDCG@10 {metrics['ndcg@10']!r}).", "",
              "Import times are `python -X importtime -m qmsr_oracle.cli --help` (median of the runs): the sum "
              "of the top-level "
              "modules' cumulative times, and (in brackets) a heavy package's cumulative time where it is first "
              "imported.",
              "", f"Command: `python -m benchmarks.startup --runs {args.runs}"
              + (f" --before {args.before}`" if args.before else "`"), ""]
    text = "\n".join(lines)
    print(text)
    pathlib.Path(args.out).write_text(text)
    return 0


def _machine() -> str:
    import platform

    cpu = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


if __name__ == "__main__":
    sys.exit(main())
