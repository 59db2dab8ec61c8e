"""Shared pieces of the benchmarks: machine description, load, peak memory, results files, the plain baseline."""

from __future__ import annotations

import json
import os
import pathlib
import platform
import resource
import time

import numpy as np
import torch

from solvers.dcg import discount_torch
from solvers.projections import project_capped_simplex_torch
from solvers.surrogate.iterate import ADAM_BETAS, ADAM_EPS
from solvers.surrogate import SURROGATE_PRESETS, lambda_ndcg_loss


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


RESULTS = pathlib.Path(__file__).parent / "results"


def warm_file(path) -> float:
    """Read ``path`` once, so that the timed runs find it in the page cache; returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    with open(path, "rb") as f:
        while f.read(1 << 24):
            pass
    return time.perf_counter() - t0


def load_average() -> list[float]:
    """1, 5 and 15 minute load averages (``os.getloadavg``), rounded to 0.01."""
    return [round(x, 2) for x in os.getloadavg()]


def write_results(name: str, report: dict, markdown_lines) -> tuple[pathlib.Path, pathlib.Path]:
    """Write ``results/NAME.json`` and ``results/NAME.md`` (the printed report, nothing else)."""
    RESULTS.mkdir(exist_ok=True)
    js, md = RESULTS / f"{name}.json", RESULTS / f"{name}.md"
    js.write_text(json.dumps(report, indent=2) + "\n")
    md.write_text("\n".join(markdown_lines).rstrip("\n") + "\n")
    return js, md


def peak_rss_gb() -> float:
    """Peak resident set size of this process in GB (2**30 bytes).

    Read from ``VmHWM`` in ``/proc/self/status`` (the high-water mark that
    :func:`reset_peak_rss` resets); ``getrusage`` where that is unavailable.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def reset_peak_rss() -> bool:
    """Reset the peak RSS to the current RSS (Linux ``clear_refs`` 5); False where not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def surrogate_defaults() -> dict:
    """The paper method's hyper-parameters (the ``paper`` preset of :data:`solvers.surrogate.SURROGATE_PRESETS`) and Adam's constants.

    The plain baseline takes its settings from here, so it can never drift
    from the implementation it is compared with (one run from Raw: the
    paper's method, the surrogate's defaults before issue 20).
    """
    d = SURROGATE_PRESETS["paper"]
    out = {name: getattr(d, name) for name in ("gamma", "lr", "max_iter", "k", "truncate")}
    out.update(betas=ADAM_BETAS, eps=ADAM_EPS)
    return out


def plain_paper_baseline(raw, experts, text, iou, *, steps=None, lr=None, gamma=None, k=None, truncate=None,
                         betas=None, eps=None):
    """The paper's oracle written plainly, for one sample (the ``unrestricted`` space, Eq. 9 and 15).

    Adam (``torch.optim.Adam``) with torch autograd on the full D-dimensional
    features: W [C, K] from 0 (Raw), F = (1 - sum W) R + sum W E,
    S = cos(F, T), LambdaNDCG@10 loss (Eq. 15, :func:`solvers.surrogate.lambda_ndcg_loss`),
    projection onto the capped simplex after every step; the best iterate by
    true NDCG@10 is kept. Every option left ``None`` takes the surrogate's
    default (:func:`surrogate_defaults`: gamma, lr, iterations, k,
    truncation, Adam's betas and eps). The one difference from
    ``solve_surrogate``: plain Adam keeps one second moment per weight where
    the implementation shares one per candidate, and it always runs all
    ``steps`` (no ``tol`` stop). One torch thread, as the surrogate uses on
    CPU. Returns (best NDCG@10, seconds).
    """
    d = surrogate_defaults()
    steps = d["max_iter"] if steps is None else steps
    lr = d["lr"] if lr is None else lr
    gamma = d["gamma"] if gamma is None else gamma
    k = d["k"] if k is None else k
    truncate = d["truncate"] if truncate is None else truncate
    betas = d["betas"] if betas is None else betas
    eps = d["eps"] if eps is None else eps
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the surrogate runs on CPU (`qmsr_oracle.oracle._surrogate`)
    try:
        return _plain_loop(raw, experts, text, iou, steps, lr, gamma, k, truncate, betas, eps)
    finally:
        torch.set_num_threads(threads)


def _plain_loop(raw, experts, text, iou, steps, lr, gamma, k, truncate, betas, eps):
    t0 = time.perf_counter()
    R = torch.nn.functional.normalize(torch.as_tensor(raw, dtype=torch.float32), dim=-1)
    E = torch.nn.functional.normalize(torch.as_tensor(experts, dtype=torch.float32), dim=-1)
    T = torch.nn.functional.normalize(torch.as_tensor(text, dtype=torch.float32), dim=-1)
    y = torch.tensor(np.asarray(iou), dtype=torch.float64)[None]
    mask = torch.ones_like(y, dtype=torch.bool)
    W = torch.zeros(E.shape[0], E.shape[1], requires_grad=True)
    opt = torch.optim.Adam([W], lr=lr, betas=betas, eps=eps)
    gains = y[0]
    ideal = torch.sort(gains, descending=True).values[:k]
    disc = discount_torch(torch.arange(ideal.numel()))
    idcg = float((ideal * disc).sum())
    best = -1.0
    for t in range(steps + 1):
        F = (1 - W.sum(1, keepdim=True)) * R + torch.einsum("ck,ckd->cd", W, E)
        S = torch.nn.functional.cosine_similarity(F, T[None], dim=-1)
        order = torch.argsort(-S.detach().double(), stable=True)[:k]
        nd = float((gains[order] * disc[: order.numel()]).sum()) / idcg if idcg > 0 else float("nan")
        best = max(best, nd)
        if t == steps:  # the last iterate is evaluated, not stepped from
            break
        loss = lambda_ndcg_loss(S.double()[None], y, mask, gamma=gamma, k=k, truncate=truncate).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            W.copy_(project_capped_simplex_torch(W))
    return best, time.perf_counter() - t0
