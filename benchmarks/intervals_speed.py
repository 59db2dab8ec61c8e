"""Speed of the exact solver's interval stage: numba kernels against the numpy reference (issue 12, section 2).

For the statistics of ``paper-test`` (its test split: 6,377 samples, 528,233
candidate pairs, K + 1 = 10) this times, in one process and on the same
arrays, the three parts of the interval stage of ``solve --space
single,unrestricted``:

* the validation of ``G`` and ``a`` (``solvers.intervals.validate_gram_batch``,
  done once for both spaces),
* ``segment_intervals`` (``single``) and ``hull_intervals`` (``unrestricted``)
  on validated rows,

each with ``compiled=False`` (the numpy reference) and ``compiled=True``
(the numba twin), best of
``--repeats`` after a warm-up. The answer is checked: every field of the two
results must be equal byte for byte (exit 1 otherwise). The intervals of the
arithmetic before the compiled kernels (``einsum`` and numpy's pairwise sums
in the NNLS, put back into the reference by ``solvers.intervals.reference_sums``) are compared too: max
``|delta lo|``, ``|delta hi|`` and the rows whose status or degenerate flag
changes. Fresh-process costs are measured in subprocesses: importing numba
and the first call with the on-disk cache, and the compile time with an
empty cache (``NUMBA_CACHE_DIR`` set to a new folder).

    python -m benchmarks.intervals_speed --stats paper-test.stats.h5 [--split test] [--repeats 3]

Prints a Markdown table and writes ``benchmarks/results/intervals_speed.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks._common import load_average, machine, write_results

ROOT = pathlib.Path(__file__).resolve().parents[1]
FIELDS = ("status", "lo", "hi", "lam_lo", "lam_hi", "degenerate", "expert_lo", "expert_hi")

# a fresh process: import numba, load (or compile) the kernels, run both on 64 rows
_PROBE = """
import json, time
t0 = time.perf_counter()
import numpy as np
import solvers.intervals as iv
t1 = time.perf_counter()
import numba
t2 = time.perf_counter()
rng = np.random.default_rng(0)
X = rng.standard_normal((64, 12, 10)); X /= np.linalg.norm(X, axis=1, keepdims=True)
G = np.einsum("ndi,ndj->nij", X, X); G = 0.5 * (G + G.transpose(0, 2, 1)); a = X[:, 0, :].copy()
m = np.ones(10, bool)
t3 = time.perf_counter(); iv.validate_gram_batch(G, a, "a", compiled=True)
t4 = time.perf_counter(); iv.segment_intervals(G, a, allowed=m, _checked=True, compiled=True)
t5 = time.perf_counter(); iv.hull_intervals(G, a, allowed=m, _checked=True, compiled=True)
t6 = time.perf_counter()
print(json.dumps({"import_numba_s": t2 - t1, "first_validation_s": t4 - t3, "first_single_s": t5 - t4,
                  "first_unrestricted_s": t6 - t5, "total_s": (t2 - t1) + (t6 - t3)}))
