"""Independent re-scoring of a targets file from a cache's features.

``qmsr-oracle verify --cache FILE --targets FILE`` trusts nothing in the
targets file: it re-scores every pair from the cache's full D-dimensional
features (not from the statistics the solver used),

.. math::

    F_c = (1 - \\rho_c)\\hat R_c + \\sum_e W_{c,e} \\hat E_{c,e},\\qquad
    s_c = \\cos(F_c, \\hat T),

and checks feasibility (capped simplex rows; at most one non-zero per row in
``single``; zero weight for experts the space did not allow), consistency
(``rho = sum W``, ``q = W / rho``, stored scores) and the stated NDCG@10 per
sample (and, where present, that it does not exceed the bound, and that
every sample marked in ``samples/certified`` reaches its bound).

The re-scoring is row-deterministic, as the solver's scoring is: every dot
product is summed in one fixed order (:func:`solvers.rowsum.row_dots`) and
the fused feature is accumulated expert by expert, so two candidates with
bitwise-identical features and weights get bitwise-identical scores and tie
exactly, as the solver ranked them (the lower index first).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qmsr_oracle import metrics
from solvers.ragged import ragged_rows
from qmsr_oracle.cache import open_cache
from qmsr_oracle.spaces import kind_of
from qmsr_oracle.targets import read_targets
from solvers.rowsum import row_dots

__all__ = ["VerifyReport", "verify_targets"]


@dataclass(frozen=True)
class VerifyReport:
    """Outcome of :func:`verify_targets`.

    ``ok`` is true iff ``problems`` is empty; ``verdict`` is one line.
    """

    ok: bool
    verdict: str
    problems: list = field(default_factory=list)
    n_samples: int = 0
    n_pairs: int = 0
    max_score_error: float = float("nan")
    max_ndcg_error: float = float("nan")
    n_below_bound: int = 0

    def as_dict(self) -> dict:
        return {"ok": self.ok, "verdict": self.verdict, "problems": list(self.problems),
                "n_samples": self.n_samples, "n_pairs": self.n_pairs,
                "max_score_error": self.max_score_error, "max_ndcg_error": self.max_ndcg_error,
                "n_below_bound": self.n_below_bound}


def _first(mask: np.ndarray):
    idx = np.flatnonzero(mask)
    return (int(idx[0]), int(idx.size)) if idx.size else (None, 0)


def _rescore(cache, index, offsets, weights) -> np.ndarray:
    """cos(F, T) of every pair from the cache's features, streaming by image."""
    scores = np.full(weights.shape[0], np.nan)
    images = cache.sample_image[index]
    order = np.argsort(images, kind="stable")
    images_sorted = images[order]
    for i0, i1 in cache.iter_image_chunks(max_candidates=4096):
        lo, hi = np.searchsorted(images_sorted, [i0, i1])
        if lo == hi:
            continue
        c0, c1 = int(cache.candidate_offsets[i0]), int(cache.candidate_offsets[i1])
        raw, experts = cache.read_candidates(c0, c1)
        v = np.concatenate([raw[:, None, :], experts], axis=1).astype(np.float64)
        del raw, experts
        v /= np.sqrt(row_dots(v, v))[:, :, None]
        picked = order[lo:hi]
        queries = np.unique(cache.sample_query[index[picked]])
        text = cache.read_text(queries).astype(np.float64)
        text /= np.sqrt(row_dots(text, text))[:, None]
        for i in picked:
            s = index[i]
            img = cache.sample_image[s]
            r0, r1 = cache.candidate_offsets[img] - c0, cache.candidate_offsets[img + 1] - c0
            w = weights[offsets[i]:offsets[i + 1]]
            lam = np.concatenate([(1.0 - w.sum(axis=1))[:, None], w], axis=1)
            vc = v[r0:r1]
            fused = lam[:, :1] * vc[:, 0]
            for e in range(1, lam.shape[1]):  # one fixed order: equal rows give equal features
                fused = fused + lam[:, e:e + 1] * vc[:, e]
            t = text[np.searchsorted(queries, cache.sample_query[s])]
            scores[offsets[i]:offsets[i + 1]] = row_dots(fused, t[None, :]) / np.sqrt(row_dots(fused, fused))
    return scores


