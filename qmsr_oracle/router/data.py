"""Router inputs of a split: Raw features, text, statistics and targets, batched.

The router reads only ``candidates/raw`` and ``queries/text`` of the cache
(the expert features enter through the statistics' Gram and dots, see
:mod:`qmsr_oracle.router.scoring`). The Raw rows of the images a split uses
are read once, in contiguous runs, and kept as stored (float16 or float32).
"""

from __future__ import annotations

import hashlib
import pathlib
from dataclasses import dataclass

import numpy as np
import torch

from qmsr_oracle import open_cache
from qmsr_oracle.synth.labels import HELD_OUT
from solvers.intervals import score_of

__all__ = ["SplitData", "load_split", "check_targets", "fingerprint", "TARGET_SCORE_TOL", "sample_labels",
           "held_out_samples", "check_no_held_out"]

# |recomputed - stored| score of a targets file made from this cache: both are
# float64 cosines of the same weights (rounding ~1e-15); another cache's
# features move them by far more than this.
TARGET_SCORE_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class SplitData:
    """Everything a router needs about some samples of a cache.

    Attributes
    ----------
    samples : ndarray int64 [n]
        Sample rows of the cache.
    raw : ndarray [n_rows, D]
        Raw features (as stored) of the candidates of the samples' images.
    raw_row : ndarray int64 [n_candidates]
        Row in ``raw`` of each candidate of the cache (-1 where not loaded).
    text : ndarray float32 [n, D]
        Text feature of each sample.
    stats : Stats
        The cache's sufficient statistics.
    cols : ndarray int64 [K'+1]
        Statistics columns the router uses: 0 (Raw) then its experts.
    rho_star, q_star : ndarray or None
        Per pair (in ``stats.pairs_of(samples)`` order) targets, q* restricted to ``cols[1:]``.
    """

    samples: np.ndarray
    raw: np.ndarray
    raw_row: np.ndarray
    text: np.ndarray
    stats: object
    cols: np.ndarray
    rho_star: np.ndarray | None = None
    q_star: np.ndarray | None = None
    pair_offsets: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.samples.shape[0])


def _cache_of(stats, cache_path):
    path = cache_path if cache_path is not None else stats.cache_path
    if path is None or not pathlib.Path(path).is_file():
        raise ValueError(f"`--cache`: the feature cache of these statistics ({path}) is not reachable; "
                         "the router needs its Raw and text features")
    return pathlib.Path(path)


def _read_raw(cache, cand_rows: np.ndarray):
    """Raw features of the sorted unique candidate rows, read in contiguous runs."""
    out = None
    if cand_rows.size == 0:
        return np.zeros((0, cache.D), dtype=np.float32)
    cuts = np.flatnonzero(np.diff(cand_rows) != 1) + 1
    pos = 0
    for run in np.split(cand_rows, cuts):
        for r0 in range(0, run.size, 16384):
            c0, c1 = int(run[r0]), int(run[min(r0 + 16384, run.size) - 1]) + 1
            # the reader's validated feature read (finite, non-zero rows), Raw only
            x = cache._features("candidates/raw", cache._raw, c0, c1, None)
            if out is None:
                out = np.empty((cand_rows.size, cache.D), dtype=x.dtype)
            out[pos:pos + x.shape[0]] = x
            pos += x.shape[0]
    return out


def load_split(stats, samples, *, cols, cache_path=None, targets=None) -> SplitData:
    """Gather the router inputs of ``samples`` (and their targets, if given).

    ``targets`` must already have passed :func:`check_targets`; its samples
    must equal ``samples``.
    """
    samples = np.asarray(samples, dtype=np.int64)
    path = _cache_of(stats, cache_path)
    rows, offsets = stats.pairs_of(samples)
    cand = np.unique(stats.pair_candidate[rows])
    with open_cache(path) as cache:
        if cache.n_candidates != stats.gram.shape[0] or cache.n_samples != stats.n_samples:
            raise ValueError(f"`--cache`: {path} does not match its statistics (candidate or sample counts differ)")
        raw = _read_raw(cache, cand)
        text = cache.read_text(stats.sample_query[samples]) if samples.size else np.zeros((0, cache.D), np.float32)
    raw_row = np.full(stats.gram.shape[0], -1, dtype=np.int64)
    raw_row[cand] = np.arange(cand.size)
    rho_star = q_star = None
    if targets is not None:
        rho_star = np.asarray(targets.rho, dtype=np.float32)
        q_star = np.asarray(targets.q, dtype=np.float32)[:, np.asarray(cols[1:]) - 1]
    return SplitData(samples=samples, raw=raw, raw_row=raw_row, text=text, stats=stats,
                     cols=np.asarray(cols, dtype=np.int64), rho_star=rho_star, q_star=q_star,
                     pair_offsets=offsets)


