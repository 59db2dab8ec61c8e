"""The exact top-k search: the Python branch and bound against its numba-compiled twin, in one run (issue 12 §2).

On a statistics file (``reduce``'s output) the exact solver's searches are
captured as the oracle makes them (``solve_space`` of both spaces with
the public ``solvers.topk.solve_top_k_batch`` wrapped: the exact solver's
score intervals, inner intervals of degenerate rows, normalised gains), then each batch is searched by the Python code
(``compiled=False``, the reference) and by the compiled code
(``compiled=True``), interleaved ``--repeat`` times after a warm-up, the
fastest of each reported. The answer is checked: status, lists, node
counts and the bits of the values must be equal, else one line and exit 1.

In fresh processes it also measures the first use of the compiled search
(numba's import and set-up, the kernels loaded from numba's cache) and a
compilation with an empty cache (``NUMBA_CACHE_DIR`` a new folder, what a
fresh clone or CI pays once). With ``--before REV`` it runs the command line
as a user does, ``solve --space single,unrestricted --out DIR --json
--quiet``, with the code of ``REV`` (``git archive``) and with this code,
compares the targets files bit for bit
(:func:`benchmarks.solve_identity.compare_files`) and reports their
``timings.search``.

    python -m benchmarks.search_speed --stats paper-test.stats.h5 --before main

Writes ``benchmarks/results/search_speed.json`` and ``search_speed.md``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shlex
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks._common import load_average, machine, write_results

SPACES = ("single", "unrestricted")
FIELDS = ("status", "order_offsets", "order", "n_nodes")

_FIRST_USE = """
import time
t0 = time.perf_counter()
import numpy as np
from solvers.topk import solve_top_k_batch
t1 = time.perf_counter()
r = solve_top_k_batch(np.array([0.5, 0.0, 0.0]), np.array([0.6, 0.4, 0.55]), np.array([0.0, 1.0, 0.6]),
                      np.array([0, 3]), k=2, compiled=True)
t2 = time.perf_counter()
assert r.order.tolist() == [0, 1], r.order
print(t1 - t0, t2 - t1)
"""


def capture(stats_path, split):
    """The oracle's search batches of both spaces: [(space, lo, hi, gain, offsets), ...]."""
    import solvers.topk as topk  # the search's inputs are captured where the exact solver calls it
    from qmsr_oracle.oracle import solve_space
    from qmsr_oracle.stats import load_stats
    from qmsr_oracle.spaces import parse_space

    stats = load_stats(stats_path)
    calls = []
    real = topk.solve_top_k_batch

    def record(lo, hi, gain, offsets, **kw):
        calls.append((space_name, np.array(lo), np.array(hi), np.array(gain), np.array(offsets)))
        return real(lo, hi, gain, offsets, **kw)

    topk.solve_top_k_batch = record
    try:
        for space_name in SPACES:
            solve_space(stats, parse_space(space_name, stats.experts), solver="exact", split=split)
    finally:
        topk.solve_top_k_batch = real
    return calls


def same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in FIELDS) and a.value.tobytes() == b.value.tobytes()


def fresh(code, env=None):
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=pathlib.Path(__file__).resolve().parent.parent)
    if out.returncode:
        raise RuntimeError(out.stderr.strip().splitlines()[-1])
    return [float(x) for x in out.stdout.split()]


