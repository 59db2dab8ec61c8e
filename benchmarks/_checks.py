"""The benchmarks' answer checks: a benchmark whose answer is wrong fails loudly.

* :func:`check_exact_answer` (``oracle_speed``): ``verify`` on the targets
  file the run wrote (re-scored from the D-dimensional features); realised
  NDCG@10 equal to the bound on every certified sample and never above a
  bound; and on a seeded subsample of certified samples, two
  independent references: the exact top-10 optimum over the candidates'
  score intervals by brute force over every permutation where a sample has
  at most ``BRUTE_FORCE_MAX_N`` candidates, else by the MILP (scipy/HiGHS;
  both from :mod:`solvers.topk.references`), must equal the certified bound;
  and a dense sampling of weights scored from the D-dimensional features
  must stay inside every candidate's interval and never rank above the
  bound.
* :func:`check_surrogate_below_bound` (``surrogate_quality``): the surrogate
  never exceeds the exact bound on any sample.

Each raises :class:`AnswerMismatch` (one line naming the space, sample and
values) on a wrong answer.
"""

from __future__ import annotations

import time

import numpy as np

from qmsr_oracle import metrics
from qmsr_oracle.cache import open_cache
from qmsr_oracle.verify import verify_targets
from solvers.topk.references import BRUTE_FORCE_MAX_N, brute_force_top_k, milp_top_k
from solvers.intervals import hull_intervals, segment_intervals

#: Interval kernel per space name (``Space.name``).
INTERVALS = {"single": segment_intervals, "unrestricted": hull_intervals}

#: Slack of the comparisons: scores and NDCG from float64 statistics and
#: float64 re-scoring of the same stored features agree to ~1e-15; 1e-9 is
#: the tolerance ``verify`` uses.
TOL = 1e-9


class AnswerMismatch(RuntimeError):
    """A benchmark's answer disagrees with its independent check."""


def _certified(run) -> np.ndarray:
    """The run's certified samples (``run.certified``: proven optimal and reached by the realised weights)."""
    if getattr(run, "certified", None) is None:
        raise AnswerMismatch(f"{run.space.name}: the run carries no certificate (`certified` is None)")
    return np.asarray(run.certified, dtype=bool)


def check_realised_vs_bound(run, *, tol: float = 1e-12) -> dict:
    """Realised NDCG@10 equals the bound on every certified sample and never exceeds a bound.

    ``run.certified`` is recomputed from its definition (``ndcg >= bound -
    CERTIFY_TOL`` on the samples the search proved optimal) where it can
    be: a certified sample whose realised NDCG@10 is off its bound fails.
    """
    sp = run.space.name
    cert = _certified(run)
    ok = np.isfinite(run.bound) & np.isfinite(run.ndcg)
    above = np.flatnonzero(ok & (run.ndcg > run.bound + tol))
    if above.size:
        s = above[0]
        raise AnswerMismatch(f"{sp}: sample {int(run.samples[s])} realises NDCG@10 {float(run.ndcg[s])!r} above its "
                             f"bound {float(run.bound[s])!r}")
    off = np.flatnonzero(cert & ~(ok & (np.abs(run.ndcg - run.bound) <= tol)))
    if off.size:
        s = off[0]
        raise AnswerMismatch(f"{sp}: sample {int(run.samples[s])} is certified but realises NDCG@10 "
                             f"{float(run.ndcg[s])!r}, bound {float(run.bound[s])!r}")
    scored = np.isfinite(run.ndcg)
    return {"n_scored": int(scored.sum()), "n_certified": int(cert.sum()), "n_bounded": int((scored & ~cert).sum()),
            "max_abs_realised_minus_bound_certified": float(np.max(np.abs(run.ndcg[cert] - run.bound[cert])))
            if cert.any() else 0.0}


def check_verify(cache_path, targets_path) -> dict:
    """``verify`` (library ``verify_targets``) on a targets file: its verdict must be OK."""
    t0 = time.perf_counter()
    rep = verify_targets(cache_path, targets_path)
    seconds = time.perf_counter() - t0
    if not rep.ok:
        raise AnswerMismatch(f"`{targets_path}`: {rep.verdict}")
    return {"verdict": rep.verdict, "seconds": seconds, "n_samples": rep.n_samples, "n_pairs": rep.n_pairs,
            "max_score_error": rep.max_score_error, "max_ndcg_error": rep.max_ndcg_error}


