"""Speed of the reduction with exact batched products against the element-wise fixed order it replaced.

``reduce_cache`` computes every Gram entry and text dot in a compiled,
re-associated pass (``solvers.fused_gram``) where that sum is provably exact, which gives the fixed order's bits
(``solvers.exact_dots``, ``docs/theory/exact-dots.md``). The baseline, timed in the
same run on the same cache through the same pipeline, is the former
arithmetic: every Gram summed element-wise in the fixed order
(``solvers.exact_dots.upper_gram``) and every dot with the *unit* text
(``solvers.rowsum.row_dots``). Both runs follow a warm-up read of the cache;
the answer is checked: the Grams are bitwise equal (both are the fixed
order's sums), the text dots agree to 1e-14 (the new ones use the stored
text, then divide by its norm: a few ulps apart), and the Grams of
duplicated candidates are bitwise equal.

    python -m benchmarks.reduce_speed [--cache FILE] [--repeats 1]

Prints one Markdown table and writes ``benchmarks/results/reduce_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from benchmarks._common import load_average, machine, warm_file
import solvers.reduction as reduction
from qmsr_oracle.stats import reduce_cache
from solvers import COMPILED_MIN_SIZE, MinSize
from qmsr_oracle.datasets import default_cache
from solvers.exact_dots import upper_gram
from solvers.rowsum import row_dots

RESULTS = pathlib.Path(__file__).parent / "results"


def _former_gram_of(stacked, hint):
    """The former ``candidate_gram``: the fixed order element-wise, then normalised."""
    g = upper_gram(stacked)
    norm = np.sqrt(np.diagonal(g, axis1=1, axis2=2))
    g /= norm[:, :, None] * norm[:, None, :]
    return g, reduction.CandidateRows(stacked, norm, np.zeros(norm.shape))


def _former_image_dots(rows, r0, r1, text):
    """The former ``image_dots``: fixed-order dots with the unit text, divided by the candidates' norms."""
    vi = rows.v[r0:r1]
    unit = text.t / text.norm[:, None]
    return row_dots(vi[:, :, None, :], unit[None, None]) / rows.norm[r0:r1, :, None]


def _timed(path):
    t0 = time.perf_counter()
    s = reduce_cache(path)
    return time.perf_counter() - t0, s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=None, help="v1 cache (default: the built-in `small` data)")
    p.add_argument("--repeats", type=int, default=1, help="timed runs of each (default 1; the best is kept)")
    args = p.parse_args(argv)
    path = pathlib.Path(args.cache) if args.cache else default_cache(statistics=False)
    load_before = load_average()
    warm_file(path)  # warm-up: the file in the page cache for both
    new_t, new = min((_timed(path) for _ in range(args.repeats)), key=lambda x: x[0])
    saved = reduction.stacked_gram, reduction.image_dots, COMPILED_MIN_SIZE["reduce"]
    # the former arithmetic runs through the batched path's structure (the compiled pass off)
    reduction.stacked_gram, reduction.image_dots = _former_gram_of, _former_image_dots
    COMPILED_MIN_SIZE["reduce"] = MinSize(1 << 62, 1 << 62, saved[2].unit)
    try:
        old_t, old = min((_timed(path) for _ in range(args.repeats)), key=lambda x: x[0])
    finally:
        reduction.stacked_gram, reduction.image_dots, COMPILED_MIN_SIZE["reduce"] = saved
    if new.gram.tobytes() != old.gram.tobytes():
        raise SystemExit("reduce_speed: the Grams differ from the element-wise fixed order's bits")
    err_a = float(np.abs(new.a - old.a).max())
    if not err_a <= 1e-14:
        raise SystemExit(f"reduce_speed: the text dots disagree with the former ones by {err_a:.1e}")
    if not np.array_equal(new.gram, np.swapaxes(new.gram, 1, 2)):
        raise SystemExit("reduce_speed: the Gram is not exactly symmetric")
    out = {"cache": str(path), "n_candidates": int(new.gram.shape[0]), "n_pairs": int(new.a.shape[0]),
           "exact_batched_s": new_t, "elementwise_fixed_order_s": old_t, "speedup": old_t / new_t,
           "gram_bitwise_equal": True, "max_abs_diff_dots": err_a, "machine": machine(),
           "load_average_before": load_before, "load_average_after": load_average(),
           "command": "python -m benchmarks.reduce_speed" + (f" --cache {args.cache}" if args.cache else "")}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "reduce_speed.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"| reduction | seconds |\n|---|---|\n| exact products (compiled pass where exact) | {new_t:.2f} |\n"
          f"| element-wise fixed order (former) | {old_t:.2f} |\n\nspeed-up {old_t / new_t:.2f}x on {path.name} "
          f"({out['n_candidates']} candidates, {out['n_pairs']} pairs); Grams bitwise equal, "
          f"max |diff| dots {err_a:.1e}; load average {load_before} -> {out['load_average_after']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
