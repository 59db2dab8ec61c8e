"""Builders of small valid v1 caches written with raw h5py, following
``../shared/cache-format.md`` directly (independently of our writer)."""

from __future__ import annotations

import h5py
import numpy as np


def random_features(rng, n, dim, *, base=None, spread=0.3):
    """Unit-ish features; ``base`` rows are perturbed by ``spread``."""
    if base is None:
        return rng.standard_normal((n, dim))
    return base + spread * rng.standard_normal(base.shape)


def build_arrays(rng, *, n_images=4, K=3, dim=16, counts=None, n_queries=3, samples_per_image=2,
                 spread=0.35, text_align=0.6, split=True):
    """Arrays of a random cache (float64): experts near Raw, text near some candidates."""
    if counts is None:
        counts = rng.integers(3, 14, size=n_images)
    counts = np.asarray(counts, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    n = int(offsets[-1])
    raw = rng.standard_normal((n, dim))
    experts = raw[:, None, :] + spread * rng.standard_normal((n, K, dim))
    text = rng.standard_normal((n_queries, dim))
    s_img, s_q, ious = [], [], []
    for i in range(n_images):
        qs = rng.choice(n_queries, size=min(samples_per_image, n_queries), replace=False)
        for q in qs:
            s_img.append(i)
            s_q.append(q)
            c = counts[i]
            iou = np.where(rng.random(c) < 0.3, rng.random(c), 0.0)
            # make the text resemble the best candidate so that scores are informative
            best = offsets[i] + int(np.argmax(iou)) if iou.max() > 0 else offsets[i]
            text[q] = text[q] + text_align * raw[best] / np.linalg.norm(raw[best]) * np.linalg.norm(text[q])
            ious.append(iou)
    iou_offsets = np.concatenate([[0], np.cumsum([len(v) for v in ious])])
    out = dict(experts=[f"E{e}" for e in range(K)], candidate_offsets=offsets, raw=raw, expert_features=experts,
               text=text, labels=[f"label{q}" for q in range(n_queries)], sample_image=np.array(s_img),
               sample_query=np.array(s_q), iou=np.concatenate(ious).astype(np.float32), iou_offsets=iou_offsets)
    if split:
        out["split"] = np.array(["test", "train", "val"])[np.arange(len(s_img)) % 3]
    return out


def write_h5_cache(path, arrays, *, dtype="float32"):
    """Write ``arrays`` as a v1 cache with raw h5py (the spec's layout)."""
    s = h5py.string_dtype()
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "qmsr-cache"
        f.attrs["version"] = 1
        f.attrs["experts"] = np.array(arrays["experts"], dtype=s)
        f["images/candidate_offsets"] = np.asarray(arrays["candidate_offsets"], dtype=np.int64)
        f["candidates/raw"] = np.asarray(arrays["raw"], dtype=dtype)
        f["candidates/experts"] = np.asarray(arrays["expert_features"], dtype=dtype)
        f["queries/text"] = np.asarray(arrays["text"], dtype=dtype)
        f.create_dataset("queries/label", data=np.array(arrays["labels"], dtype=object), dtype=s)
        f["samples/image"] = np.asarray(arrays["sample_image"], dtype=np.int64)
        f["samples/query"] = np.asarray(arrays["sample_query"], dtype=np.int64)
        f["samples/iou_offsets"] = np.asarray(arrays["iou_offsets"], dtype=np.int64)
        f["samples/iou"] = np.asarray(arrays["iou"], dtype=np.float32)
        if "split" in arrays:
            f.create_dataset("samples/split", data=np.array(arrays["split"], dtype=object), dtype=s)
    return path
