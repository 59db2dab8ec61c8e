"""Is the router limited by the data or by the model? A relevance probe on the same inputs.

The router can only help where it routes a relevant mask up (or a distractor
down) better than Raw already ranks them, and it sees exactly Raw and text.
This probe gives the same trunk (the :class:`~qmsr_oracle.router.Router`
network) the freest possible use of that information: its score is
:math:`S_c = \\cos(\\hat R_c, \\hat T) + \\delta_c` with an unconstrained
learned offset :math:`\\delta_c = 0.1 \\tanh(u(h^{route}_c))` (no expert, no
fusion), trained with the same LambdaNDCG@10 loss (Eq. 15), optimiser and
batches. If this probe cannot rank the validation split better than Raw,
Raw and text hold no relevance signal beyond the Raw score for any router
to exploit (a limit of the data); if it can, the router's parametrisation
or training leaves that signal unused (a limit of the model).

It also reports two fixed, label-free policies from the statistics: every
candidate moved to its most text-similar expert, and the oracle's targets
applied only to relevant (IoU > 0) or only to irrelevant candidates.

    python -m benchmarks.router_diagnosis --cache medium-seed0.h5 --targets targets.h5 [--n-train 2000] [--epochs 2]
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import time

import numpy as np
import torch

from benchmarks._common import machine
from qmsr_oracle import load_stats, metrics, read_targets
from qmsr_oracle.router import RouterConfig
from qmsr_oracle.router.data import batch, load_split
from qmsr_oracle.router.losses import rank_loss
from qmsr_oracle.router.model import Router
from qmsr_oracle.router.train import lr_schedule

RESULTS = pathlib.Path(__file__).parent / "results"


class _Probe(torch.nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.trunk = Router(cfg)
        self.head = torch.nn.Linear(cfg.hidden, 1)
        self._h = None
        self.trunk.f_route.register_forward_hook(lambda m, i, o: setattr(self, "_h", o))

    def forward(self, raw, text, mask, a):
        out = self.trunk(raw, text, mask)
        b_of, c_of = torch.nonzero(mask, as_tuple=True)
        delta = raw.new_zeros(mask.shape)
        delta = delta.index_put((b_of, c_of), 0.1 * torch.tanh(self.head(self._h)).squeeze(-1))
        return a[..., 0] + delta + 0.0 * out.rho


def _ndcg(model, data):
    model.eval()
    s_all = []
    with torch.no_grad():
        for s0 in range(0, data.n, 64):
            w = np.arange(s0, min(s0 + 64, data.n))
            b = batch(data, w)
            s = model(b["raw"], b["text"], b["mask"], b["a"])
            s_all += [s[i, : int(b["mask"][i].sum())].double().numpy() for i in range(len(w))]
    st = data.stats
    rows, _ = st.pairs_of(data.samples)
    return metrics.evaluate(np.concatenate(s_all), st.iou[rows], data.pair_offsets).metrics["ndcg@10"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", required=True)
    ap.add_argument("--stats")
    ap.add_argument("--targets", required=True)
    ap.add_argument("--n-train", type=int, default=2000)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(RESULTS / "router_diagnosis"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cache = pathlib.Path(args.cache)
    stats_path = pathlib.Path(args.stats) if args.stats else cache.with_name(cache.name.removesuffix(".h5") + ".stats.h5")
    st = load_stats(stats_path if stats_path.is_file() else cache)
    tg = read_targets(args.targets)
    out = {"machine": machine()}
    # label-free fixed policies on val
    val = st.select("val")
    rows, off = st.pairs_of(val)
    G, a, iou = st.gram[st.pair_candidate[rows]], st.a[rows], st.iou[rows]
    nd = lambda s: metrics.evaluate(s, iou, off).metrics["ndcg@10"]  # noqa: E731
    raw = a[:, 0] / np.sqrt(G[:, 0, 0])
    cos_e = a[:, 1:] / np.sqrt(np.diagonal(G, axis1=1, axis2=2)[:, 1:])
    out["val_raw"] = nd(raw)
    out["val_most_similar_expert"] = nd(cos_e.max(axis=1))
    # oracle targets on train, split by relevance
    trows, toff = st.pairs_of(tg.index)
    tiou = st.iou[trows]
    traw = st.a[trows, 0] / np.sqrt(st.gram[st.pair_candidate[trows], 0, 0])
    tnd = lambda s: metrics.evaluate(s, tiou, toff).metrics["ndcg@10"]  # noqa: E731
    out["train_raw"] = tnd(traw)
    out["train_oracle"] = tnd(tg.score)
    out["train_oracle_relevant_only"] = tnd(np.where(tiou > 0, tg.score, traw))
    out["train_oracle_irrelevant_only"] = tnd(np.where(tiou > 0, traw, tg.score))
    print(json.dumps(out, indent=1), flush=True)
    # the relevance probe
    n = min(args.n_train, tg.index.size)
    cols = np.arange(st.K + 1)
    train = load_split(st, tg.index[:n], cols=cols, cache_path=cache)
    vdata = load_split(st, val, cols=cols, cache_path=cache)
    torch.manual_seed(0)
    model = _Probe(RouterConfig(dim=int(train.raw.shape[1]), experts=tuple(st.experts)))
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)
    total = math.ceil(n / 16) * args.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_schedule(s, total, 0.05))
    gen = torch.Generator().manual_seed(0)
    hist = []
    for epoch in range(args.epochs):
        t0 = time.perf_counter()
        model.train()
        perm = torch.randperm(n, generator=gen).numpy()
        for s0 in range(0, n, 16):
            b = batch(train, perm[s0:s0 + 16])
            loss = rank_loss(model(b["raw"], b["text"], b["mask"], b["a"]), b["iou"], b["mask"], gamma=100.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        v = _ndcg(model, vdata)
        hist.append({"epoch": epoch + 1, "val_ndcg@10": v, "seconds": time.perf_counter() - t0})
        print(f"probe epoch {epoch + 1}: val NDCG@10 {v:.4f} (Raw {out['val_raw']:.4f})", flush=True)
    out["probe"] = {"n_train": n, "history": hist, "best_val_ndcg@10": max(h["val_ndcg@10"] for h in hist)}
    pathlib.Path(args.out + ".json").write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out["probe"]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
