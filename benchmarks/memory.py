"""Bounded memory (issue 12 §4): peak RSS and time of ``reduce`` + exact ``solve`` against the samples processed.

For every cache and every split of it (``--splits``, e.g. ``test,val,train,all``
on ``paper``: 6,377 to 52,602 samples), two whole processes as a user runs
them, each under ``/usr/bin/time`` (peak RSS, storage reads, wall time)::

    qmsr-oracle reduce --cache CACHE --split S --out DIR/NAME-S.stats.h5
    qmsr-oracle solve  --cache DIR/NAME-S.stats.h5 --split S --space single --json [--jobs/--backend ...]

The answer is checked (``solve`` scores every sample of S, every scored sample
certified or bounded). In the same run, before the processes, the disk's
sequential read rate is measured with ``dd iflag=direct`` (O_DIRECT: not the
page cache) on a slab of the first cache, and each reduction's sustained read
rate is set against it: *needed* = the bytes of the features of the images S
uses (what a reduction must read), *storage* = the bytes the process read from
the block device (``/usr/bin/time``'s file-system inputs; less than needed
where the file is in the page cache). ``--cold CACHE`` evicts that cache
file from the page cache (``posix_fadvise(DONTNEED)``, that file only) before
each of its reductions, so they read from disk.

Memory is bounded by the chunk size when the peak RSS stays flat while time
grows linearly with the samples: the report gives the peak RSS's range
(max / min over the runs) and the least-squares line time = a + b * samples
with its largest relative residual. A warm-up process (``qmsr-oracle --help``)
runs first so that the first timed run does not pay for a cold interpreter.

    python -m benchmarks.memory --cache paper-test.h5 --cache paper.h5 \\
        --splits test,val,train,all --cold paper.h5 [--solve-args "--jobs 2"] [--name memory]

Writes ``benchmarks/results/NAME.json``, ``NAME.md`` (the printed report) and
``NAME.png`` (the curves: peak RSS and time against samples).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shlex
import subprocess
import sys
import tempfile
import time

import h5py
import numpy as np

from benchmarks._common import RESULTS, load_average, machine, write_results

ROOT = pathlib.Path(__file__).resolve().parents[1]
TIME_FORMAT = "%e %M %I %O"  # wall seconds, peak RSS (KiB), file-system inputs and outputs (512-byte blocks)


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "qmsr_oracle.cli", *map(str, args)]


def timed(cmd: list[str]) -> dict:
    """Run ``cmd`` under ``/usr/bin/time``: wall s, peak RSS GB, storage read/written GB, stdout."""
    with tempfile.NamedTemporaryFile("r", suffix=".time") as tf:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        proc = subprocess.run(["/usr/bin/time", "-f", TIME_FORMAT, "-o", tf.name, *cmd], capture_output=True,
                              text=True, env=env, cwd=ROOT)
        if proc.returncode != 0:
            raise SystemExit(f"memory: `{shlex.join(cmd)}` failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
        wall, rss_kib, inblocks, outblocks = tf.read().split()[-4:]
    return {"seconds": float(wall), "peak_rss_gb": int(rss_kib) / 2**20, "storage_read_gb": int(inblocks) * 512 / 1e9,
            "storage_written_gb": int(outblocks) * 512 / 1e9, "stdout": proc.stdout}


def split_sizes(path) -> dict:
    """Samples of each split, and the bytes of the features of the images each uses (what a reduction reads)."""
    from qmsr_oracle.cache import open_cache

    with open_cache(path) as cache:
        offsets = np.asarray(cache.candidate_offsets)
        sample_image = np.asarray(cache.sample_image)
        split = np.asarray(cache.split).astype(str)
    with h5py.File(path, "r") as f:
        raw, experts = f["candidates/raw"], f["candidates/experts"]
        per_candidate = raw.dtype.itemsize * int(np.prod(raw.shape[1:])) \
            + experts.dtype.itemsize * int(np.prod(experts.shape[1:]))
    out = {}
    for name in ("test", "val", "train", "all"):
        mask = np.ones(split.shape[0], dtype=bool) if name == "all" else split == name
        if not mask.any():
            continue
        images = np.unique(sample_image[mask])
        n_cand = int((offsets[images + 1] - offsets[images]).sum())
        out[name] = {"samples": int(mask.sum()), "images": int(images.size), "candidates": n_cand,
                     "feature_bytes": n_cand * per_candidate}
    return out


def drop_from_page_cache(path) -> None:
    """Evict ``path``'s pages from the page cache (that file only)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def disk_read_rate(path, *, gib: float = 2.0) -> dict:
    """Sequential read rate of ``path``'s device: ``dd iflag=direct`` of a slab from the file's middle."""
    size = os.path.getsize(path)
    bs = 16 << 20
    count = max(1, min(int(gib * 2**30) // bs, size // bs - 1))
    skip = max(0, (size // bs - count) // 2)
    cmd = ["dd", f"if={path}", "of=/dev/null", f"bs={bs}", f"count={count}", f"skip={skip}", "iflag=direct"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"memory: `{shlex.join(cmd)}` failed: {proc.stderr.strip()}")
    nbytes = count * bs
    return {"command": shlex.join(cmd), "bytes": nbytes, "seconds": seconds, "mb_per_s": nbytes / seconds / 1e6}


def check_answer(js: dict, n_samples: int, where: str) -> None:
    if js.get("n_samples") != n_samples:
        raise SystemExit(f"memory: {where}: solve scored {js.get('n_samples')} samples, the split has {n_samples}")
    if js.get("n_certified", 0) + js.get("n_bounded", 0) != js.get("n_scored"):
        raise SystemExit(f"memory: {where}: certified + bounded != scored ({js})")


def linear_fit(x, y) -> dict:
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 2 or np.ptp(x) == 0:
        return {"intercept_s": float(y.mean()), "s_per_sample": None, "max_rel_residual": None}
    b, a = np.polyfit(x, y, 1)
    resid = (y - (a + b * x)) / y
    return {"intercept_s": float(a), "s_per_sample": float(b), "max_rel_residual": float(np.abs(resid).max())}


def plot(runs, out_png) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for c, cache in enumerate(sorted({r["cache_name"] for r in runs}, reverse=True)):
        rs = sorted((r for r in runs if r["cache_name"] == cache), key=lambda r: r["samples"])
        n = [r["samples"] for r in rs]
        color = f"C{c}"
        ax1.plot(n, [r["reduce"]["peak_rss_gb"] for r in rs], "o-", color=color, label=f"{cache}: reduce")
        ax1.plot(n, [r["solve"]["peak_rss_gb"] for r in rs], "s--", color=color, label=f"{cache}: solve (single)")
        ax2.plot(n, [r["reduce"]["seconds"] + r["solve"]["seconds"] for r in rs], "o-", color=color,
                 label=f"{cache}: reduce + solve")
        for r in rs:
            ax1.annotate(r["split"], (r["samples"], r["reduce"]["peak_rss_gb"]), fontsize=7,
                         textcoords="offset points", xytext=(3, 3))
    ax1.set_xlabel("samples processed")
    ax1.set_ylabel("peak RSS (GB)")
    ax1.set_ylim(bottom=0)
    ax1.set_title("peak resident memory per process")
    ax2.set_xlabel("samples processed")
    ax2.set_ylabel("wall seconds")
    ax2.set_ylim(bottom=0)
    ax2.set_title("time")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", action="append", default=[], help="a v1 cache (repeat for several)")
    p.add_argument("--splits", default="test,val,train,all", help="splits to run where the cache has them")
    p.add_argument("--space", default="single")
    p.add_argument("--work-dir", default=None, help="where the statistics files go (default: a temporary folder)")
    p.add_argument("--cold", action="append", default=[],
                   help="a cache to evict from the page cache before each of its reductions (repeat)")
    p.add_argument("--reduce-args", default="", help="extra arguments of reduce (e.g. \"--jobs 2\")")
    p.add_argument("--solve-args", default="", help="extra arguments of solve")
    p.add_argument("--name", default="memory", help="results file stem (default memory)")
    p.add_argument("--from-json", help="rewrite the report, table and plot of a results file (no runs)")
    args = p.parse_args(argv)
    if args.from_json:
        old = json.loads(pathlib.Path(args.from_json).read_text())
        args.command, args.machine, args.load_end = old["command"], old["machine"], old["load_average_end"]
        args.space = old["space"]
        caches = list(dict.fromkeys(r["cache"] for r in old["runs"]))
        _report(args, argv, caches, old["disk_sequential_read"], old["load_average_start"], old["runs"],
                final=old.get("complete", True))
        return 0
    caches = [pathlib.Path(c).resolve() for c in args.cache]
    if not caches:
        raise SystemExit("memory: give at least one `--cache`")
    for c in caches:
        if not c.is_file():
            raise SystemExit(f"memory: `--cache` {c} is not a file")
    cold = {pathlib.Path(c).resolve() for c in args.cold}
    wanted = [s.strip() for s in args.splits.split(",") if s.strip()]
    work = pathlib.Path(args.work_dir) if args.work_dir else pathlib.Path(tempfile.mkdtemp(prefix="qmsr-memory-"))
    work.mkdir(parents=True, exist_ok=True)
    load_start = load_average()
    timed(_cli("--help"))  # warm-up: interpreter and imports on disk in the page cache
    disk = disk_read_rate(caches[-1])
    runs = []
    for cache in caches:
        sizes = split_sizes(cache)
        name = cache.stem
        for split in wanted:
            if split not in sizes:
                continue
            if split == "all" and len(sizes) == 2:  # one split: "all" is the same samples again
                continue
            info = sizes[split]
            stats_path = work / f"{name}-{split}.stats.h5"
            if cache in cold:
                drop_from_page_cache(cache)
            red = timed(_cli("reduce", "--cache", cache, "--split", split, "--out", stats_path,
                             *shlex.split(args.reduce_args)))
            sol = timed(_cli("solve", "--cache", stats_path, "--split", split, "--space", args.space, "--json",
                             *shlex.split(args.solve_args)))
            js = json.loads(sol.pop("stdout"))
            red.pop("stdout")
            check_answer(js, info["samples"], f"{name} --split {split}")
            red["needed_read_mb_per_s"] = info["feature_bytes"] / red["seconds"] / 1e6
            red["storage_read_mb_per_s"] = red["storage_read_gb"] * 1e3 / red["seconds"]
            total = red["seconds"] + sol["seconds"]
            run = {"cache": str(cache), "cache_name": name, "cache_gb": cache.stat().st_size / 1e9, "split": split,
                   **info, "reduce": red, "solve": sol, "samples_per_s": info["samples"] / total,
                   "ndcg@10": js["metrics"]["ndcg@10"], "n_certified": js.get("n_certified"),
                   "load_after": load_average()}
            runs.append(run)
            print(f"{name} {split}: {info['samples']} samples, reduce {red['seconds']:.1f} s "
                  f"{red['peak_rss_gb']:.2f} GB, solve {sol['seconds']:.1f} s {sol['peak_rss_gb']:.2f} GB",
                  file=sys.stderr, flush=True)
            stats_path.unlink(missing_ok=True)
            _report(args, argv, caches, disk, load_start, runs, final=False)
    _report(args, argv, caches, disk, load_start, runs, final=True)
    return 0


def _report(args, argv, caches, disk, load_start, runs, *, final) -> None:
    """Write the results files (after every run, so that an interrupted benchmark keeps what it measured)."""
    rss = [max(r["reduce"]["peak_rss_gb"], r["solve"]["peak_rss_gb"]) for r in runs]
    fits = {}
    for cache in dict.fromkeys(r["cache_name"] for r in runs):
        rs = [r for r in runs if r["cache_name"] == cache]
        fits[cache] = linear_fit([r["samples"] for r in rs], [r["reduce"]["seconds"] + r["solve"]["seconds"] for r in rs])
    command = getattr(args, "command", None) or \
        "python -m benchmarks.memory " + shlex.join(argv if argv is not None else sys.argv[1:])
    end_load = getattr(args, "load_end", None) or load_average()
    report = {"command": command, "machine": getattr(args, "machine", None) or machine(),
              "load_average_start": load_start, "load_average_end": end_load,
              "disk_sequential_read": disk, "space": args.space, "runs": runs,
              "peak_rss_gb_min": min(rss), "peak_rss_gb_max": max(rss), "peak_rss_ratio": max(rss) / min(rss),
              "time_vs_samples": fits}
    lines = [f"# Peak memory and time against samples processed ({args.space}, exact)", "",
             f"`{report['command']}`", "", f"{report['machine']}; load average {load_start} at the start, "
             f"{report['load_average_end']} at the end.", "",
             f"Disk sequential read (`dd iflag=direct`, {disk['bytes'] / 2**30:.1f} GiB of "
             f"{pathlib.Path(caches[-1]).name}): "
             f"**{disk['mb_per_s']:.0f} MB/s**.", "",
             "| cache | split | samples | images | features needed (GB) | reduce s | reduce peak RSS GB "
             "| read needed MB/s | read from disk MB/s | solve s | solve peak RSS GB | samples/s | NDCG@10 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        red, sol = r["reduce"], r["solve"]
        lines.append(f"| {r['cache_name']} ({r['cache_gb']:.1f} GB) | {r['split']} | {r['samples']} | {r['images']} "
                     f"| {r['feature_bytes'] / 1e9:.2f} | {red['seconds']:.1f} | {red['peak_rss_gb']:.2f} "
                     f"| {red['needed_read_mb_per_s']:.0f} | {red['storage_read_mb_per_s']:.0f} | {sol['seconds']:.1f} "
                     f"| {sol['peak_rss_gb']:.2f} | {r['samples_per_s']:.0f} | {r['ndcg@10']:.4f} |")
    lines += ["", f"Peak RSS over the runs: {min(rss):.2f} to {max(rss):.2f} GB "
              f"(max / min {report['peak_rss_ratio']:.2f})."]
    for cache, fit in fits.items():
        slope = fit["s_per_sample"]
        if slope is not None:
            lines.append(f"{cache}: time = a + b * samples with a = {fit['intercept_s']:.1f} s, "
                         f"b = {slope * 1e3:.2f} ms/sample, largest relative residual {fit['max_rel_residual']:.1%}.")
    out_png = RESULTS / f"{args.name}.png"
    RESULTS.mkdir(exist_ok=True)
    plot(runs, out_png)
    lines += ["", f"![peak RSS and time against samples]({out_png.name})"]
    report["complete"] = final
    if not final:
        lines += ["", "(partial: the benchmark was still running)"]
    write_results(args.name, report, lines)
    if final:
        print("\n".join(lines))


if __name__ == "__main__":
    raise SystemExit(main())