def verify_targets(cache_path, targets_path, *, tol: float = 1e-9) -> VerifyReport:
    """Re-score ``targets_path`` from ``cache_path`` and check everything it states.

    Parameters
    ----------
    tol : float
        Absolute tolerance for weights, sums, scores and NDCG@10 (``q`` is
        float32 and is checked to ``max(tol, 1e-6)``).

    A sample marked in ``samples/certified`` must reach its bound at the
    solver's own certification tolerance, the file's ``certify_tol``
    attribute (the oracle's ``CERTIFY_TOL``, 1e-12), not at ``tol``: a
    certificate promises the re-scored NDCG reaches the bound up to
    rounding. A file without the attribute (an older one) is checked at
    ``tol``.
    """
    t = read_targets(targets_path)
    problems: list[str] = []

    def bad(mask, what):
        row, count = _first(mask)
        if count:
            problems.append(f"{what} (row {row}; {count} rows)")

    with open_cache(cache_path) as cache:
        n = t.index.shape[0]
        if tuple(t.experts) != tuple(cache.experts):
            problems.append("attribute `experts` differs from the cache's experts")
        unknown = [e for e in t.allowed if e not in cache.experts]
        if unknown:
            problems.append(f"attribute `allowed` names unknown expert `{unknown[0]}`")
        if t.offsets.shape != (n + 1,) or t.offsets[0] != 0 or np.any(np.diff(t.offsets) < 0) or t.offsets[-1] != t.weights.shape[0]:
            problems.append("`pairs/offsets` do not tile the pair datasets")
            return _report(problems, n, t.weights.shape[0])
        if np.any((t.index < 0) | (t.index >= cache.n_samples)):
            bad((t.index < 0) | (t.index >= cache.n_samples), "`samples/index` out of range")
            return _report(problems, n, t.weights.shape[0])
        counts = cache.iou_offsets[t.index + 1] - cache.iou_offsets[t.index]
        bad(np.diff(t.offsets) != counts, "`pairs/offsets`: pair count differs from the sample's candidate count")
        n_pairs, K = t.weights.shape
        for name, arr, shape in (("pairs/rho", t.rho, (n_pairs,)), ("pairs/q", t.q, (n_pairs, K)),
                                 ("pairs/score", t.score, (n_pairs,)), ("samples/ndcg@10", t.ndcg, (n,))):
            if arr.shape != shape:
                problems.append(f"`{name}` has shape {arr.shape}, expected {shape}")
        if K != cache.K:
            problems.append(f"`pairs/weights` has {K} columns, the cache has {cache.K} experts")
        if problems:
            return _report(problems, n, n_pairs)
        w = t.weights
        bad(~np.all(np.isfinite(w), axis=1), "`pairs/weights`: non-finite weight")
        bad(np.any(w < -tol, axis=1), "`pairs/weights`: negative weight")
        bad(w.sum(axis=1) > 1 + tol, "`pairs/weights`: row sum above 1")
        allowed = np.array([e in t.allowed for e in cache.experts])
        if not allowed.all():
            bad(np.any(np.abs(w[:, ~allowed]) > 0, axis=1), "`pairs/weights`: weight on an expert the space did not allow")
        if kind_of(t.space).one_expert:
            bad((np.abs(w) > 0).sum(axis=1) > 1, "`pairs/weights`: more than one expert in a `single` row")
        rho = w.sum(axis=1)
        bad(np.abs(t.rho - rho) > tol, "`pairs/rho` differs from the row sum of `pairs/weights`")
        q_ref = np.zeros_like(w)
        on = rho > 0
        q_ref[on] = w[on] / rho[on, None]
        bad(np.any(np.abs(t.q - q_ref) > max(tol, 1e-6), axis=1), "`pairs/q` differs from W / rho")
        if problems:
            return _report(problems, n, n_pairs)
        scores = _rescore(cache, t.index, t.offsets, w)
        err = np.abs(scores - t.score)
        bad(~(err <= tol), "`pairs/score` differs from the score re-computed from the cache's features")
        iou_rows, _ = ragged_rows(cache.iou_offsets, t.index)
        k = int(t.attrs.get("k", 10))
        iou = cache.iou[iou_rows]
        ndcg = metrics.ndcg_at_k(scores, iou, t.offsets, k=k)
        same_nan = np.isnan(ndcg) == np.isnan(t.ndcg)
        nerr = np.where(np.isnan(ndcg) & np.isnan(t.ndcg), 0.0, np.abs(ndcg - t.ndcg))
        # the file's NDCG is that of its own scores; re-scoring may reorder only pairs whose scores lie within
        # 2 * tol of each other (each moved by at most tol), so a sample with such a near-tie between candidates
        # of different IoU may re-score to another NDCG without anything being wrong
        own = metrics.ndcg_at_k(t.score, iou, t.offsets, k=k)
        own_err = np.where(np.isnan(own) & np.isnan(t.ndcg), 0.0, np.abs(own - t.ndcg))
        bad((np.isnan(own) != np.isnan(t.ndcg)) | ~(own_err <= tol),
            "`samples/ndcg@10` differs from the NDCG@10 of `pairs/score`")
        bad((~same_nan | ~(nerr <= tol)) & ~_near_ties(t.score, iou, t.offsets, 2 * tol),
            "`samples/ndcg@10` differs from the NDCG@10 of the re-scored pairs")
        n_below = 0
        if t.bound is not None:
            if t.bound.shape != (n,):
                problems.append(f"`samples/bound@10` has shape {t.bound.shape}, expected {(n,)}")
            else:
                fin = np.isfinite(t.bound) & np.isfinite(ndcg)
                bad(fin & (ndcg > t.bound + tol), "`samples/ndcg@10` exceeds the bound `samples/bound@10`")
                n_below = int(np.sum(fin & (ndcg < t.bound - tol)))
                if t.certified is not None:
                    c = np.asarray(t.certified)
                    if c.shape != (n,) or c.dtype != bool:
                        problems.append(f"`samples/certified` has shape {c.shape} and dtype {c.dtype}, "
                                        f"expected {(n,)} bool")
                    else:
                        bad(c & ~fin, "`samples/certified` marks a sample without a finite bound and NDCG")
                        cert_tol = _certify_tol(t.attrs, tol)
                        bad(c & fin & ~(ndcg >= t.bound - cert_tol),
                            "`samples/certified` marks a sample whose re-scored NDCG is below its bound")
                        n_below = int(np.sum(fin & ~c & (ndcg < t.bound - tol)))
        return _report(problems, n, n_pairs, float(np.nanmax(err)) if err.size else 0.0,
                       float(np.nanmax(nerr)) if nerr.size else 0.0, n_below, tol)


