"""``qmsr-oracle train`` and ``qmsr-oracle evaluate``: the student router (issue 10).

Errors are ``ValueError`` with a one-line message (``main`` prints it and
exits with status 2). The output folder is checked before any work starts.
The variants (``--variant``) come from the registry
:data:`qmsr_oracle.router.variants.VARIANTS`; torch is imported only when a
command runs, never for ``--help``.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

from qmsr_oracle._util.atomic import check_out_dir
from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.cli._common import SEED, SPLITS, UserError, check_device, int_at_least, positive, progress
from qmsr_oracle.router import (DEFAULT_EPOCHS, DEFAULT_GAMMA, DEFAULT_PATIENCE,  # torch-free (router._defaults)
                                DEFAULT_RANK_LOSS, RANK_LOSSES)
from qmsr_oracle.router.variants import DEFAULT_VARIANT, VARIANTS

__all__ = ["add_parsers", "cmd_train", "cmd_evaluate"]

_POSITIVE = int_at_least(1, "a count")


def cmd_train(args) -> int:
    from qmsr_oracle.router import TrainConfig, save_router, train_router  # start-up cost: torch

    out = pathlib.Path(args.out)
    for inp in (args.cache, args.targets):
        if pathlib.Path(inp).exists() and out.exists() and out.resolve() == pathlib.Path(inp).resolve():
            raise UserError(f"`--out` {out} is an input of this command; refusing to overwrite it")
    check_out_dir(out)
    check_device(args.device)
    cfg = TrainConfig(epochs=args.epochs, patience=args.patience, seed=args.seed, device=args.device,
                      soft_rank=not args.no_soft_rank, variant=args.variant,
                      category_disjoint=args.category_disjoint, loss=args.loss, gamma=args.gamma)
    t0 = time.perf_counter()
    res = train_router(args.cache, args.targets, config=cfg, val_split=args.val_split, progress=progress(args),
                       log=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)))
    save_router(res.router, dict(res.meta, seconds=time.perf_counter() - t0), out)
    print(f"router written to {out} (best epoch {res.meta['best_epoch']}, val NDCG@10 "
          f"{res.meta['val_ndcg@10']:.4f}, tau_rho {res.meta['tau_rho']}; {time.perf_counter() - t0:.1f} s)",
          file=sys.stderr)
    return 0


def cmd_evaluate(args) -> int:
    # start-up cost: torch
    from qmsr_oracle.router import evaluate_router, load_router
    from qmsr_oracle.router.evaluate import format_table, restriction_line

    router = load_router(args.router)
    ev = evaluate_router(args.cache, router, split=args.split, progress=progress(args),
                         by_category=args.by_category_split)
    if args.json and ev.restricted:
        print(restriction_line(ev), file=sys.stderr)
    print(json.dumps(clean_json(ev.as_json())) if args.json else format_table(ev))
    return 0


def add_parsers(parser) -> None:
    """Add ``train`` and ``evaluate`` with the command line's ``parser(name, help, description)`` factory."""
    q = parser("train", "train the student router on oracle targets (paper Sec. III)",
               "Train the QMSR student router (Raw + text inputs, hard single-expert routing) on the "
               "oracle's targets of the cache's train samples, with early stopping on the val split's "
               f"NDCG@10. Defaults: at most {DEFAULT_EPOCHS} epochs, stop after {DEFAULT_PATIENCE} epochs "
               "without a better val NDCG@10 (on `medium`, 8,000 train samples, the best epoch is reached "
               "within them: see docs/results/router.md).")
    q.add_argument("--cache", required=True, help="the v1 feature cache (or its statistics file) the targets were made from")
    q.add_argument("--targets", required=True, help="targets file of train samples only (`solve --split train --out`)")
    q.add_argument("--out", required=True, help="router folder to write (router.safetensors + config.json)")
    q.add_argument("--val-split", default="val", choices=["val", "train"],
                   help="split for early stopping and the tau_rho grid (never test)")
    q.add_argument("--epochs", type=_POSITIVE, default=DEFAULT_EPOCHS, help="maximum number of epochs")
    q.add_argument("--patience", type=_POSITIVE, default=DEFAULT_PATIENCE,
                   help="stop after this many epochs without a better val NDCG@10")
    q.add_argument("--seed", type=SEED, default=0, help="seed (integer >= 0) of initialisation and batch order")
    q.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    q.add_argument("--variant", default=DEFAULT_VARIANT, choices=list(VARIANTS),
                   help="router variant: " + ", ".join(f"{v.name} ({v.help})" for v in VARIANTS.values()))
    q.add_argument("--category-disjoint", action="store_true",
                   help="refuse targets of which a sample has one of the eight held-out labels (unseen-category "
                        "protocol, paper Table 2)")
    q.add_argument("--no-soft-rank", action="store_true",
                   help="train the hard (straight-through Top-1) branch alone: no soft-rank branch at any "
                        "step (paper Table 5, \"Soft Rank: No\")")
    q.add_argument("--loss", default=DEFAULT_RANK_LOSS, choices=list(RANK_LOSSES),
                   help="form of the rank term: paper (Eq. 15 as written, the mean LambdaNDCG@10) or "
                        "raw-normalised (each sample's term divided by its value at Raw); see docs/router.md")
    q.add_argument("--gamma", type=positive("`--gamma`"), default=DEFAULT_GAMMA,
                   help="pairwise scale of the LambdaNDCG@10 rank term (paper Eq. 15); see docs/router.md")
    q.add_argument("--quiet", action="store_true", help="no progress bars and no per-epoch lines")
    q.set_defaults(func=cmd_train)

    q = parser("evaluate", "Table 1 of a trained router against Raw, best fixed and Uniform",
               "Score a trained router on a split (Raw fallback below its tau_rho) and print Table 1 "
               "(N@5, N@10, Top1, R@1, R@3) for Raw, the best fixed expert, Uniform, the router and the "
               "exact unrestricted oracle (all over the router's experts, on the samples of --split), the share "
               "of the oracle's gain the router captures, the paired standard errors of router - Raw, "
               "router - Uniform and router - best fixed, and its expert-use histogram.")
    q.add_argument("--cache", required=True, help="v1 feature cache (or its statistics file) with the router's experts")
    q.add_argument("--router", required=True, help="router folder written by `train`")
    q.add_argument("--split", default="test", choices=SPLITS, help="samples to evaluate on")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the table")
    q.add_argument("--by-category-split", action="store_true",
                   help="also report seen-test and unseen-test (held-out labels) rows, paper Table 2; the best "
                        "fixed expert chosen on the seen val split; needs a cache made with "
                        "`synth --split-mode category-disjoint` (JSON keys `seen` and `unseen`)")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    q.set_defaults(func=cmd_evaluate)
