"""Bit-for-bit regression of the oracle's outputs against a stored reference run.

Issue 12 §2 asks for a faster exact solve whose outputs do not change: the
weights, scores, bounds, certified flags, NDCG and margins of every space
and solver must equal those of the code before the change, bit for bit.
This script records them (``record``) with one version of the code and
compares (``compare``) another version against the record, array by array
with ``numpy.array_equal`` (NaN equal to NaN, nothing else tolerated).

    # with the old code on PYTHONPATH
    python -m benchmarks.solve_identity record --out ref
    # with the new code
    python -m benchmarks.solve_identity compare --ref ref
    # two targets files (`solve --out`), every dataset and attribute
    python -m benchmarks.solve_identity files OLD.h5 NEW.h5 [OLD2.h5 NEW2.h5 ...]

The cases: the default ``small`` statistics (every sample, every space, an
expert subset), the ``stress`` and ``tiny`` presets (``synth_stats``, in
memory: negative cosines, wide intervals), the surrogate on a slice of
``small``, and optionally ``--paper-test STATS`` (the exact solver, both
spaces, test split).

The ``stress`` and ``tiny`` cases reduce in memory with the running code, so
they compare the solve only while the reduction is unchanged (after issue
12's floor work the text cosines differ from the older reduction's by up to
1.7e-16: record again, or compare targets files solved from one statistics
file with ``files``); the ``small`` and ``paper-test`` cases read
statistics files and compare the solve alone.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

FIELDS = ("weights", "scores", "ndcg", "bound", "margin", "certified", "pair_offsets", "samples")


def _cases(paper_test):
    from qmsr_oracle.datasets import default_cache

    small = pathlib.Path(default_cache()).with_suffix("").with_suffix(".stats.h5")
    cases = []
    for space, experts in (("raw", None), ("uniform", None), ("fixed:UColor", None), ("single", None),
                           ("unrestricted", None), ("single", "UColor,PUGAN,SLURPP"),
                           ("unrestricted", "UColor,PUGAN,SLURPP"), ("unrestricted", "SLURPP")):
        cases.append(("small", str(small), space, experts, "exact", "all"))
    for preset in ("stress", "tiny"):
        for space in ("single", "unrestricted"):
            cases.append((preset, f"synth:{preset}", space, None, "exact", "all"))
    for space in ("single", "unrestricted"):
        cases.append(("small-surrogate", str(small), space, None, "surrogate", "slice"))
    if paper_test:
        for space in ("single", "unrestricted"):
            cases.append(("paper-test", paper_test, space, None, "exact", "test"))
    return cases


_LOADED: dict = {}


def _stats(source):
    if source not in _LOADED:
        if source.startswith("synth:"):
            from qmsr_oracle.synth import synth_stats

            _LOADED[source] = synth_stats(source.partition(":")[2], seed=0)
        else:
            from qmsr_oracle.stats import load_stats

            _LOADED[source] = load_stats(source)
    return _LOADED[source]


def _run(case):
    from qmsr_oracle.oracle import solve_space
    from qmsr_oracle.spaces import parse_space

    name, source, space_name, experts, solver, split = case
    stats = _stats(source)
    space = parse_space(space_name, stats.experts, experts=experts)
    kw = {}
    if split == "slice":
        kw["samples"] = stats.select("test")[:40]
        split = "test"
    t0 = time.perf_counter()
    run = solve_space(stats, space, solver=solver, split=split, rng=0, **kw)
    return run, time.perf_counter() - t0


def _key(case):
    name, _, space, experts, solver, _ = case
    return f"{name}__{space.replace(':', '-')}__{(experts or 'all').replace(',', '-')}__{solver}"


def _arrays(run):
    out = {}
    for f in FIELDS:
        v = getattr(run, f)
        if v is not None:
            out[f] = np.asarray(v)
    out["status"] = np.array(run.status)
    out["counts"] = np.array([run.n_tight, run.n_degenerate, run.n_uncertified])
    return out


def _same_bits(a, b) -> bool:
    """Equal dtype, shape and bytes (NaN payloads and signed zeros included)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind in "fiub":
        return a.tobytes() == b.tobytes()
    return np.array_equal(a, b)


