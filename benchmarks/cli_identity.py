"""Bit-for-bit regression of the command line's outputs against a stored reference run.

The companion of ``benchmarks/solve_identity.py`` (which compares the
library's in-memory runs): this one runs a fixed list of ``qmsr-oracle``
commands on small generated caches and compares every file they write,

- HDF5 files (caches, statistics, targets): every dataset bit for bit and
  every root attribute (``solve_identity.compare_files``), except the
  attributes that record a time or a path;
- JSON files and ``--json`` output: equal after dropping timing and path keys
  (``seconds``, ``timings``, ``elapsed`` ...);
- router weights (``router.safetensors``): byte for byte.

    python -m benchmarks.cli_identity record --out REF_DIR
    python -m benchmarks.cli_identity compare --ref REF_DIR

The commands run through the ``qmsr-oracle`` script beside this Python, with
one torch thread, so that a router trained with a fixed seed is reproducible.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

from benchmarks.solve_identity import compare_files

# (name, argv, files it writes relative to the work dir, whether stdout is JSON)
STEPS = (
    ("synth-tiny", ["synth", "--preset", "tiny", "--seed", "3", "--out", "tiny.h5", "--quiet"], ["tiny.h5"], False),
    ("reduce-tiny", ["reduce", "--cache", "tiny.h5", "--out", "tiny.stats.h5", "--quiet"], ["tiny.stats.h5"], False),
    ("exact-single", ["solve", "--cache", "tiny.stats.h5", "--space", "single", "--out", "t-single.h5", "--json",
                      "--quiet"], ["t-single.h5"], True),
    ("exact-unrestricted", ["solve", "--cache", "tiny.stats.h5", "--space", "unrestricted", "--out", "t-unr.h5",
                            "--json", "--quiet"], ["t-unr.h5"], True),
    ("exact-subset", ["solve", "--cache", "tiny.stats.h5", "--space", "single", "--experts", "UColor,PUGAN,SLURPP",
                      "--json", "--quiet"], [], True),
    ("exact-jobs", ["solve", "--cache", "tiny.h5", "--space", "single,unrestricted", "--jobs", "2", "--chunk-size",
                    "64", "--out", "m-{space}.h5", "--json", "--quiet"], ["m-single.h5", "m-unrestricted.h5"], True),
    ("surrogate-single", ["solve", "--cache", "tiny.stats.h5", "--space", "single", "--solver", "surrogate",
                          "--seed", "1", "--out", "s-single.h5", "--json", "--quiet"], ["s-single.h5"], True),
    ("surrogate-unrestricted", ["solve", "--cache", "tiny.stats.h5", "--space", "unrestricted", "--solver",
                                "surrogate", "--seed", "1", "--out", "s-unr.h5", "--json", "--quiet"], ["s-unr.h5"], True),
    ("baselines", ["solve", "--cache", "tiny.stats.h5", "--space", "uniform", "--json", "--quiet"], [], True),
    ("verify", ["verify", "--cache", "tiny.h5", "--targets", "t-single.h5", "--json"], [], True),
    ("removal", ["analyze", "removal", "--cache", "tiny.stats.h5", "--out", "removal", "--quiet"], ["removal"], False),
    ("shapley", ["analyze", "shapley", "--cache", "tiny.stats.h5", "--method", "permutation", "--permutations", "20",
                 "--out", "shapley", "--quiet"], ["shapley"], False),
    ("complementarity", ["analyze", "complementarity", "--cache", "tiny.stats.h5", "--solver", "exact", "--out",
                         "compl", "--quiet"], ["compl"], False),
    ("complementarity-targets", ["analyze", "complementarity", "--cache", "tiny.stats.h5", "--targets", "t-unr.h5",
                                 "--out", "compl-t", "--quiet"], ["compl-t"], False),
    ("targets-train", ["solve", "--cache", "tiny.stats.h5", "--space", "single", "--split", "train", "--out",
                       "t-train.h5", "--quiet"], ["t-train.h5"], False),
    ("train", ["train", "--cache", "tiny.stats.h5", "--targets", "t-train.h5", "--out", "router", "--epochs", "2",
               "--seed", "0", "--quiet"], ["router"], False),
    ("evaluate", ["evaluate", "--cache", "tiny.stats.h5", "--router", "router", "--json", "--quiet"], [], True),
    ("report-coverage", ["report", "coverage", "--cache", "tiny.stats.h5", "--out", "coverage", "--quiet"],
     ["coverage"], False),
)

_VOLATILE = ("seconds", "timing", "timings", "elapsed", "time", "wall", "date", "created", "command", "cache",
             "path", "out", "targets", "router", "stats", "version")
_VOLATILE_ATTRS = ("created", "command", "cache", "cache_path", "source_path", "cache_mtime_ns", "stats_path", "path")


def _drop(obj):
    if isinstance(obj, dict):
        return {k: _drop(v) for k, v in obj.items()
                if not any(k == v_ or k.endswith("_" + v_) or k.startswith(v_ + "_") for v_ in _VOLATILE)}
    if isinstance(obj, list):
        return [_drop(v) for v in obj]
    return obj


def _script() -> str:
    exe = pathlib.Path(sys.executable).with_name("qmsr-oracle")
    return str(exe) if exe.exists() else shutil.which("qmsr-oracle")


def run_steps(work: pathlib.Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", QMSR_ORACLE_TORCH_THREADS="1")
    work.mkdir(parents=True, exist_ok=True)
    for name, argv, _, is_json in STEPS:
        out = subprocess.run([_script(), *argv], cwd=work, env=env, capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"{name}: exit {out.returncode}: {out.stderr.strip()[-400:]}")
        if is_json:
            (work / f"{name}.stdout.json").write_text(out.stdout)
        print(f"ran {name}", flush=True)


def _files(root: pathlib.Path):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file() and ".journal" not in p.name)


def compare_dirs(ref: pathlib.Path, new: pathlib.Path) -> list[str]:
    diff = []
    a, b = set(_files(ref)), set(_files(new))
    diff += [f"only in one: {p}" for p in sorted(a ^ b)]
    for rel in sorted(a & b):
        f, g = ref / rel, new / rel
        if rel.suffix == ".h5":
            d = [x for x in compare_files(f, g)
                 if not (x.startswith("attrs/") and x[6:] in _VOLATILE_ATTRS)]
            diff += [f"{rel}: {x}" for x in d]
        elif rel.suffix == ".json":
            if _drop(json.loads(f.read_text())) != _drop(json.loads(g.read_text())):
                diff.append(str(rel))
        elif rel.suffix in (".safetensors", ".npz", ".npy"):
            if f.read_bytes() != g.read_bytes():
                diff.append(str(rel))
    return diff


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mode", choices=("record", "compare"))
    p.add_argument("--out", help="record: directory for the outputs")
    p.add_argument("--ref", help="compare: directory written by record")
    p.add_argument("--keep", help="compare: keep the new outputs in this directory")
    args = p.parse_args(argv)
    if args.mode == "record":
        if not args.out:
            p.error("record needs --out")
        run_steps(pathlib.Path(args.out))
        return 0
    if not args.ref:
        p.error("compare needs --ref")
    work = pathlib.Path(args.keep) if args.keep else pathlib.Path(tempfile.mkdtemp(prefix="cli-identity-"))
    run_steps(work)
    diff = compare_dirs(pathlib.Path(args.ref), work)
    for d in diff:
        print("DIFF", d)
    print(f"{len(_files(pathlib.Path(args.ref))) - len({d.split(':')[0] for d in diff})} of "
          f"{len(_files(pathlib.Path(args.ref)))} files identical")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
