"""How close ``reduce`` + exact ``solve`` come to the floor of the reduction (issue 12, section 2).

Measured in one run, on one cache (``paper-test``):

(a) read: ``candidates/raw`` and ``candidates/experts`` with plain h5py, in
    slabs of ``--slab`` rows;
(b) the floor: (a) plus, per slab, the conversion to a float64 slab and
    the Gram products of every candidate's K+1 stored vectors with
    ``torch.bmm`` (the unavoidable work); the same with numpy's stacked
    ``matmul`` is timed beside it (``reduce`` uses numpy's);
(c) what a user runs, each a whole process through the CLI (start-up
    included): ``qmsr-oracle reduce`` to a statistics file, then the exact
    ``solve --space single,unrestricted`` on it (one process, one load,
    both targets files). The same work is also timed as the other flows a
    user may run: with ``--jobs 2`` (the floor's ``bmm`` uses both cores
    too), and as one command, ``solve --cache CACHE`` on a cache with no
    statistics file beside it (the process reduces, then solves).

Reported: every stage, and (c) / (b) for every flow (the targets files of
all flows are checked bitwise equal). The answer is checked: the
statistics ``reduce`` wrote equal, bit for bit, an independent fixed-order
recomputation (``solvers.rowsum``, element-wise) on a seeded sample of
images, and the floor's own Grams of the first slab; ``verify`` passes on
both targets files; with ``--reference`` (a statistics file of the same
cache made by an earlier version) the Grams are bitwise equal to it and the
largest change of the text dots is reported. A failed check prints one line
and exits with status 1, writing no results.

    python -m benchmarks.floor --cache paper-test.h5 --out-dir floor \\
        --reference paper-test.stats.h5

Writes ``benchmarks/results/floor-<cache stem>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shlex
import subprocess
import sys
import time

import numpy as np

from benchmarks._common import load_average, machine, warm_file, write_results


class AnswerMismatch(RuntimeError):
    """The benchmark's answer is wrong (one line)."""


def _slabs(n, slab):
    return [(r, min(n, r + slab)) for r in range(0, n, slab)]


def read_only(path, slab) -> dict:
    """(a): plain h5py reads of the two feature datasets in slabs."""
    import h5py

    t0 = time.perf_counter()
    nbytes = 0
    with h5py.File(path, "r") as f:
        raw, ex = f["candidates/raw"], f["candidates/experts"]
        for r0, r1 in _slabs(raw.shape[0], slab):
            a, b = raw[r0:r1], ex[r0:r1]
            nbytes += a.nbytes + b.nbytes
    dt = time.perf_counter() - t0
    return {"seconds": dt, "gb": nbytes / 1e9, "gb_per_s": nbytes / 1e9 / dt}


def floor(path, slab, *, backend) -> dict:
    """(b): (a) + float64 slab + the Gram products of every candidate (``torch.bmm`` or numpy ``matmul``)."""
    import h5py
    import torch

    t_read = t_conv = t_gram = 0.0
    first = None
    with h5py.File(path, "r") as f:
        raw, ex = f["candidates/raw"], f["candidates/experts"]
        n, D = raw.shape
        k1 = ex.shape[1] + 1
        buf = np.empty((min(slab, n), k1, D))
        t_all = time.perf_counter()
        for r0, r1 in _slabs(n, slab):
            t0 = time.perf_counter()
            a, b = raw[r0:r1], ex[r0:r1]
            t1 = time.perf_counter()
            v = buf[:r1 - r0]
            v[:, 0] = a
            v[:, 1:] = b
            t2 = time.perf_counter()
            if backend == "torch.bmm":
                tv = torch.from_numpy(v)
                g = torch.bmm(tv, tv.transpose(1, 2)).numpy()
            else:
                g = np.matmul(v, v.transpose(0, 2, 1))
            t3 = time.perf_counter()
            t_read, t_conv, t_gram = t_read + t1 - t0, t_conv + t2 - t1, t_gram + t3 - t2
            if first is None:
                first = g.copy()
        total = time.perf_counter() - t_all
    return {"seconds": total, "read_s": t_read, "float64_s": t_conv, "gram_s": t_gram, "backend": backend,
            "threads": torch.get_num_threads(), "_first": first}


def _cli(args, env) -> tuple[float, subprocess.CompletedProcess]:
    cmd = [sys.executable, "-m", "qmsr_oracle.cli", *args]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise AnswerMismatch(f"`{shlex.join(['qmsr-oracle', *args])}` exited {proc.returncode}: "
                             f"{proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ''}")
    return dt, proc