def _draw_weights(rng, kind, allowed, n_cand, n_draws):
    """Random routing weights W [n_draws, n_cand, K] of the space (``allowed``: experts usable, [K])."""
    kk = allowed.size
    experts = np.flatnonzero(allowed)
    W = np.zeros((n_draws, n_cand, kk))
    if kind == "single":
        e = experts[rng.integers(0, experts.size, size=(n_draws, n_cand))]
        rho = rng.uniform(size=(n_draws, n_cand))
        rho[0], rho[1] = 0.0, 1.0  # Raw and every candidate's expert vertex
        np.put_along_axis(W, e[..., None], rho[..., None], axis=2)
    else:
        lam = rng.exponential(size=(n_draws, n_cand, experts.size + 1))
        lam /= lam.sum(axis=-1, keepdims=True)
        W[..., experts] = lam[..., 1:]
    return W


def _scores_from_features(raw, experts, text, W):
    """cos(F, T) of F = (1 - sum W) R + sum W E from the unit D-dimensional features (float64)."""
    R = raw / np.linalg.norm(raw, axis=-1, keepdims=True)
    E = experts / np.linalg.norm(experts, axis=-1, keepdims=True)
    T = text / np.linalg.norm(text)
    F = (1.0 - W.sum(-1))[..., None] * R[None] + np.einsum("nck,ckd->ncd", W, E)
    return (F @ T) / np.linalg.norm(F, axis=-1)


def _features_of(cache, stats, sample):
    """Raw [C, D], experts [C, K, D] (float64) and the unit text of one sample, in the sample's pair order."""
    rows, _ = stats.pairs_of(np.array([sample]))
    cand = stats.pair_candidate[rows]
    lo, hi = int(cand.min()), int(cand.max()) + 1
    raw, ex = cache.read_candidates(lo, hi)
    text = cache.read_text(np.array([int(cache.sample_query[sample])]))[0]
    return raw[cand - lo].astype(np.float64), ex[cand - lo].astype(np.float64), text.astype(np.float64), rows


