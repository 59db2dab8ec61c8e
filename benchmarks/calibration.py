"""Calibration of the synthetic benchmark against the paper's Tables 1 and 4.

For each seed of a preset (or each given cache) this prints, on the chosen
split (default ``test``):

* the Table 1 rows: Raw, each fixed expert (``E_e`` alone) and Uniform-9 (mean
  of the nine unit expert features, no Raw), with N@5, N@10, Top1, R@1, R@3
  and the relative N@10 difference to Raw;
* the exact-oracle rows of Table 4: Raw + single expert (``single``), Raw +
  all experts (``unrestricted``) and the single-expert gain coverage
  ``(single - raw) / (unrestricted - raw)``; the certified optimum (mean
  bound) and the NDCG@10 of the realised weights, which must agree;
* generation, reduction and oracle timings, and the file size when a cache
  is written (``--out``);

then checks the calibration contracts of ``qmsr_oracle.synth``: Raw N@10 in
[0.44, 0.49]; every fixed expert below Raw, the best within 3 %; Uniform
within 1 % of Raw; unrestricted oracle in [0.75, 0.90]; coverage >= 95 %.
The exit status is 1 when a check fails.

With ``--router`` (generated caches written with ``--out``; the preset needs
train and val samples, e.g. ``medium``) it also trains the default mask
router and the image-query shared router (``qmsr-oracle train`` defaults,
exact single-expert targets of the train split, seed 0) and checks the
routing bands of generator version 2 (paper Table 1: the mask router takes
39 % of the oracle's gain over Raw, the shared one 9 %): the mask router's
share of the exact unrestricted oracle's gain in [0.30, 0.50], the shared
router's at most half of it.

The printed report, with the command and the load average at the start and
the end, is also written to ``benchmarks/results/calibration-PRESET.md``
(with ``--preset``; ``--results NAME`` writes ``NAME.md`` instead, and is
needed to write one with ``--cache``).

Examples::

    python benchmarks/calibration.py --preset small --seeds 0 1 2
    python benchmarks/calibration.py --preset paper-test --out caches
    python benchmarks/calibration.py --cache my-cache.h5
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import pathlib
import platform
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from qmsr_oracle import load_stats, parse_space, solve_space, synth  # noqa: E402
from qmsr_oracle.execution import Execution  # noqa: E402

METRICS = ("ndcg@5", "ndcg@10", "top1_iou", "recall@1", "recall@3")
HEADER = ("N@5", "N@10", "Top1", "R@1", "R@3")
RAW_RANGE = (0.44, 0.49)
BEST_WITHIN = 0.03
UNIFORM_WITHIN = 0.01
ORACLE_RANGE = (0.75, 0.90)
MIN_COVERAGE = 0.95
ROUTER_SHARE = (0.30, 0.50)
SHARED_AT_MOST = 0.5        # the shared router's share at most this fraction of the mask router's


def table1(stats, split):
    """Rows (name, metrics dict) of Raw, the fixed experts and Uniform on `split`."""
    rows = []
    for name in ["raw"] + [f"fixed:{e}" for e in stats.experts] + ["uniform"]:
        run = solve_space(stats, parse_space(name, stats.experts), split=split)
        rows.append((name, run.summary.metrics))
    return rows


def oracle_rows(stats, split, n_jobs):
    """Exact oracle of the single-expert and unrestricted spaces: (name, bound, realised, seconds)."""
    out = []
    for name in ("single", "unrestricted"):
        t0 = time.perf_counter()
        run = solve_space(stats, parse_space(name, stats.experts), solver="exact", split=split, execution=Execution(jobs=n_jobs))
        out.append((name, run.mean_bound, run.summary.metrics["ndcg@10"], time.perf_counter() - t0, run.status))
    return out


def describe(stats, split) -> str:
    rows = stats.select(split)
    cand = np.diff(stats.candidate_offsets)[np.unique(stats.sample_image[rows])]
    pairs, _ = stats.pairs_of(rows)
    g = stats.gram[stats.pair_candidate[pairs]]
    a0 = stats.a[pairs, 0]
    return (f"{rows.size} samples, {cand.size} images, candidates per image mean {cand.mean():.2f} "
            f"(min {cand.min()}, max {cand.max()}); cos(Raw, expert) median {np.median(g[:, 0, 1:]):.3f} "
            f"[5%: {np.percentile(g[:, 0, 1:], 5):.3f}, 95%: {np.percentile(g[:, 0, 1:], 95):.3f}]; "
            f"text cos of Raw 5/50/95%: {np.percentile(a0, 5):.3f} / {np.median(a0):.3f} / "
            f"{np.percentile(a0, 95):.3f}")


def train_routers(path, stats, timings, *, quiet):
    """Default mask and shared routers on `path`'s train split; their test evaluations by variant."""
    import torch

    from qmsr_oracle.oracle import distillation_targets
    from qmsr_oracle.router import TrainConfig, evaluate_router, train_router
    from qmsr_oracle.targets import write_targets

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    targets = write_targets(distillation_targets(stats, space="single", split="train"),
                            path.with_name(path.stem + ".targets-train.h5"))
    timings["train targets"] = time.perf_counter() - t0
    out = {}
    for variant in ("mask", "shared"):
        t0 = time.perf_counter()
        res = train_router(path, targets, config=TrainConfig(variant=variant), log=None, progress=not quiet)
        timings[f"train {variant}"] = time.perf_counter() - t0
        out[variant] = evaluate_router(path, res.router, split="test")
    return out


