"""A world of degenerate samples (issue 20 §4): on every image one candidate has an expert equal to -Raw,
beside duplicates, zero-width candidates (every expert equal to Raw) and signed zeros."""

from __future__ import annotations

import numpy as np

from tests.cachegen import build_arrays, write_h5_cache


def degenerate_arrays(seed=20, *, n_images=40, K=4, dim=16, n_queries=6, samples_per_image=3):
    rng = np.random.default_rng(seed)
    counts = rng.integers(6, 13, size=n_images)
    arrays = build_arrays(rng, n_images=n_images, K=K, dim=dim, counts=counts, n_queries=n_queries,
                          samples_per_image=samples_per_image, spread=0.6, split=False)
    raw, ex, off = arrays["raw"], arrays["expert_features"], arrays["candidate_offsets"]
    for i in range(n_images):
        c = off[i] + rng.permutation(counts[i])[:4]
        ex[c[0], rng.integers(K)] = -raw[c[0]]           # an expert equal to -Raw: the segment meets the origin
        raw[c[1]], ex[c[1]] = raw[c[2]], ex[c[2]]        # a duplicate (bitwise-identical rows)
        ex[c[3]] = raw[c[3]]                             # a zero-width candidate: every expert equal to Raw
        z = rng.choice(dim, size=3, replace=False)       # signed zeros: -0.0 in Raw, +0.0 in its experts
        raw[c[2], z] = -0.0
        ex[c[2], :, z] = 0.0
        raw[c[1]], ex[c[1]] = raw[c[2]], ex[c[2]]
    # the relevant candidates get the -Raw expert more often: give the degenerate candidate a positive IoU
    iou, io = arrays["iou"], arrays["iou_offsets"]
    img = np.asarray(arrays["sample_image"])
    for s in range(img.size):
        r = np.arange(io[s], io[s + 1])
        deg = np.flatnonzero(np.all(ex[off[img[s]]:off[img[s] + 1]] == -raw[off[img[s]]:off[img[s] + 1], None], axis=2).any(1))
        if deg.size and rng.random() < 0.7:
            iou[r[deg[0]]] = np.float32(rng.uniform(0.3, 1.0))
    return arrays


def write_degenerate_cache(path, seed=20, **kw):
    return write_h5_cache(path, degenerate_arrays(seed, **kw))