def batch(data: SplitData, which: np.ndarray, *, device="cpu", dtype=torch.float32) -> dict:
    """Padded tensors of the samples ``which`` (positions into ``data.samples``)."""
    which = np.asarray(which, dtype=np.int64)
    st = data.stats
    counts = data.pair_offsets[which + 1] - data.pair_offsets[which]
    B, C = which.size, int(counts.max()) if which.size else 0
    D = data.raw.shape[1]
    k1 = data.cols.size
    raw = np.zeros((B, C, D), dtype=np.float32)
    G = np.broadcast_to(np.eye(k1), (B, C, k1, k1)).copy()
    a = np.zeros((B, C, k1))
    iou = np.zeros((B, C))
    mask = np.zeros((B, C), dtype=bool)
    rho_s = np.zeros((B, C), dtype=np.float32)
    q_s = np.zeros((B, C, k1 - 1), dtype=np.float32)
    base = st.iou_offsets[data.samples[which]]
    for i, (w, n) in enumerate(zip(which, counts)):
        rows = np.arange(base[i], base[i] + n)
        cand = st.pair_candidate[rows]
        raw[i, :n] = data.raw[data.raw_row[cand]]
        G[i, :n] = st.gram[cand][:, data.cols][:, :, data.cols]
        a[i, :n] = st.a[rows][:, data.cols]
        iou[i, :n] = st.iou[rows]
        mask[i, :n] = True
        if data.rho_star is not None:
            p0 = data.pair_offsets[w]
            rho_s[i, :n] = data.rho_star[p0:p0 + n]
            q_s[i, :n] = data.q_star[p0:p0 + n]
    t = lambda x, dt=dtype: torch.from_numpy(x).to(device=device, dtype=dt)  # noqa: E731
    out = {"raw": t(raw), "text": t(data.text[which]), "mask": torch.from_numpy(mask).to(device),
           "G": t(G), "a": t(a), "iou": t(iou)}
    if data.rho_star is not None:
        out["rho_star"] = t(rho_s)
        out["q_star"] = t(q_s)
    return out


def check_targets(targets, stats, *, path="--targets") -> np.ndarray:
    """Refuse a targets file that does not belong to this cache's training split.

    Checks, in order: the same experts (names and order); sample rows in
    range and distinct; every sample in the ``train`` split (a targets file
    with val or test samples would leak them into training); each sample's
    number of pairs; and the stored scores recomputed from the statistics
    and the stored weights (so a file made from another cache is refused
    even when its shapes fit). Returns the sample rows.
    """
    if tuple(targets.experts) != tuple(stats.experts):
        raise ValueError(f"`{path}` was made with experts {','.join(targets.experts)}; "
                         f"the cache has {','.join(stats.experts)}")
    idx = np.asarray(targets.index, dtype=np.int64)
    if idx.size == 0:
        raise ValueError(f"`{path}` has no samples")
    if idx.min() < 0 or idx.max() >= stats.n_samples:
        row = int(np.flatnonzero((idx < 0) | (idx >= stats.n_samples))[0])
        raise ValueError(f"`{path}` row {row}: sample {idx[row]} is not a sample of the cache "
                         f"({stats.n_samples} samples); it was made from another cache")
    if np.unique(idx).size != idx.size:
        raise ValueError(f"`{path}`: `samples/index` repeats a sample")
    split = np.asarray(stats.split)[idx]
    bad = np.flatnonzero(split != "train")
    if bad.size:
        r = int(bad[0])
        raise ValueError(f"`{path}` includes {bad.size} samples outside the train split (row {r}: sample "
                         f"{idx[r]}, split `{split[r]}`); train only on train samples, so that val and "
                         "test never leak into training")
    counts = np.diff(np.asarray(targets.offsets, dtype=np.int64))
    expect = stats.iou_offsets[idx + 1] - stats.iou_offsets[idx]
    if counts.shape != expect.shape or np.any(counts != expect):
        r = int(np.flatnonzero(counts != expect)[0]) if counts.shape == expect.shape else 0
        raise ValueError(f"`{path}` row {r}: the pair count does not match the cache's sample "
                         f"{idx[r]}; it was made from another cache")
    rows, _ = stats.pairs_of(idx)
    W = np.asarray(targets.weights, dtype=np.float64)
    lam = np.concatenate([1.0 - W.sum(axis=1, keepdims=True), W], axis=1)
    s = score_of(stats.gram[stats.pair_candidate[rows]], stats.a[rows], lam)
    err = np.abs(s - np.asarray(targets.score, dtype=np.float64))
    if not np.all(err <= TARGET_SCORE_TOL):
        p = int(np.flatnonzero(~(err <= TARGET_SCORE_TOL))[0])
        r = int(np.searchsorted(targets.offsets, p, side="right") - 1)
        raise ValueError(f"`{path}` row {r}: its scores are not those of this cache's features "
                         f"(sample {idx[r]}, error {err[p]:.2g} > {TARGET_SCORE_TOL:g}); it was made from another cache")
    return idx


def fingerprint(stats, samples) -> str:
    """SHA-256 of the training data: experts, sample rows, their IoUs and statistics."""
    h = hashlib.sha256()
    h.update("\0".join(stats.experts).encode())
    samples = np.ascontiguousarray(samples, dtype=np.int64)
    rows, _ = stats.pairs_of(samples)
    h.update(samples.tobytes())
    h.update(np.ascontiguousarray(stats.iou[rows], dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(stats.a[rows], dtype=np.float64).tobytes())
    return h.hexdigest()


def sample_labels(stats, samples) -> np.ndarray:
    """Query label (``queries/label``) of each of ``samples`` (rows of ``stats``)."""
    samples = np.asarray(samples, dtype=np.int64)
    return np.asarray(stats.query_labels)[stats.sample_query[samples]].astype(str)


def held_out_samples(stats, samples) -> np.ndarray:
    """Bool per sample: its query label is one of the eight held-out labels (:data:`qmsr_oracle.synth.HELD_OUT`)."""

    return np.isin(sample_labels(stats, samples), np.array(HELD_OUT))


def check_no_held_out(targets, stats, idx, *, path="--targets") -> None:
    """Refuse targets of which a sample has a held-out label (issue 11 §2, category-disjoint training)."""
    held = held_out_samples(stats, idx)
    if held.any():
        r = int(np.flatnonzero(held)[0])
        raise ValueError(f"`{path}` row {r}: sample {idx[r]} has the held-out label "
                         f"`{sample_labels(stats, idx[r:r + 1])[0]}` ({int(held.sum())} of its {idx.size} samples "
                         "have one); category-disjoint training never sees the eight held-out labels "
                         "(make the cache with `synth --split-mode category-disjoint`)")