def _near_ties(score, iou, offsets, gap) -> np.ndarray:
    """bool [n_samples]: whether two candidates of a sample with different IoU have scores within ``gap``.

    >>> _near_ties(np.array([0.5, 0.5 + 1e-12, 0.1]), np.array([0.2, 0.9, 0.0]), np.array([0, 3]), 1e-9).tolist()
    [True]
    >>> _near_ties(np.array([0.5, 0.5, 0.1]), np.array([0.3, 0.3, 0.0]), np.array([0, 3]), 1e-9).tolist()
    [False]
    """
    n = offsets.size - 1
    sample = np.repeat(np.arange(n), np.diff(offsets))
    order = np.lexsort((score, sample))
    s, y, g = score[order], iou[order], sample[order]
    close = (g[1:] == g[:-1]) & (np.abs(s[1:] - s[:-1]) <= gap)
    # a run of close scores is ambiguous when its IoUs are not all equal: compare each with its run's first
    starts = np.concatenate([[True], ~close]) if s.size else np.zeros(0, bool)
    run_start = np.flatnonzero(starts)
    run_id = np.cumsum(starts) - 1
    differs = y != y[run_start[run_id]]
    out = np.zeros(n, dtype=bool)
    np.logical_or.at(out, g[differs], True)
    return out


def _certify_tol(attrs, tol) -> float:
    """The certification tolerance a targets file records (``certify_tol``), else ``tol`` (an older file)."""
    value = attrs.get("certify_tol")
    try:
        value = float(value)
    except (TypeError, ValueError):
        return float(tol)
    return value if np.isfinite(value) and value >= 0 else float(tol)


def _report(problems, n, n_pairs, max_err=float("nan"), max_nerr=float("nan"), n_below=0, tol=1e-9) -> VerifyReport:
    if problems:
        verdict = f"verify: FAILED — {len(problems)} problem(s): " + "; ".join(problems)
    else:
        verdict = (f"verify: OK — {n} samples, {n_pairs} pairs: feasible, consistent, scores reproduced "
                   f"(max error {max_err:.1e}) and NDCG@10 reproduced (max error {max_nerr:.1e})"
                   + (f"; {n_below} bounded samples below their bound" if n_below else "")
                   + f"; tolerance {tol:g}")
    return VerifyReport(ok=not problems, verdict=verdict, problems=problems, n_samples=n, n_pairs=n_pairs,
                        max_score_error=max_err, max_ndcg_error=max_nerr, n_below_bound=n_below)