def _solve_cli(args, env, out) -> float:
    """Run one exact ``solve`` of both spaces; its timings and answers into ``out``; returns its seconds."""
    dt, proc = _cli(args, env)
    res = json.loads(proc.stdout)
    out["solve_shared_timings"] = res.get("timings", {})
    for run in res["runs"]:
        space = run["space"]
        out[f"solve_{space}_timings"] = run.get("timings", {})
        out[f"solve_{space}_status"] = run.get("status")
        out[f"solve_{space}_bound@10"] = run.get("bound@10")
        if run.get("status") != "optimal":
            raise AnswerMismatch(f"floor: the exact solve of {space} is {run.get('status')!r}, not optimal")
    out["commands"].append(shlex.join(["qmsr-oracle", *args]))
    return dt


def user_run(cache, out_dir, env, *, jobs: int = 1) -> dict:
    """(c): reduce, then the exact solve of both spaces in one process (one statistics load), each a CLI process."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = out_dir / f"{cache.stem}.stats.h5"
    out = {"commands": [], "jobs": jobs, "flow": "reduce, then solve"}
    extra = ["--jobs", str(jobs)] if jobs > 1 else []
    args = ["reduce", "--cache", str(cache), "--out", str(stats), "--quiet", *extra]
    out["reduce_s"], _ = _cli(args, env)
    out["commands"].append(shlex.join(["qmsr-oracle", *args]))
    args = ["solve", "--cache", str(stats), "--space", "single,unrestricted", "--out", str(out_dir),
            "--json", "--quiet", *extra]
    out["solve_s"] = _solve_cli(args, env, out)
    out["seconds"] = out["reduce_s"] + out["solve_s"]
    out["stats"] = str(stats)
    out["targets"] = str(out_dir)
    return out


def one_command_run(cache, out_dir, env, *, jobs: int = 1) -> dict:
    """(c'): the exact solve of both spaces straight from the cache: one process reduces and solves.

    The cache is linked into ``out_dir`` so that no statistics file sits
    beside it (one there would be read instead): the first run on a new
    cache, as a user makes it.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    link = out_dir / cache.name
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(cache)
    if (out_dir / f"{cache.stem}.stats.h5").exists():
        (out_dir / f"{cache.stem}.stats.h5").unlink()
    out = {"commands": [], "jobs": jobs, "flow": "solve from the cache"}
    extra = ["--jobs", str(jobs)] if jobs > 1 else []
    args = ["solve", "--cache", str(link), "--space", "single,unrestricted", "--out", str(out_dir),
            "--json", "--quiet", *extra]
    out["seconds"] = out["solve_s"] = _solve_cli(args, env, out)
    out["targets"] = str(out_dir)
    return out


def same_targets(dirs) -> bool:
    """Whether the targets files of both spaces hold the same datasets, bit for bit, in every folder."""
    from benchmarks.solve_identity import compare_files

    for space in ("single", "unrestricted"):
        first = pathlib.Path(dirs[0]) / f"targets-{space}.h5"
        for d in dirs[1:]:
            diff = compare_files(first, pathlib.Path(d) / f"targets-{space}.h5", attrs=False)
            if diff:
                raise AnswerMismatch(f"floor: targets-{space}.h5 in {d} differs from the one in {dirs[0]} "
                                     f"({', '.join(diff[:3])})")
    return True


def check_statistics(cache, stats_path, *, n_images, seed, first_gram, reference=None) -> dict:
    """The statistics file against an element-wise fixed-order recomputation on a seeded sample of images."""
    from qmsr_oracle.stats import read_stats
    from qmsr_oracle.cache import open_cache
    from solvers.rowsum import row_dots

    st = read_stats(stats_path)
    checked = {"images": 0, "candidates": 0, "pairs": 0}
    with open_cache(cache) as c:
        rng = np.random.default_rng(seed)
        images = np.sort(rng.choice(c.n_images, size=min(n_images, c.n_images), replace=False))
        by_image = {}
        for s in range(c.n_samples):
            by_image.setdefault(int(c.sample_image[s]), []).append(s)
        for img in images:
            c0, c1 = int(c.candidate_offsets[img]), int(c.candidate_offsets[img + 1])
            raw, ex = c.read_candidates(c0, c1, dtype=None)
            v = np.concatenate([raw[:, None], ex], axis=1).astype(np.float64)
            g = row_dots(v[:, :, None], v[:, None])
            norm = np.sqrt(np.diagonal(g, axis1=1, axis2=2))
            g = g / (norm[:, :, None] * norm[:, None, :])
            if g.tobytes() != st.gram[c0:c1].tobytes():
                raise AnswerMismatch(f"floor: the Gram of image {img} differs from the fixed-order recomputation")
            for s in by_image.get(int(img), []):
                t = c.read_text(np.array([c.sample_query[s]])).astype(np.float64)[0]
                a = row_dots(v, t[None, None]) / (norm * np.sqrt(row_dots(t, t)))
                if a.tobytes() != st.a[c.iou_offsets[s]:c.iou_offsets[s + 1]].tobytes():
                    raise AnswerMismatch(f"floor: the text dots of sample {s} differ from the fixed-order recomputation")
                checked["pairs"] += a.shape[0]
            checked["images"] += 1
            checked["candidates"] += c1 - c0
    # the floor's own products (first slab), normalised as reduce does: the same bits (both are exact)
    n0 = first_gram.shape[0]
    norm = np.sqrt(np.diagonal(first_gram, axis1=1, axis2=2))
    g0 = first_gram / (norm[:, :, None] * norm[:, None, :])
    checked["floor_slab_bitwise_equal"] = bool(g0.tobytes() == st.gram[:n0].tobytes())
    if not checked["floor_slab_bitwise_equal"]:
        raise AnswerMismatch("floor: the floor's Grams of the first slab differ from the statistics' bits")
    if reference is not None:
        ref = read_stats(reference)
        if ref.gram.tobytes() != st.gram.tobytes():
            raise AnswerMismatch(f"floor: the Grams differ from the reference statistics {reference}")
        d = np.abs(ref.a - st.a)
        checked.update(reference=str(reference), gram_bitwise_equal_to_reference=True,
                       a_max_abs_diff_to_reference=float(d.max()), a_share_changed=float((d > 0).mean()))
    return checked


def check_targets(cache, out_dir, env) -> dict:
    """``verify`` on both targets files (exit status 0)."""
    res = {}
    for space in ("single", "unrestricted"):
        t = out_dir / f"targets-{space}.h5"
        dt, proc = _cli(["verify", "--cache", str(cache), "--targets", str(t), "--json", "--quiet"], env)
        res[space] = {"ok": True, "seconds": dt}
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True, help="v1 feature cache (e.g. paper-test.h5, from `qmsr-oracle synth --preset paper-test`)")
    p.add_argument("--out-dir", default=None, help="where the statistics and targets go (default: beside the cache, "
                                                   "in a folder floor/)")
    p.add_argument("--slab", type=int, default=4096, help="rows per read in (a) and (b) (default: %(default)s)")
    p.add_argument("--check-images", type=int, default=24, help="images recomputed element-wise (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the checked images (default: %(default)s)")
    p.add_argument("--reference", default=None, help="statistics file of the same cache from an earlier version")
    p.add_argument("--name", default=None, help="results name (default: floor-<cache stem>)")
    args = p.parse_args(argv)
    cache = pathlib.Path(args.cache).resolve()
    out_dir = pathlib.Path(args.out_dir) if args.out_dir else cache.parent / "floor"
    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(pathlib.Path(__file__).resolve().parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    command = shlex.join(["python", "-m", "benchmarks.floor", *(argv if argv is not None else sys.argv[1:])])
    load_before = load_average()
    warm_s = warm_file(cache)
    try:
        a = read_only(cache, args.slab)
        b = floor(cache, args.slab, backend="torch.bmm")
        b_np = floor(cache, args.slab, backend="numpy.matmul")
        c = user_run(cache, out_dir, env)
        variants = {"two commands, 1 job": c,
                    "two commands, --jobs 2": user_run(cache, out_dir / "jobs2", env, jobs=2),
                    "one command, 1 job": one_command_run(cache, out_dir / "one", env),
                    "one command, --jobs 2": one_command_run(cache, out_dir / "one-jobs2", env, jobs=2)}
        checks_same = same_targets([v["targets"] for v in variants.values()])
        checks = check_statistics(cache, c["stats"], n_images=args.check_images, seed=args.seed,
                                  first_gram=b.pop("_first"), reference=args.reference)
        b_np.pop("_first")
        checks["verify"] = check_targets(cache, out_dir, env)
        checks["targets_bitwise_equal_across_variants"] = checks_same
    except AnswerMismatch as exc:
        print(str(exc), file=sys.stderr)
        return 1
    load_after = load_average()
    ratio = c["seconds"] / b["seconds"]
    report = {"cache": str(cache), "command": command, "machine": machine(), "load_average_before": load_before,
              "load_average_after": load_after, "warm_read_s": warm_s, "slab": args.slab,
              "a_read": a, "b_floor": b, "b_floor_numpy": b_np, "c_user": c, "ratio_c_over_b": ratio,
              "ratio_reduce_over_b": c["reduce_s"] / b["seconds"], "checks": checks,
              "variants": {name: {**v, "ratio_over_b": v["seconds"] / b["seconds"]} for name, v in variants.items()}}
    best = min(variants, key=lambda name: variants[name]["seconds"])
    lines = [f"# Floor of `reduce` + exact `solve` on {cache.name}", "",
             f"`{command}`", "", f"{machine()}; load average {load_before} before, {load_after} after.", "",
             "| stage | seconds | detail |", "|---|---:|---|",
             f"| (a) read raw + experts (h5py, slabs of {args.slab}) | {a['seconds']:.2f} | {a['gb']:.2f} GB, "
             f"{a['gb_per_s']:.2f} GB/s |",
             f"| (b) floor: (a) + float64 slab + `torch.bmm` Grams | {b['seconds']:.2f} | read {b['read_s']:.2f}, "
             f"float64 {b['float64_s']:.2f}, bmm {b['gram_s']:.2f} ({b['threads']} threads) |",
             f"| (b') the same with numpy `matmul` | {b_np['seconds']:.2f} | read {b_np['read_s']:.2f}, "
             f"float64 {b_np['float64_s']:.2f}, matmul {b_np['gram_s']:.2f} |",
             f"| (c) `reduce` (whole process) | {c['reduce_s']:.2f} | |",
             f"| (c) `solve --space single,unrestricted` (whole process) | {c['solve_s']:.2f} | "
             f"{_stages(c['solve_shared_timings'])}; single: {_stages(c['solve_single_timings'])}; "
             f"unrestricted: {_stages(c['solve_unrestricted_timings'])} |",
             f"| **(c) total** | **{c['seconds']:.2f}** | |", "",
             f"**(c) / (b) = {ratio:.2f}**; `reduce` alone / (b) = {c['reduce_s'] / b['seconds']:.2f}.", "",
             "Commands of (c):", "", *[f"    {cmd}" for cmd in c["commands"]], "",
             "The same work as users run it, every flow a whole process per command (start-up included):", "",
             "| flow | seconds | / (b) | detail |", "|---|---:|---:|---|",
             *[f"| {name} | {v['seconds']:.2f} | {v['seconds'] / b['seconds']:.2f} | "
               + (f"reduce {v['reduce_s']:.2f}, solve {v['solve_s']:.2f}; " if "reduce_s" in v else "")
               + f"{_stages(v['solve_shared_timings'])} |" for name, v in variants.items()], "",
             f"Best: {best}, **{variants[best]['seconds'] / b['seconds']:.2f}x the floor**. Its commands:", "",
             *[f"    {cmd}" for cmd in variants[best]["commands"]], "",
             f"Checked: the statistics equal an element-wise fixed-order recomputation bit for bit on "
             f"{checks['images']} seeded images ({checks['candidates']} candidates, {checks['pairs']} pairs); "
             f"the floor's normalised Grams of the first slab equal the statistics' bits; `verify` passes on both "
             f"targets files; the targets files of every flow are bitwise equal."]
    if "reference" in checks:
        lines += ["", f"Against {checks['reference']} (an earlier version's statistics): Grams bitwise equal; text "
                      f"dots changed by at most {checks['a_max_abs_diff_to_reference']:.1e} "
                      f"({100 * checks['a_share_changed']:.1f} % of the values moved by an ulp or so)."]
    js, md = write_results(args.name or f"floor-{cache.stem}", report, lines)
    print("\n".join(lines))
    print(f"\nwrote {js} and {md}", file=sys.stderr)
    return 0


def _stages(timings: dict) -> str:
    keys = [k for k in ("load", "read", "reduce", "gather", "intervals", "search", "realise", "evaluate", "write")
            if k in timings]
    return ", ".join(f"{k} {timings[k]:.2f}" for k in keys)


if __name__ == "__main__":
    raise SystemExit(main())