def router_checks(routers, timings) -> list:
    print(f"   {'router (test split)':<26}{'N@10':>8}{'- Raw':>9}{'(SE)':>8}{'gain share':>12}")
    for variant, ev in routers.items():
        d = ev.paired["router-raw"]
        print(f"   {variant:<26}{ev.rows['router']['ndcg@10']:8.4f}{d['mean']:+9.4f}{d['se']:8.4f}"
              f"{100 * ev.oracle_gain_share:11.1f}%   (tau_rho {ev.tau_rho:g}, kept at Raw {100 * ev.raw_share:.1f}%)")
    mask, shared = routers["mask"].oracle_gain_share, routers["shared"].oracle_gain_share
    return [(f"mask router's share of the oracle's gain {100 * mask:.1f}% in "
             f"[{100 * ROUTER_SHARE[0]:.0f}%, {100 * ROUTER_SHARE[1]:.0f}%]", ROUTER_SHARE[0] <= mask <= ROUTER_SHARE[1]),
            (f"shared router's share {100 * shared:.1f}% at most {SHARED_AT_MOST:g} x the mask router's",
             shared <= SHARED_AT_MOST * mask)]


def report(label, stats, split, *, oracle, n_jobs, timings, routers=None) -> list[str]:
    """Print the tables of one cache; returns the failed checks."""
    print(f"\n== {label} ({split} split)")
    print("   " + describe(stats, split))
    t0 = time.perf_counter()
    rows = table1(stats, split)
    timings["table 1"] = time.perf_counter() - t0
    raw = rows[0][1]["ndcg@10"]
    print(f"   {'method':<26}" + "".join(f"{h:>8}" for h in HEADER) + f"{'vs Raw':>9}")
    for name, m in rows:
        rel = 100.0 * (m["ndcg@10"] / raw - 1.0)
        print(f"   {name:<26}" + "".join(f"{m[k]:8.4f}" for k in METRICS) + f"{rel:+8.2f}%")
    failed = []
    experts = [m["ndcg@10"] for name, m in rows[1:-1]]
    best = int(np.argmax(experts))
    uniform = rows[-1][1]["ndcg@10"]
    checks = [
        (f"Raw N@10 {raw:.4f} in [{RAW_RANGE[0]}, {RAW_RANGE[1]}]", RAW_RANGE[0] <= raw <= RAW_RANGE[1]),
        (f"every fixed expert below Raw (best {stats.experts[best]} {experts[best]:.4f})",
         max(experts) < raw),
        (f"best fixed expert within {100 * BEST_WITHIN:.0f}% of Raw ({100 * (experts[best] / raw - 1):+.2f}%)",
         experts[best] >= (1.0 - BEST_WITHIN) * raw),
        (f"Uniform within {100 * UNIFORM_WITHIN:.0f}% of Raw ({100 * (uniform / raw - 1):+.2f}%)",
         abs(uniform / raw - 1.0) <= UNIFORM_WITHIN),
    ]
    if oracle:
        t0 = time.perf_counter()
        orc = oracle_rows(stats, split, n_jobs)
        timings["oracle"] = time.perf_counter() - t0
        (_, single, single_real, t_single, st_s), (_, unres, unres_real, t_unres, st_u) = orc
        coverage = (single - raw) / (unres - raw)
        gap = max(abs(single - single_real), abs(unres - unres_real))
        print(f"   {'Raw':<26}{raw:8.4f}")
        print(f"   {'Raw + single expert':<26}{single:8.4f}   realised {single_real:.4f}  ({t_single:.1f} s, {st_s})")
        print(f"   {'Raw + 9 experts':<26}{unres:8.4f}   realised {unres_real:.4f}  ({t_unres:.1f} s, {st_u})")
        print(f"   gain coverage {100 * coverage:.1f}%")
        checks += [
            (f"unrestricted oracle {unres:.4f} in [{ORACLE_RANGE[0]}, {ORACLE_RANGE[1]}]",
             ORACLE_RANGE[0] <= unres <= ORACLE_RANGE[1]),
            (f"single-expert gain coverage {100 * coverage:.1f}% >= {100 * MIN_COVERAGE:.0f}%",
             coverage >= MIN_COVERAGE),
            (f"realised weights reach the certified optimum (|diff| {gap:.1e})", gap < 1e-9),
        ]
    if routers:
        checks += router_checks(routers, timings)
    print("   timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    for text, ok in checks:
        print(f"   [{'ok' if ok else 'FAIL'}] {text}")
        if not ok:
            failed.append(f"{label}: {text}")
    return failed


class _Tee(io.TextIOBase):
    """Write to several text streams at once (the terminal and the results file's buffer)."""

    def __init__(self, *streams):
        self.streams = streams

    def write(self, text):
        for st in self.streams:
            st.write(text)
        return len(text)

    def flush(self):
        for st in self.streams:
            st.flush()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = _parser()
    args = p.parse_args(argv)
    name = args.results or (None if args.cache else f"calibration-{args.preset}")
    buf = io.StringIO()
    with contextlib.redirect_stdout(_Tee(sys.stdout, buf)):
        print("command: `python benchmarks/calibration.py " + " ".join(argv) + "`")
        print(f"load average (1, 5, 15 min) at the start {[round(x, 2) for x in os.getloadavg()]}")
        status = _run(args)
        print(f"load average (1, 5, 15 min) at the end {[round(x, 2) for x in os.getloadavg()]} (the machine's "
              f"cores are shared with other work: times are noisier than on an idle machine)")
    if name:
        out = pathlib.Path(__file__).resolve().parent / "results" / f"{name}.md"
        out.parent.mkdir(exist_ok=True)
        out.write_text("```\n" + buf.getvalue().rstrip("\n") + "\n```\n")
        print(f"written: {out}", file=sys.stderr)
    return status


def _parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="small", choices=sorted(synth.PRESETS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--split-mode", default="random", choices=synth.SPLIT_MODES)
    p.add_argument("--cache", nargs="+", help="evaluate these v1 caches instead of generating")
    p.add_argument("--out", help="write each generated cache into this folder (timed) and reduce it from disk; "
                                 "default: generate in memory")
    p.add_argument("--split", default="test", choices=["test", "train", "val", "all"])
    p.add_argument("--no-oracle", action="store_true", help="skip the exact-oracle rows")
    p.add_argument("--generator-version", type=int, default=synth.GENERATOR_VERSION,
                   choices=list(synth.GENERATOR_VERSIONS), help="latent model version of the generated caches")
    p.add_argument("--router", action="store_true",
                   help="also train the default mask and shared routers (needs --out) and check the routing bands")
    p.add_argument("--n-jobs", type=int, default=1)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--results", help="write the report to benchmarks/results/RESULTS.md "
                                     "(default with --preset: calibration-PRESET)")
    return p


def _run(args) -> int:
    print(f"machine: {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__}; generator v{args.generator_version}")
    if args.router and not args.out:
        raise SystemExit("error: `--router` trains from the feature file: give `--out FOLDER`")
    failed = []
    if args.cache:
        for path in args.cache:
            t0 = time.perf_counter()
            stats = load_stats(path, progress=not args.quiet)
            failed += report(path, stats, args.split, oracle=not args.no_oracle, n_jobs=args.n_jobs,
                             timings={"reduce": time.perf_counter() - t0})
    else:
        for seed in args.seeds:
            label = f"{args.preset} seed {seed} ({args.split_mode})"
            timings = {}
            t0 = time.perf_counter()
            if args.out:
                folder = pathlib.Path(args.out)
                folder.mkdir(parents=True, exist_ok=True)
                path = synth.generate(args.preset, seed=seed, split_mode=args.split_mode,
                                      out=folder / f"{args.preset}-seed{seed}-{args.split_mode}"
                                                   f"-v{args.generator_version}.h5",
                                      progress=not args.quiet, generator_version=args.generator_version)
                timings["generate"] = time.perf_counter() - t0
                label += f", {path} {path.stat().st_size / 2 ** 30:.2f} GiB"
                t0 = time.perf_counter()
                stats = load_stats(path, progress=not args.quiet)
                timings["reduce"] = time.perf_counter() - t0
            else:
                splits = None if args.split == "all" else (args.split,)
                stats = synth.synth_stats(args.preset, seed=seed, split_mode=args.split_mode, splits=splits,
                                          progress=not args.quiet, generator_version=args.generator_version)
                timings["generate + reduce in memory"] = time.perf_counter() - t0
            routers = train_routers(path, stats, timings, quiet=args.quiet) if args.router else None
            failed += report(label, stats, args.split, oracle=not args.no_oracle, n_jobs=args.n_jobs,
                             timings=timings, routers=routers)
    print("\nall checks passed" if not failed else "\nFAILED:\n  " + "\n  ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