def compare_files(old, new, *, attrs: bool = True) -> list[str]:
    """Datasets (and root attributes, with ``attrs``) of two HDF5 files that differ (empty: identical)."""
    import h5py

    diff = []
    with h5py.File(old, "r") as f, h5py.File(new, "r") as g:
        names_f, names_g = [], []
        f.visit(names_f.append)
        g.visit(names_g.append)
        diff += [f"only in one: {n}" for n in sorted(set(names_f) ^ set(names_g))]
        for n in sorted(set(names_f) & set(names_g)):
            if isinstance(f[n], h5py.Dataset) and not _same_bits(f[n][()], g[n][()]):
                diff.append(n)
        for key in sorted(set(f.attrs) | set(g.attrs)) if attrs else ():
            if key not in f.attrs or key not in g.attrs or not _same_bits(f.attrs[key], g.attrs[key]):
                diff.append(f"attrs/{key}")
    return diff


def _describe(name, a, b) -> str:
    """``name``, with the largest absolute difference and how many values differ for float arrays of one shape."""
    if a.dtype.kind != "f" or b.dtype.kind != "f" or a.shape != b.shape:
        return name
    d = np.abs(np.where(np.isnan(a) & np.isnan(b), 0.0, a.astype(np.float64) - b))
    changed = int(np.count_nonzero(d != 0)) if d.size else 0
    return f"{name} (max |diff| {float(np.nanmax(d)) if d.size else 0.0:.1e} in {changed} of {d.size})"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["files"]:
        pairs = argv[1:]
        if not pairs or len(pairs) % 2:
            print("files: give OLD NEW pairs", file=sys.stderr)
            return 2
        bad = 0
        for old, new in zip(pairs[::2], pairs[1::2]):
            diff = compare_files(old, new)
            bad += bool(diff)
            print(f"{'SAME' if not diff else 'DIFF'} {old} {new}" + (f"  differs: {', '.join(diff)}" if diff else ""))
        return 1 if bad else 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mode", choices=("record", "compare"))
    p.add_argument("--out", help="record: directory for the .npz files")
    p.add_argument("--ref", help="compare: directory written by record")
    p.add_argument("--paper-test", help="statistics file of paper-test (adds its two exact cases)")
    p.add_argument("--only", help="comma-separated case-name prefixes to run")
    args = p.parse_args(argv)
    cases = _cases(args.paper_test)
    if args.only:
        cases = [c for c in cases if any(_key(c).startswith(o) for o in args.only.split(","))]
    bad = 0
    for case in cases:
        key = _key(case)
        run, secs = _run(case)
        arrs = _arrays(run)
        timing = " ".join(f"{k} {v:.2f}" for k, v in run.timings.items())
        if args.mode == "record":
            d = pathlib.Path(args.out)
            d.mkdir(parents=True, exist_ok=True)
            np.savez(d / f"{key}.npz", **arrs)
            print(f"recorded {key}  {secs:.2f} s  ({timing})", flush=True)
            continue
        ref = np.load(pathlib.Path(args.ref) / f"{key}.npz")
        diff = sorted(set(ref.files) ^ set(arrs))
        for f in sorted(set(ref.files) & set(arrs)):
            a, b = ref[f], arrs[f]
            same = a.dtype == b.dtype and a.shape == b.shape and (
                np.array_equal(a, b, equal_nan=True) if a.dtype.kind == "f" else np.array_equal(a, b))
            if a.dtype.kind == "f" and same:  # bit for bit, signed zeros included
                same = np.array_equal(a.view(np.uint64 if a.itemsize == 8 else np.uint32),
                                      b.view(np.uint64 if b.itemsize == 8 else np.uint32))
            if not same:
                diff.append(_describe(f, a, b))
        bad += bool(diff)
        print(f"{'SAME' if not diff else 'DIFF'} {key}  {secs:.2f} s  ({timing})"
              + (f"  differs: {', '.join(diff)}" if diff else ""), flush=True)
    if args.mode == "compare":
        print(f"{len(cases) - bad} of {len(cases)} cases identical")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