def cli_check(before, stats, split):
    """Both codes' ``solve --space single,unrestricted`` (targets identical?) and their ``timings.search``."""
    from benchmarks.solve_identity import compare_files
    from benchmarks.solve_speed import solve_timed

    root = pathlib.Path(__file__).resolve().parent.parent
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        old_dir = tmp / "before"
        old_dir.mkdir()
        archive = subprocess.run(["git", "-C", str(root), "archive", before], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(old_dir)], input=archive.stdout, check=True)
        for name, code in (("before", old_dir), ("after", root)):
            (tmp / name / "out").mkdir(parents=True, exist_ok=True)
            wall, obj = solve_timed(code, ["--cache", stats, "--split", split, "--space", ",".join(SPACES),
                                      "--out", str(tmp / name / "out")])
            out[name] = {"wall_seconds": wall, "search_seconds": {r["space"]: r["timings"]["search"]
                                                                   for r in obj["runs"]}}
        out["identical_targets"] = True
        for sp in SPACES:
            diff = compare_files(tmp / "before" / "out" / f"targets-{sp}.h5", tmp / "after" / "out" / f"targets-{sp}.h5")
            if diff:
                out["identical_targets"] = False
                out.setdefault("differences", {})[sp] = diff
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stats", required=True, help="statistics file (from `reduce`), e.g. paper-test.stats.h5")
    p.add_argument("--split", default="test")
    p.add_argument("--repeat", type=int, default=3, help="interleaved repetitions (the fastest of each is reported)")
    p.add_argument("--before", default=None, help="also run the command line of this git revision and of this code")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    from solvers.topk import solve_top_k_batch

    load_start = load_average()
    # first use in a fresh process (kernels in numba's cache), then a compilation from an empty cache
    first = fresh(_FIRST_USE)
    first = fresh(_FIRST_USE)  # (the first of the two may have filled the cache)
    with tempfile.TemporaryDirectory() as cache_dir:
        compile_ = fresh(_FIRST_USE, env=dict(os.environ, NUMBA_CACHE_DIR=cache_dir))
    calls = capture(args.stats, args.split)
    rows = []
    for space, lo, hi, gain, offsets in calls:
        warm = slice(0, min(offsets.size, 201))
        for c in (False, True):  # warm-up: a few samples each way
            solve_top_k_batch(lo[:offsets[warm][-1]], hi[:offsets[warm][-1]], gain[:offsets[warm][-1]],
                              offsets[warm], compiled=c)
        t_py, t_nb, ref = [], [], None
        for r in range(args.repeat):
            for c in ((False, True) if r % 2 == 0 else (True, False)):
                t0 = time.perf_counter()
                res = solve_top_k_batch(lo, hi, gain, offsets, compiled=c)
                (t_nb if c else t_py).append(time.perf_counter() - t0)
                if ref is None:
                    ref = res
                elif not same(res, ref):
                    print(f"search_speed: answer check FAILED: {space}: compiled and Python searches differ",
                          file=sys.stderr)
                    return 1
        rows.append({"space": space, "n_samples": int(offsets.size - 1), "n_pairs": int(lo.size),
                     "n_nodes": int(ref.n_nodes.sum()), "max_nodes_per_sample": int(ref.n_nodes.max()),
                     "python_seconds": min(t_py), "compiled_seconds": min(t_nb), "ratio": min(t_py) / min(t_nb),
                     "all_python_seconds": t_py, "all_compiled_seconds": t_nb})
    cli = cli_check(args.before, str(pathlib.Path(args.stats).resolve()), args.split) if args.before else None
    if cli is not None and not cli["identical_targets"]:
        print(f"search_speed: answer check FAILED: targets differ from {args.before}'s: {cli['differences']}",
              file=sys.stderr)
        return 1
    report = {
        "machine": machine(), "command": "python -m benchmarks.search_speed " + shlex.join(argv),
        "stats": str(args.stats), "split": args.split, "repeat": args.repeat, "spaces": rows,
        "first_use_seconds": {"import_solvers": first[0], "first_compiled_search": first[1]},
        "empty_cache_seconds": {"import_solvers": compile_[0], "first_compiled_search": compile_[1]},
        "cli": cli, "identical": True,
        "load_average_start": load_start, "load_average_end": load_average(),
    }
    md = [f"# The exact top-k search: Python against numba ({machine()})", "",
          f"`{report['command']}`", "",
          f"statistics `{args.stats}`, split `{args.split}`: the oracle's search batches of both spaces "
          f"(`solve_top_k_batch` as `solve_space` calls it), each searched by the Python branch and bound "
          f"(`compiled=False`) and by the compiled one, interleaved {args.repeat} times after a warm-up; the "
          "fastest of each. Status, lists, node counts and value bits identical.", "",
          "| space | samples | nodes | max nodes | Python (s) | compiled (s) | ratio |",
          "|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['space']} | {r['n_samples']:,} | {r['n_nodes']:,} | {r['max_nodes_per_sample']:,} | "
                  f"{r['python_seconds']:.3f} | {r['compiled_seconds']:.3f} | **{r['ratio']:.1f}x** |")
    md += ["", f"First use in a fresh process (numba's import and set-up, the kernels from its cache): "
           f"{first[1]:.2f} s (importing `solvers.topk`: {first[0]:.2f} s, numba not yet loaded). With an "
           f"empty cache (`NUMBA_CACHE_DIR` a new folder: compilation, once per clone or CI run): "
           f"{compile_[1]:.1f} s."]
    if cli:
        b, a = cli["before"], cli["after"]
        md += ["", f"Command line, `solve --cache {args.stats} --space single,unrestricted --out DIR --json --quiet`, "
               f"code of `{args.before}` against this code: targets files identical bit for bit; "
               "`timings.search` " + ", ".join(f"{sp} {b['search_seconds'][sp]:.2f} s -> {a['search_seconds'][sp]:.2f} s"
                                              for sp in SPACES)
               + f"; whole process {b['wall_seconds']:.1f} s -> {a['wall_seconds']:.1f} s (one run each)."]
    md += ["", f"load average (1, 5, 15 min) at the start {load_start}, at the end {report['load_average_end']} "
           "(2 cores shared with other work)."]
    write_results("search_speed", report, md)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
