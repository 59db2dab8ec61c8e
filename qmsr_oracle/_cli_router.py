"""``qmsr-oracle train`` and ``qmsr-oracle evaluate``: the student router (issue 10).

Registered by :func:`qmsr_oracle.cli.build_parser` through :func:`add_parsers`;
errors are ``ValueError`` with a one-line message (``main`` prints it and
exits with status 2).
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

__all__ = ["add_parsers"]


def cmd_train(args) -> int:
    from qmsr_oracle.router import TrainConfig, save_router, train_router
    from qmsr_oracle.router.train import DEFAULT_PATIENCE

    out = pathlib.Path(args.out)
    for inp in (args.cache, args.targets):
        if pathlib.Path(inp).exists() and out.exists() and out.resolve() == pathlib.Path(inp).resolve():
            raise ValueError(f"`--out` {out} is an input of this command; refusing to overwrite it")
    if out.exists() and not out.is_dir():
        raise ValueError(f"`--out` {out} exists and is not a folder")
    if not out.parent.exists():
        raise ValueError(f"`--out`: folder {out.parent} does not exist")
    cfg = TrainConfig(epochs=args.epochs, patience=args.patience if args.patience is not None else DEFAULT_PATIENCE,
                      seed=args.seed, device=args.device)
    t0 = time.perf_counter()
    res = train_router(args.cache, args.targets, config=cfg, val_split=args.val_split, progress=not args.quiet)
    save_router(res.router, dict(res.meta, seconds=time.perf_counter() - t0), out)
    print(f"router written to {out} (best epoch {res.meta['best_epoch']}, val NDCG@10 "
          f"{res.meta['val_ndcg@10']:.4f}, tau_rho {res.meta['tau_rho']}; {time.perf_counter() - t0:.1f} s)",
          file=sys.stderr)
    return 0


def cmd_evaluate(args) -> int:
    from qmsr_oracle._jsonutil import clean_json
    from qmsr_oracle.router import evaluate_router, load_router
    from qmsr_oracle.router.evaluate import format_table

    router = load_router(args.router)
    ev = evaluate_router(args.cache, router, split=args.split, progress=not args.quiet)
    if args.json:
        print(json.dumps(clean_json(ev.as_json())))
    else:
        print(format_table(ev))
    return 0


def add_parsers(sub) -> None:
    """Add the ``train`` and ``evaluate`` subparsers to ``sub``."""
    from qmsr_oracle.router.train import DEFAULT_EPOCHS, DEFAULT_PATIENCE

    q = sub.add_parser("train", help="train the student router on oracle targets (paper Sec. III)")
    q.add_argument("--cache", required=True, help="the v1 cache (or its statistics file) the targets were made from")
    q.add_argument("--targets", required=True, help="targets file of train samples (`solve --split train --out`)")
    q.add_argument("--out", required=True, help="router folder to write (router.safetensors + config.json)")
    q.add_argument("--val-split", default="val", help="split for early stopping and tau_rho (default: val)")
    q.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS,
                   help=f"maximum epochs (default {DEFAULT_EPOCHS}; early stopping after "
                        f"{DEFAULT_PATIENCE} epochs without a better val NDCG@10)")
    q.add_argument("--patience", type=int, default=None, help=f"early-stopping patience (default {DEFAULT_PATIENCE})")
    q.add_argument("--seed", type=int, default=0, help="seed of initialisation and batch order (default 0)")
    q.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device (default cpu)")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    q.set_defaults(func=cmd_train)

    q = sub.add_parser("evaluate", help="Table 1 of a trained router against Raw, best fixed and Uniform")
    q.add_argument("--cache", required=True, help="v1 cache (or statistics file) with the router's experts")
    q.add_argument("--router", required=True, help="router folder written by `train`")
    q.add_argument("--split", default="test", choices=["test", "train", "val", "all"])
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    q.set_defaults(func=cmd_evaluate)
