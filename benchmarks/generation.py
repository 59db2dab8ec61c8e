"""Time of generating a synthetic preset with the command the README shows.

Runs ``python -m qmsr_oracle.cli synth --preset PRESET --seed SEED --out OUT
--quiet`` in a child process (what a user types, imports included), timed
by the wall clock, with the child's peak RSS; then checks the answer: the
written file opens as a valid v1 cache (:func:`qmsr_oracle._cache.open_cache`
checks every index) and holds exactly the preset's planned samples per split
and source. A failed check exits with status 1.

    python -m benchmarks.generation --preset paper-test --out paper-test.h5
    python -m benchmarks.generation --preset small            # into a temporary folder, then removed

Writes ``benchmarks/results/generation-PRESET.json`` and ``.md`` (machine,
load average before and after, seconds, file size, peak RSS).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

from benchmarks._common import RESULTS, load_average, machine, write_results
from qmsr_oracle import synth
from qmsr_oracle.cache import open_cache


def planned_counts(preset: str, split_mode: str = "random") -> dict[str, dict[str, int]]:
    """Samples per split and source that ``preset`` plans (zero cells left out)."""
    counts = synth.PRESETS[preset].planned_counts(split_mode)
    return {s: {src: n for src, n in v.items() if n} for s, v in counts.items() if sum(v.values())}


def cache_counts(path) -> dict[str, dict[str, int]]:
    """Samples per split and source of a cache, read through the validating reader."""
    with open_cache(path) as c:
        pairs = collections.Counter(zip(c.split.tolist(), c.source.tolist()))
    out: dict[str, dict[str, int]] = {}
    for (split, source), n in sorted(pairs.items()):
        out.setdefault(split, {})[source] = n
    return out


def check_generated(path, preset: str, split_mode: str = "random") -> list[str]:
    """Problems of a generated cache: empty when it holds exactly the preset's planned samples."""
    want, got = planned_counts(preset, split_mode), cache_counts(path)
    if want == got:
        return []
    return [f"`{path}` holds samples {got}, preset `{preset}` plans {want}"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper-test", choices=sorted(synth.PRESETS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split-mode", default="random", choices=synth.SPLIT_MODES)
    p.add_argument("--out", help="cache to write and keep (default: a temporary file, removed afterwards)")
    args = p.parse_args(argv)
    tmp = None
    if args.out:
        out = pathlib.Path(args.out)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="qmsr-gen-")
        out = pathlib.Path(tmp.name) / f"{args.preset}.h5"
    cmd = [sys.executable, "-m", "qmsr_oracle.cli", "synth", "--preset", args.preset, "--seed", str(args.seed),
           "--split-mode", args.split_mode, "--out", str(out), "--quiet"]
    shown = (f"qmsr-oracle synth --preset {args.preset} --seed {args.seed}"
             + (f" --split-mode {args.split_mode}" if args.split_mode != "random" else "") + f" --out {out.name}")
    try:
        load_before = load_average()
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        seconds = time.perf_counter() - t0
        load_after = load_average()
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr, end="")
            print(f"generation: `{shown}` exited with status {proc.returncode}", file=sys.stderr)
            return 1
        child_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
        size = out.stat().st_size
        problems = check_generated(out, args.preset, args.split_mode)
        counts = cache_counts(out)
    finally:
        if tmp is not None:
            tmp.cleanup()
    report = {
        "machine": machine(), "command": shown, "preset": args.preset, "seed": args.seed,
        "split_mode": args.split_mode, "seconds": seconds, "file_bytes": size, "file_gb": size / 1e9,
        "peak_rss_gb_child": child_rss, "samples": counts,
        "command_message": (proc.stderr.strip().splitlines() or [""])[-1],
        "n_samples": sum(sum(v.values()) for v in counts.values()),
        "check": {"ok": not problems, "problems": problems,
                  "what": "the file opens as a valid v1 cache and holds exactly the preset's planned samples "
                          "per split and source"},
        "load_average_before": load_before, "load_average_after": load_after,
    }
    md = [f"# Generating `{args.preset}` ({machine()})", "",
          f"`{shown}`: **{seconds:.1f} s**, {size / 1e9:.2f} GB ({size / 2**30:.2f} GiB), "
          f"{report['n_samples']} samples, peak RSS {child_rss:.2f} GB",
          "", f"samples per split and source: {counts}",
          "", f"check (valid v1 cache with the preset's planned samples): {'ok' if not problems else 'FAILED'}",
          "", f"load average (1, 5, 15 min) before {load_before}, after {load_after}: the machine's 2 cores are "
              f"shared with other work, so times are noisier (2-3x) than on an idle machine."]
    write_results(f"generation-{args.preset}", report, md)
    print("\n".join(md))
    if problems:
        print("generation check FAILED: " + "; ".join(problems), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