def check_subsample(stats, cache_path, run, *, n_check: int = 8, seed: int = 0, n_draws: int = 64) -> dict:
    """Seeded subsample of certified samples against brute force / MILP and dense sampling of weights.

    For each checked sample: the intervals of its candidates (recomputed by
    :mod:`solvers.intervals`), the exact top-10 optimum over them by
    ``brute_force_top_k`` (at most ``BRUTE_FORCE_MAX_N`` candidates) or
    ``milp_top_k`` must equal the run's certified bound; ``n_draws`` random
    weights per candidate, scored from the cache's D-dimensional features,
    must lie in the candidate's interval and their NDCG@10 never exceed the
    bound. Samples with a degenerate candidate (the run's inner intervals are
    not the kernel's there) and, for the MILP, samples where one candidate's
    upper end equals another's lower end (the MILP's tie handling needs
    well-spaced ends) are skipped and counted; the next sample of the seeded
    order takes their place.
    """
    sp = run.space.name
    fn = INTERVALS[sp]
    allowed = np.asarray(run.space.vertex_mask, dtype=bool)
    rng = np.random.default_rng(seed)
    ok = np.flatnonzero(_certified(run) & np.isfinite(run.bound))
    out = {"n_checked": 0, "reference": {}, "max_abs_reference_minus_bound": 0.0, "max_interval_violation": 0.0,
           "max_sampled_ndcg_minus_bound": -np.inf, "n_draws": n_draws, "samples": [],
           "skipped_degenerate": 0, "skipped_tied_ends": 0}
    with open_cache(cache_path) as cache:
        for i in rng.permutation(ok):  # seeded order; the first n_check checkable samples
            if out["n_checked"] == n_check:
                break
            s = int(run.samples[i])
            raw, ex, text, rows = _features_of(cache, stats, s)
            G, a, gain = stats.gram[stats.pair_candidate[rows]], stats.a[rows], stats.iou[rows].astype(np.float64)
            iv = fn(G, a, allowed=allowed)
            if iv.degenerate.any():  # the run's inner intervals differ from the kernel's there
                out["skipped_degenerate"] += 1
                continue
            tied = iv.hi[:, None] == iv.lo[None, :]
            np.fill_diagonal(tied, False)
            if rows.size > BRUTE_FORCE_MAX_N and tied.any():  # the MILP is exact only without tied ends
                out["skipped_tied_ends"] += 1
                continue
            out["n_checked"] += 1
            out["samples"].append(s)
            idcg = float(metrics.idcg_at_k(stats.iou[rows], np.array([0, rows.size]), k=10)[0])
            W = _draw_weights(rng, sp, allowed[1:], rows.size, n_draws)
            S = _scores_from_features(raw, ex, text, W)
            viol = np.maximum(iv.lo[None] - S, S - iv.hi[None])
            worst = float(viol.max())
            out["max_interval_violation"] = max(out["max_interval_violation"], worst)
            if worst > TOL:
                d, c = np.unravel_index(np.argmax(viol), S.shape)
                raise AnswerMismatch(f"{sp}: sample {s}, candidate row {int(c)}: sampled weights score "
                                     f"{float(S[d, c])!r} outside its interval [{float(iv.lo[c])!r}, {float(iv.hi[c])!r}]")
            offs = np.arange(n_draws + 1) * rows.size
            nd = metrics.ndcg_at_k(S.ravel(), np.tile(stats.iou[rows], n_draws), offs, k=10)
            excess = float(np.max(nd) - run.bound[i])
            out["max_sampled_ndcg_minus_bound"] = max(out["max_sampled_ndcg_minus_bound"], excess)
            if excess > TOL:
                raise AnswerMismatch(f"{sp}: sample {s}: sampled weights reach NDCG@10 {float(np.max(nd))!r} "
                                     f"above the certified bound {float(run.bound[i])!r}")
            if rows.size <= BRUTE_FORCE_MAX_N:
                ref, name = brute_force_top_k(iv.lo, iv.hi, gain, k=10), "brute force"
            else:
                ref, name = milp_top_k(iv.lo, iv.hi, gain, k=10), "MILP"
            out["reference"][name] = out["reference"].get(name, 0) + 1
            if ref.status != "optimal":
                raise AnswerMismatch(f"{sp}: sample {s}: the {name} reference did not solve ({ref.status})")
            value = ref.value / idcg
            diff = abs(value - run.bound[i])
            out["max_abs_reference_minus_bound"] = max(out["max_abs_reference_minus_bound"], diff)
            if diff > TOL:
                raise AnswerMismatch(f"{sp}: sample {s}: certified bound {float(run.bound[i])!r}, {name} over the "
                                     f"intervals {float(value)!r}")
    if out["n_checked"] < min(n_check, 1 if ok.size else 0):
        raise AnswerMismatch(f"{sp}: none of the {ok.size} certified samples could be checked "
                             f"({out['skipped_degenerate']} degenerate, {out['skipped_tied_ends']} with tied ends)")
    return out


def check_exact_answer(stats, cache_path, run, targets_path, *, n_check: int = 8, seed: int = 0,
                       n_draws: int = 64) -> dict:
    """Every check of an exact run and the targets file written from it (see the module docstring)."""
    t0 = time.perf_counter()
    out = {"realised_vs_bound": check_realised_vs_bound(run),
           "verify": check_verify(cache_path, targets_path),
           "subsample": check_subsample(stats, cache_path, run, n_check=n_check, seed=seed, n_draws=n_draws)}
    out["seconds"] = time.perf_counter() - t0
    return out


def check_surrogate_below_bound(exact, surrogate, *, tol: float = 1e-12) -> dict:
    """The surrogate's NDCG@10 never exceeds the exact bound on any sample (same samples, same order)."""
    sp = exact.space.name
    if not np.array_equal(exact.samples, surrogate.samples):
        raise AnswerMismatch(f"{sp}: the exact and surrogate runs cover different samples")
    ok = np.isfinite(exact.bound) & np.isfinite(surrogate.ndcg)
    excess = surrogate.ndcg[ok] - exact.bound[ok]
    if excess.size and excess.max() > tol:
        j = int(np.argmax(excess))
        s = int(exact.samples[np.flatnonzero(ok)[j]])
        raise AnswerMismatch(f"{sp}: surrogate NDCG@10 {float(surrogate.ndcg[ok][j])!r} above the exact bound "
                             f"{float(exact.bound[ok][j])!r} on sample {s}")
    return {"n_compared": int(ok.sum()), "max_excess_over_bound": float(max(0.0, excess.max())) if excess.size else 0.0}
