"""Worlds for the surrogate study, built directly as statistics (no cache, no generator).

:func:`wide_world` draws, for every sample, one image's candidates with K+1
unit features (Raw and K experts) around each candidate's own direction
``u_c``: feature ``v`` is ``sqrt(r_v) u_c + sqrt(1 - r_v) n_v`` with the
``n_v`` orthonormal and orthogonal to ``u_c``, so two features of a
candidate have the cosine ``sqrt(r_v r_w)``. With ``r`` near 1 (0.9-0.97)
this is the paper's regime (experts close to Raw, narrow score intervals,
like ``tests/test_surrogate.realistic``); with ``r`` far below 1 the experts
sit far from Raw and from each other, and the fused feature's text cosine
ranges widely over the candidate's simplex (wide intervals). The text
feature ``t`` is random; ``u_c`` has the text cosine ``alpha_c``, higher for
candidates with a high IoU; ``text_bias`` shifts every ``alpha`` (negative:
most Raw cosines negative). Independent of :mod:`qmsr_oracle.synth`'s latent
model: a world that model does not produce.
"""

from __future__ import annotations

import numpy as np

from qmsr_oracle.stats import Stats

__all__ = ["wide_world"]

EXPERTS = tuple(f"X{e}" for e in range(1, 10))


def wide_world(n: int, *, seed: int = 0, r=(0.2, 0.6), text_bias: float = 0.0, signal: float = 0.1, spread: float = 0.05,
               c=(20, 60), d: int = 64,
               k: int = 9) -> Stats:
    """Statistics of ``n`` test samples (one image and one query each) of a world (module docstring).

    ``signal``: how much a candidate's IoU raises its direction's text
    cosine; ``spread``: the standard deviation of that cosine around it.
    ``r``: the range of the features' cosine share with the candidate's
    direction; ``c``: the range of candidates per sample; ``d``: the
    feature dimension (> K + 1); ``k``: the number of experts.
    """
    rng = np.random.default_rng(seed)
    grams, dots, ious, counts = [], [], [], []
    for _ in range(n):
        cn = int(rng.integers(c[0], c[1] + 1))
        t = rng.normal(size=d)
        t /= np.linalg.norm(t)
        y = np.zeros(cn)
        hi = rng.choice(cn, size=rng.integers(1, 4), replace=False)
        y[hi] = rng.uniform(0.5, 0.95, size=hi.size)
        low = (rng.random(cn) < 0.25) & (y == 0)
        y[low] = rng.uniform(0.01, 0.45, size=low.sum())
        alpha = np.clip(text_bias + 0.24 + signal * y + rng.normal(0, spread, cn), -0.95, 0.95)
        z = rng.normal(size=(cn, d))
        z -= np.outer(z @ t, t)
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        u = alpha[:, None] * t + np.sqrt(1 - alpha ** 2)[:, None] * z
        share = rng.uniform(r[0], r[1], size=(cn, k + 1))
        noise = rng.normal(size=(cn, d, k + 1))
        noise -= u[:, :, None] * np.einsum("cdv,cd->cv", noise, u)[:, None, :]
        noise = np.linalg.qr(noise)[0].transpose(0, 2, 1)
        f = np.sqrt(share)[:, :, None] * u[:, None, :] + np.sqrt(1 - share)[:, :, None] * noise
        f /= np.linalg.norm(f, axis=2, keepdims=True)
        grams.append(np.einsum("cid,cjd->cij", f, f))
        dots.append(f @ t)
        ious.append(y.astype(np.float32))
        counts.append(cn)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return Stats(experts=EXPERTS[:k] if k <= 9 else tuple(f"X{e}" for e in range(1, k + 1)),
                 gram=np.concatenate(grams), a=np.concatenate(dots), candidate_offsets=offsets,
                 sample_image=np.arange(n, dtype=np.int64), sample_query=np.zeros(n, dtype=np.int64),
                 iou_offsets=offsets.copy(), iou=np.concatenate(ious), split=np.full(n, "test"),
                 source=np.full(n, "wide"), query_labels=np.array(["object"]), cache_path=None)