"""


class AnswerMismatch(RuntimeError):
    pass


def _probe(env_extra=None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **(env_extra or {}))
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, cwd=ROOT,
                         check=True)
    return {k: round(v, 3) for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items()}


def _best(fn, repeats):
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _same(x, y) -> bool:
    if x is None or y is None:
        return x is None and y is None
    x, y = np.asarray(x), np.asarray(y)
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def check_same(got, ref, name: str) -> None:
    """Raise :class:`AnswerMismatch` unless every field of the two interval results has the same bytes."""
    bad = [f for f in FIELDS if not _same(getattr(got, f), getattr(ref, f))]
    if bad:
        raise AnswerMismatch(f"{name}: compiled and numpy differ in {bad}")


def _former_arithmetic(fn):
    """``fn()`` with the NNLS sums of the reference before this change (einsum, numpy's pairwise sums)."""
    from solvers.intervals import reference_sums

    with reference_sums(matvec=lambda G, x: np.einsum("nij,nj->ni", G, x), rowsum=lambda x: x.sum(axis=-1)):
        return fn()


def _delta(new, old) -> dict:
    def d(x, y):
        both = np.isfinite(x) & np.isfinite(y)
        return float(np.abs(x[both] - y[both]).max()) if both.any() else 0.0
    return {"max_abs_delta_lo": d(new.lo, old.lo), "max_abs_delta_hi": d(new.hi, old.hi),
            "rows_lo_differ": int((new.lo != old.lo).sum()), "rows_hi_differ": int((new.hi != old.hi).sum()),
            "rows_status_changed": int((new.status != old.status).sum()),
            "rows_degenerate_changed": int((new.degenerate != old.degenerate).sum())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stats", required=True, help="statistics file (or cache), e.g. paper-test.stats.h5")
    p.add_argument("--split", default="test")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--name", default="intervals_speed", help="results file stem under benchmarks/results/")
    args = p.parse_args(argv)

    from qmsr_oracle.stats import load_stats
    from qmsr_oracle.oracle import DEGENERATE_TOL
    from qmsr_oracle.spaces import parse_space
    import solvers.intervals as iv
    from solvers import COMPILED_MIN_SIZE
    from solvers.intervals import validate_gram_batch

    load_before = load_average()
    stats = load_stats(args.stats, split=args.split)
    rows, _ = stats.pairs_of(stats.select(args.split))  # the pairs the oracle gathers for the split
    G, a = stats.gram[stats.pair_candidate[rows]], stats.a[rows]
    N = int(a.shape[0])

    # warm-up: compile or load the kernels, touch the arrays
    for compiled in (True, False):
        iv.segment_intervals(G[:2000], a[:2000], compiled=compiled)
        iv.hull_intervals(G[:2000], a[:2000], compiled=compiled)
    rows = []
    report = {"command": "python -m benchmarks." + pathlib.Path(__file__).stem + " " + " ".join(sys.argv[1:] if argv is None else argv),
              "machine": machine(), "stats": str(args.stats), "split": args.split, "pairs": N, "K1": int(a.shape[1]),
              "repeats": args.repeats, "threshold_rows": COMPILED_MIN_SIZE["intervals"].cold}
    t_np, _ = _best(lambda: validate_gram_batch(G, a, "a", compiled=False), args.repeats)
    t_c, _ = _best(lambda: validate_gram_batch(G, a, "a", compiled=True), args.repeats)
    rows.append(("validation (G, a)", t_np, t_c))
    checks = {}
    for name, fn in (("single", iv.segment_intervals), ("unrestricted", iv.hull_intervals)):
        mask = parse_space(name, stats.experts).vertex_mask
        def run(compiled, fn=fn, mask=mask):
            return fn(G, a, allowed=mask, tol=DEGENERATE_TOL, _checked=True, compiled=compiled)
        t_np, ref = _best(lambda: run(False), args.repeats)
        t_c, got = _best(lambda: run(True), args.repeats)
        check_same(got, ref, name)
        former = _former_arithmetic(lambda: run(False))
        checks[name] = {"compiled_equals_numpy_bitwise": True, "vs_former_arithmetic": _delta(ref, former),
                        "n_max_iter": int((ref.status != iv.STATUS_OPTIMAL).sum()),
                        "n_degenerate": int(ref.degenerate.sum())}
        rows.append((f"{name} intervals", t_np, t_c))
    total_np = sum(r[1] for r in rows)
    total_c = sum(r[2] for r in rows)
    rows.append(("interval stage, both spaces", total_np, total_c))
    report["stages"] = [{"stage": s, "numpy_s": round(x, 3), "compiled_s": round(y, 3), "ratio": round(x / y, 2)}
                        for s, x, y in rows]
    report["checks"] = checks
    report["first_call_cached"] = _probe()
    with tempfile.TemporaryDirectory() as tmp:
        report["first_call_empty_cache"] = _probe({"NUMBA_CACHE_DIR": tmp})
    report["load_average_before"] = load_before
    report["load_average_after"] = load_average()

    fc, fe = report["first_call_cached"], report["first_call_empty_cache"]
    md = [f"# Interval stage: numba kernels vs the numpy reference ({N:,} pairs, K+1 = {a.shape[1]})", "",
          f"`{report['command']}`", "", f"Machine: {report['machine']}. Load average before "
          f"{load_before}, after {report['load_average_after']}. Best of {args.repeats} after a warm-up.", "",
          "| stage | numpy (s) | compiled (s) | speed-up |", "|---|---:|---:|---:|"]
    md += [f"| {s} | {x:.3f} | {y:.3f} | {x / y:.1f}x |" for s, x, y in rows]
    md += ["", "Answer: compiled == numpy byte for byte in every field, both spaces. Against the arithmetic before "
           "(einsum and pairwise sums in the NNLS):", ""]
    for name, c in checks.items():
        v = c["vs_former_arithmetic"]
        md.append(f"- `{name}`: max |delta lo| {v['max_abs_delta_lo']:.3g}, max |delta hi| {v['max_abs_delta_hi']:.3g} "
                  f"({v['rows_lo_differ']} / {v['rows_hi_differ']} rows differ), status changed in "
                  f"{v['rows_status_changed']} rows, degenerate flag in {v['rows_degenerate_changed']}")
    md += ["", f"Fresh process, kernels cached on disk: import numba {fc['import_numba_s']:.2f} s, first compiled call "
           f"(the validation: numba's start-up, paid once per process by whichever numba kernel runs first, "
           f"`reduce`'s and `realise`'s included) {fc['first_validation_s']:.2f} s, then loading the `single` kernel "
           f"{fc['first_single_s']:.3f} s and the `unrestricted` one {fc['first_unrestricted_s']:.3f} s "
           f"(total {fc['total_s']:.2f} s). Empty cache (compiling): validation {fe['first_validation_s']:.2f} s, "
           f"`single` {fe['first_single_s']:.2f} s, `unrestricted` {fe['first_unrestricted_s']:.2f} s (total "
           f"{fe['total_s']:.2f} s, once per installation: the machine code is cached beside the module). Below "
           f"{COMPILED_MIN_SIZE['intervals'].cold:,} rows `compiled=None` keeps the numpy reference (the same bits)."]
    js, mdp = write_results(args.name, report, md)
    print("\n".join(md))
    print(f"\nwrote {js} and {mdp}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
