"""The surrogate's defaults (issue 20): option sets against the exact optimum over several worlds.

Worlds: ``wide-*`` (:func:`benchmarks.surrogate_worlds.wide_world`: experts
far from Raw, wide score intervals; ``wide-neg`` with mostly negative text
cosines, other seeds), the ``stress`` preset's latent model and the
calibrated one (:mod:`qmsr_oracle.synth`, D = 256), the paper's regime
(:func:`wide_world` with the features' cosines 0.9-0.97) and, with
``--paper-cache``, a seeded subsample of ``paper-test``'s statistics. For
each world, space (single, unrestricted) and option set: the surrogate's
mean NDCG@10 as a fraction of the exact optimum's mean (the exact oracle's
bound, over the scored samples; every sample certified or bounded, the
surrogate never above the bound: checked) and its seconds (one process,
option sets in a fixed order after a warm-up; other work may share the
machine, the load average is recorded). No exact information enters the
surrogate.

    python -m benchmarks.surrogate_study --paper-cache /tmp/qsur/paper-test.stats.h5 [--samples 60]
        [--paper-samples 256]

Writes ``docs/results/surrogate_study.json`` and ``docs/results/surrogate.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shlex
import sys
import time

import numpy as np

from benchmarks._common import machine
from benchmarks.surrogate_worlds import wide_world
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space
from solvers.surrogate import SURROGATE_PRESETS

OUT = pathlib.Path(__file__).resolve().parent.parent / "docs" / "results"
#: The speed of the defaults against the paper preset (``benchmarks/surrogate_speed.py``), quoted in the page.
SPEED = pathlib.Path(__file__).resolve().parent / "results" / "surrogate_defaults_speed.json"
BOUND_SLACK = 1e-12

#: (label, options): the presets, then the paper's method with one change each, then cheap restart mixes.
SETS = [
    ("paper", {}),
    ("default", None),
    ("paper + restarts 4", dict(restarts=4)),
    ("paper + vertex starts", dict(vertex_starts=True)),
    ("paper + gamma 50 -> 1000", dict(gamma=50.0, gamma_final=1000.0)),
    ("paper + gamma 50", dict(gamma=50.0)),
    ("paper + lr 0.5", dict(lr=0.5)),
    ("paper + max-iter 300", dict(max_iter=300)),
    ("restarts 1, max-iter 50", dict(restarts=1, max_iter=50)),
    ("restarts 2, max-iter 50", dict(restarts=2, max_iter=50)),
    ("restarts 3, max-iter 40", dict(restarts=3, max_iter=40)),
]


def _options(label, change):
    base = SURROGATE_PRESETS["default" if change is None else "paper"].as_dict()
    base.pop("track_loss")
    return {**base, **(change or {})}


def worlds(args):
    from qmsr_oracle.synth.generator import synth_stats
    from qmsr_oracle.synth.presets import STRESS_MODEL, Cell, Preset

    n = args.samples
    cells = (Cell("test", "COU", n // 3, 0), Cell("test", "UIIS10K", n - 2 * (n // 3), 0),
             Cell("test", "USIS10K", n // 3, 0))
    out = [
        ("wide-a (r 0.3-0.7, seed 2)", lambda: wide_world(n, seed=2, r=(0.3, 0.7), signal=0.04, spread=0.08)),
        ("wide-b (r 0.2-0.6, seed 5)", lambda: wide_world(n, seed=5, r=(0.2, 0.6), signal=0.04, spread=0.08)),
        ("wide-neg (r 0.05-0.4, text -0.2, seed 1)",
         lambda: wide_world(n, seed=1, r=(0.05, 0.4), signal=0.05, spread=0.1, text_bias=-0.2)),
        ("paper-like (r 0.9-0.97, seed 3)", lambda: wide_world(n, seed=3, r=(0.9, 0.97), signal=0.08, spread=0.04)),
        ("synth stress model (seed 4)", lambda: synth_stats(Preset("s", 256, "float32", cells, model=STRESS_MODEL),
                                                             seed=4)),
        ("synth calibrated model (seed 4)", lambda: synth_stats(Preset("c", 256, "float32", cells), seed=4)),
    ]
    if args.paper_cache:
        def paper():
            from qmsr_oracle.stats import load_stats
            st = load_stats(args.paper_cache, split="test")
            rows = np.sort(np.random.default_rng(0).choice(st.select("test"), size=args.paper_samples, replace=False))
            return st, rows
        out.append((f"paper-test ({args.paper_samples} seeded samples)", paper))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=60, help="samples of each built world")
    p.add_argument("--paper-cache", help="statistics of paper-test (e.g. from `qmsr-oracle reduce`)")
    p.add_argument("--paper-samples", type=int, default=256)
    p.add_argument("--paper-skip", default="paper + vertex starts,paper + restarts 4,paper + max-iter 300",
                   help="comma-separated option sets not run on paper-test (the costly ones; shown as —)")
    p.add_argument("--out", default=str(OUT))
    p.add_argument("--markdown-only", action="store_true",
                   help="rebuild surrogate.md from the surrogate_study.json in --out (and the speed results)")
    args = p.parse_args(argv)
    if args.markdown_only:
        out = pathlib.Path(args.out)
        (out / "surrogate.md").write_text(markdown(json.loads((out / "surrogate_study.json").read_text())))
        return
    command = "python -m benchmarks.surrogate_study " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    load_before = os.getloadavg()
    rows_out = []
    warmed = False
    for wname, make in worlds(args):
        got = make()
        stats, samples = got if isinstance(got, tuple) else (got, None)
        split = "test"
        for sp in ("single", "unrestricted"):
            space = parse_space(sp, stats.experts)
            if not warmed:
                solve_space(stats, space, solver="surrogate", split=split, samples=None if samples is None
                            else samples[:16], max_iter=3)
                warmed = True
            t0 = time.perf_counter()
            ex = solve_space(stats, space, split=split, samples=samples)
            t_ex = time.perf_counter() - t0
            ok = np.isfinite(ex.bound)
            exact = float(np.mean(ex.bound[ok]))
            for label, change in SETS:
                if samples is not None and label in args.paper_skip.split(","):
                    continue
                opts = _options(label, change)
                t0 = time.perf_counter()
                su = solve_space(stats, space, solver="surrogate", split=split, samples=samples, rng=0, **opts)
                secs = time.perf_counter() - t0
                excess = float(np.max(su.ndcg[ok] - ex.bound[ok], initial=0.0))
                if excess > BOUND_SLACK:
                    raise SystemExit(f"{wname} {sp} {label}: surrogate above the exact bound by {excess:.3g}")
                r = {"world": wname, "space": sp, "setting": label, "options": opts,
                     "ratio": float(np.mean(su.ndcg[ok])) / exact, "seconds": secs, "exact": exact,
                     "exact_seconds": t_ex, "n_scored": int(ok.sum()), "n_certified": int(ex.n_certified)}
                rows_out.append(r)
                print(f"{wname:45s} {sp:12s} {label:28s} {r['ratio']:.4f} {secs:7.1f} s", flush=True)
        _write(args, command, load_before, rows_out)  # after every world: a partial run leaves its worlds


def _write(args, command, load_before, rows_out):
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = {"command": command, "machine": machine(), "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(),
            "presets": {k: v.as_dict() for k, v in SURROGATE_PRESETS.items()}, "rows": rows_out}
    (out / "surrogate_study.json").write_text(json.dumps(data, indent=1) + "\n")
    (out / "surrogate.md").write_text(markdown(data))


def markdown(data) -> str:
    rows = data["rows"]
    worlds = list(dict.fromkeys(r["world"] for r in rows))
    sets = list(dict.fromkeys(r["setting"] for r in rows))
    cell = {(r["world"], r["space"], r["setting"]): r for r in rows}
    d, pp = data["presets"]["default"], data["presets"]["paper"]
    lines = ["# The surrogate's defaults: a study over worlds (issue 20)", "",
             "Regenerate (this page and `surrogate_study.json` beside it):", "", "```", data["command"], "```", "",
             f"Machine: {data['machine']}; load average {data['loadavg_before'][0]:.1f} before, "
             f"{data['loadavg_after'][0]:.1f} after, on {os.cpu_count()} cores shared with other work "
             "(seconds are indicative; the speed gate is `benchmarks/surrogate_speed.py`).", "",
             f"`default`: restarts {d['restarts']}, max-iter {d['max_iter']}, gamma {d['gamma']:g}, lr {d['lr']:g}; "
             f"`paper` (`--surrogate paper`, the defaults before issue 20): restarts {pp['restarts']}, "
             f"max-iter {pp['max_iter']}, gamma {pp['gamma']:g}, lr {pp['lr']:g}. Each other row is the paper's "
             "method with the change it names, or a restart mix. Cells: mean NDCG@10 of the surrogate as a fraction "
             "of the exact optimum's mean (single / unrestricted), then seconds (single + unrestricted).", ""]
    lines += ["| setting | " + " | ".join(worlds) + " |", "|---|" + "---|" * len(worlds)]
    for s in sets:
        cells = []
        for w in worlds:
            a, b = cell.get((w, "single", s)), cell.get((w, "unrestricted", s))
            if a is None or b is None:
                cells.append("—")
                continue
            mark = "**" if min(a["ratio"], b["ratio"]) < 0.95 else ""
            cells.append(f"{mark}{a['ratio']:.3f} / {b['ratio']:.3f}{mark} ({a['seconds'] + b['seconds']:.1f} s)")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += ["", "Bold: below 0.95 of the exact optimum in a space. —: not run there (`--paper-skip`: the costly sets on paper-test).", ""]
    worst = {s: min(min(cell[(w, sp, s)]["ratio"] for sp in ("single", "unrestricted")) for w in worlds
                    if (w, "single", s) in cell and (w, "unrestricted", s) in cell) for s in sets}
    lines += ["Worst world and space of each setting (fraction of the exact optimum): "
              + "; ".join(f"{s} {v:.3f}" for s, v in worst.items()) + ".", ""]
    if SPEED.is_file():
        sp = json.loads(SPEED.read_text())
        lines += [f"The choice: `default` reaches {worst['default']:.3f} of the exact optimum at worst over these "
                  f"worlds and spaces ({'at least' if worst['default'] >= 0.95 else 'below'} the issue's 0.95; "
                  f"the paper's method {worst['paper']:.3f}), in {d['max_iter'] * (d['restarts'] + 1)} gradient "
                  f"steps per sample at most against the paper's {pp['max_iter'] * (pp['restarts'] + 1)}. Its time against the paper preset on "
                  f"{sp['n_samples']} `paper-test` samples (`{SPEED.relative_to(SPEED.parents[2])}`, alternated, "
                  f"load average {sp['loadavg_before'][0]:.1f} before, {sp['loadavg_after'][0]:.1f} after): "
                  + "; ".join(f"{name} {r['time_ratio_to_paper']:.2f}x ({r['seconds']:.1f} s against "
                              f"{r['paper_seconds']:.1f} s), {r['ratio_to_exact']:.3f} of exact against "
                              f"{r['paper_ratio_to_exact']:.3f}" for name, r in sp["spaces"].items()) + ".", ""]
    lines += ["Exact optimum (mean bound over scored samples, single / unrestricted; samples, certified):", ""]
    for w in worlds:
        a, b = cell[(w, "single", sets[0])], cell[(w, "unrestricted", sets[0])]
        lines.append(f"- {w}: {a['exact']:.4f} / {b['exact']:.4f}; {a['n_scored']} scored, "
                     f"{a['n_certified']} / {b['n_certified']} certified")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
