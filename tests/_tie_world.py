"""A dense tie world (issue 20 §3): most candidates of an image share one of two stored Raw vectors bitwise,
half of them zero-width (every expert equal to Raw), the others rotated only up or only down from it."""

from __future__ import annotations

import math

import numpy as np


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _in_plane(t, u, angle):
    return math.cos(angle) * t + math.sin(angle) * u


def dense_tie_arrays(seed, *, D=16, dtype="float32", n_images=60, K=2):
    rng = np.random.default_rng(seed)
    np_dtype = np.dtype(dtype)
    raws, exps, texts, counts, ious = [], [], [], [], []
    for _ in range(n_images):
        t = _unit(rng.standard_normal(D))
        n_c = int(rng.integers(6, 11))
        pool = []
        for _ in range(2):
            u = rng.standard_normal(D)
            u = _unit(u - (u @ t) * t)
            phi = rng.uniform(0.3, 0.7) * math.pi
            pool.append((_in_plane(t, u, phi).astype(np_dtype).astype(np.float64), u, phi))
        for _ in range(n_c):
            r, u, phi = pool[int(rng.integers(0, 2))]
            kind = rng.choice(["zero", "zero", "up", "down"])
            if kind == "zero":
                ex = np.stack([r] * K)
            else:
                sign = -1.0 if kind == "up" else 1.0
                room = phi if kind == "up" else math.pi - phi
                ex = np.stack([_in_plane(t, u, phi + sign * rng.uniform(0.05, 0.9) * room) for _ in range(K)])
            raws.append(r)
            exps.append(ex)
        y = np.where(rng.random(n_c) < 0.6, rng.choice([0.2, 0.5, 0.9, 1.0], n_c), 0.0)
        ious.append(y.astype(np.float32))
        texts.append(t)
        counts.append(n_c)
    return dict(
        experts=[f"E{e}" for e in range(K)],
        candidate_offsets=np.concatenate([[0], np.cumsum(counts)]),
        raw=np.stack(raws), expert_features=np.stack(exps), text=np.stack(texts),
        labels=[f"q{i}" for i in range(n_images)],
        sample_image=np.arange(n_images), sample_query=np.arange(n_images),
        iou=np.concatenate(ious), iou_offsets=np.concatenate([[0], np.cumsum(counts)]),
    )
