"""Shared pieces of the benchmarks: machine description, peak memory, the plain baseline."""

from __future__ import annotations

import os
import platform
import resource
import time

import numpy as np
import torch

from solvers.dcg import discount_torch
from solvers.projections import project_capped_simplex_torch
from solvers.surrogate import lambda_ndcg_loss


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, torch {torch.__version__}, numpy {np.__version__}"


def peak_rss_gb() -> float:
    """Peak resident set size of this process (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def plain_paper_baseline(raw, experts, text, iou, *, steps=100, lr=0.05, gamma=50.0, k=10):
    """The paper's oracle written plainly, for one sample.

    Adam with torch autograd on the full D-dimensional features: W [C, K]
    from 0, F = (1 - sum W) R + sum W E, S = cos(F, T), LambdaNDCG@10 loss
    (Eq. 15), projection onto the capped simplex after every step; the best
    iterate by true NDCG@10 is kept. Returns (best NDCG@10, seconds).
    """
    t0 = time.perf_counter()
    R = torch.nn.functional.normalize(torch.as_tensor(raw, dtype=torch.float32), dim=-1)
    E = torch.nn.functional.normalize(torch.as_tensor(experts, dtype=torch.float32), dim=-1)
    T = torch.nn.functional.normalize(torch.as_tensor(text, dtype=torch.float32), dim=-1)
    y = torch.as_tensor(iou, dtype=torch.float64)[None]
    mask = torch.ones_like(y, dtype=torch.bool)
    W = torch.zeros(E.shape[0], E.shape[1], requires_grad=True)
    opt = torch.optim.Adam([W], lr=lr)
    gains = y[0]
    ideal = torch.sort(gains, descending=True).values[:k]
    disc = discount_torch(torch.arange(ideal.numel()))
    idcg = float((ideal * disc).sum())
    best = -1.0
    for _ in range(steps):
        F = (1 - W.sum(1, keepdim=True)) * R + torch.einsum("ck,ckd->cd", W, E)
        S = torch.nn.functional.cosine_similarity(F, T[None], dim=-1)
        order = torch.argsort(-S.detach().double(), stable=True)[:k]
        nd = float((gains[order] * disc[: order.numel()]).sum()) / idcg if idcg > 0 else float("nan")
        best = max(best, nd)
        loss = lambda_ndcg_loss(S.double()[None], y, mask, gamma=gamma, k=k).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            W.copy_(project_capped_simplex_torch(W))
    return best, time.perf_counter() - t0
