"""Targets files: the realised oracle weights, as distillation targets.

File layout (HDF5), a contract users' scripts rely on:

* root attributes ``format = "qmsr-targets"``, ``version = 1``, ``space``,
  ``solver``, ``experts`` (all K names of the cache, in its order),
  ``allowed`` (the names the space could use), plus the optional
  ``split``, ``cache``, ``separation_tol``, ``n_tight``, ``certify_tol``,
  ``n_certified``, ``n_bounded`` and ``k`` (the cut-off of ``samples/ndcg@10``
  and ``samples/bound@10``: 10 unless a library call chose another);
* surrogate solver only (optional, absent in files written before issue 20):
  ``surrogate`` (the options preset the options equal, ``default`` or
  ``paper``, else ``custom``) and one attribute per field of
  :class:`solvers.surrogate.SurrogateOptions`, named as there: ``gamma``,
  ``gamma_final`` (NaN: constant gamma), ``max_iter``, ``lr``, ``restarts``,
  ``tol``, ``k``, ``truncate``, ``batch_size``, ``switch_every``,
  ``max_rounds``, ``vertex_starts``, ``track_loss``;
* ``samples/index`` int64 [n]: rows of the cache's samples;
* ``samples/ndcg@10`` float64 [n]: realised NDCG@10 (NaN where unscored);
* ``samples/bound@10`` float64 [n]: exact solver only: a proven upper bound
  of the optimal NDCG@10, the optimum itself where ``samples/certified``
  (NaN where unscored or nothing was proven);
* ``samples/certified`` bool [n] (exact solver only; optional, absent in
  files written before it): the realised weights, re-scored, reach the
  bound (NDCG >= bound - ``certify_tol``); otherwise the sample is *bounded*
  (bound an upper bound, ``samples/ndcg@10`` a lower bound of the optimum);
* ``pairs/offsets`` int64 [n+1]; ``pairs/weights`` float64 [n_pairs, K]
  (W*, each row in the capped simplex); ``pairs/rho`` float64 [n_pairs]
  (row sums); ``pairs/q`` float32 [n_pairs, K] (W*/rho*, zeros where
  rho* = 0); ``pairs/score`` float64 [n_pairs] (cos of the fused feature
  with the text). Pairs follow each sample's rows of ``samples/iou``.

The distillation targets of the paper (Eq. 11) are ``rho*`` and ``q*``.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

import h5py
import numpy as np

__all__ = ["Targets", "targets_of_run", "targets_attrs", "surrogate_attrs", "write_targets", "TargetsStream",
           "read_targets", "TARGETS_FORMAT"]

TARGETS_FORMAT = "qmsr-targets"


@dataclass(frozen=True, eq=False)
class Targets:
    """The fields of a targets file (see the module docstring)."""

    space: str
    solver: str
    experts: tuple[str, ...]
    allowed: tuple[str, ...]
    index: np.ndarray
    ndcg: np.ndarray
    bound: np.ndarray | None
    offsets: np.ndarray
    weights: np.ndarray
    rho: np.ndarray
    q: np.ndarray
    score: np.ndarray
    attrs: dict
    certified: np.ndarray | None = None


def _q_of(weights: np.ndarray, rho: np.ndarray) -> np.ndarray:
    q = np.zeros(weights.shape, dtype=np.float32)
    on = rho > 0
    q[on] = (weights[on] / rho[on, None]).astype(np.float32)
    return q


def _cache_rows(run) -> np.ndarray:
    """The cache's sample rows of a run (its statistics may hold one split, renumbered)."""
    index = getattr(run, "sample_index", None)
    return run.samples if index is None else index


def surrogate_attrs(options: dict, *, json: bool = False) -> dict:
    """The surrogate's options of a run (its ``options``) as the targets file records them.

    ``surrogate``: the preset they equal (``default``, ``paper``) or
    ``custom``; then every :class:`~solvers.surrogate.SurrogateOptions`
    field, the run's value or the default it used. ``gamma_final`` None is
    NaN in the file (``json``: null, for ``--json``).
    """
    from solvers.surrogate.options import SURROGATE_PRESETS, SurrogateOptions

    fields = SurrogateOptions.__dataclass_fields__
    # the oracle does not record the loss history (`oracle._surrogate.solve_group`)
    opts = SurrogateOptions(**{"track_loss": False, **{f: v for f, v in options.items() if f in fields}})
    out = opts.as_dict()
    names = [name for name, p in SURROGATE_PRESETS.items()
             if {**p.as_dict(), "track_loss": False} == out]
    out = {"surrogate": names[0] if names else "custom", **out}
    if out["gamma_final"] is None and not json:
        out["gamma_final"] = float("nan")
    return out


def targets_attrs(run, *, cache_path=None) -> dict:
    """The optional root attributes of the targets file of ``run`` (split, counts, tolerances, cache, k)."""
    from qmsr_oracle.oracle import CERTIFY_TOL, SEPARATION_TOL

    attrs = {"split": run.split, "separation_tol": SEPARATION_TOL, "n_tight": run.n_tight,
             "n_degenerate": run.n_degenerate, "n_uncertified": getattr(run, "n_uncertified", 0),
             "cache": str(cache_path or ""), "k": int(run.options.get("k", 10))}
    if run.certified is not None:
        attrs.update(certify_tol=CERTIFY_TOL, n_certified=run.n_certified, n_bounded=run.n_bounded)
    if run.solver == "surrogate":
        attrs.update(surrogate_attrs(run.options))
    return attrs


def targets_of_run(run, *, cache_path=None) -> Targets:
    """Targets of an :class:`~qmsr_oracle.oracle.OracleRun`."""
    rho = run.weights.sum(axis=1)
    return Targets(space=run.space.label, solver=run.solver, experts=tuple(run.space.experts),
                   allowed=tuple(run.space.allowed), index=_cache_rows(run), ndcg=run.ndcg,
                   bound=run.bound, offsets=run.pair_offsets, weights=run.weights, rho=rho,
                   q=_q_of(run.weights, rho), score=run.scores, attrs=targets_attrs(run, cache_path=cache_path),
                   certified=run.certified)


def _write_head(f, targets: Targets) -> None:
    """Root attributes and per-sample datasets (everything but the per-pair arrays, ``pairs/offsets`` included)."""
    s = h5py.string_dtype()
    f.attrs["format"] = TARGETS_FORMAT
    f.attrs["version"] = 1
    f.attrs["space"] = targets.space
    f.attrs["solver"] = targets.solver
    f.attrs["experts"] = np.array(targets.experts, dtype=s)
    f.attrs["allowed"] = np.array(targets.allowed, dtype=s)
    for key, value in targets.attrs.items():
        f.attrs[key] = value
    f["samples/index"] = np.asarray(targets.index, dtype=np.int64)
    f["samples/ndcg@10"] = np.asarray(targets.ndcg, dtype=np.float64)
    if targets.bound is not None:
        f["samples/bound@10"] = np.asarray(targets.bound, dtype=np.float64)
    if targets.certified is not None:
        f["samples/certified"] = np.asarray(targets.certified, dtype=bool)
    f["pairs/offsets"] = np.asarray(targets.offsets, dtype=np.int64)


def write_targets(targets: Targets, out) -> pathlib.Path:
    """Write ``targets`` to ``out``, replacing it atomically."""
    from qmsr_oracle._util.atomic import atomic_output

    out = pathlib.Path(out)
    with atomic_output(out) as tmp:
        with h5py.File(tmp, "w") as f:
            _write_head(f, targets)
            f["pairs/weights"] = np.asarray(targets.weights, dtype=np.float64)
            f["pairs/rho"] = np.asarray(targets.rho, dtype=np.float64)
            f["pairs/q"] = np.asarray(targets.q, dtype=np.float32)
            f["pairs/score"] = np.asarray(targets.score, dtype=np.float64)
    return out


class TargetsStream:
    """A targets file written chunk by chunk (``solve --out``, issue 12 §4): the file of :func:`write_targets`, bit for bit.

    ``TargetsStream(f, n_pairs, K)`` creates the per-pair datasets of the
    open HDF5 file ``f`` at their final size; :meth:`put` writes a chunk's
    pairs (any rows, any order) with their ``rho`` and ``q`` computed from
    that chunk's weights (row by row: the same values as from the whole
    array); :meth:`finish` writes the attributes and the per-sample datasets
    of the finished run. The caller opens and renames the file
    (:func:`qmsr_oracle._util.atomic.atomic_output`).
    """

    def __init__(self, f, n_pairs: int, K: int):
        n_pairs, K = int(n_pairs), int(K)
        self.f = f
        self.weights = f.create_dataset("pairs/weights", shape=(n_pairs, K), dtype=np.float64)
        self.rho = f.create_dataset("pairs/rho", shape=(n_pairs,), dtype=np.float64)
        self.q = f.create_dataset("pairs/q", shape=(n_pairs, K), dtype=np.float32)
        self.score = f.create_dataset("pairs/score", shape=(n_pairs,), dtype=np.float64)

    def put(self, rows, weights, scores, runs=None) -> None:
        """Pairs ``rows`` of the run get ``weights`` [len(rows), K] and ``scores`` (``runs``: :func:`~qmsr_oracle._util.h5rows.row_runs` of ``rows``)."""
        from qmsr_oracle._util.h5rows import row_runs, write_rows

        weights = np.ascontiguousarray(weights, dtype=np.float64)
        scores = np.ascontiguousarray(scores, dtype=np.float64)
        runs = row_runs(rows) if runs is None else runs
        rho = weights.sum(axis=1)
        write_rows(self.weights, rows, weights, runs)
        write_rows(self.rho, rows, rho, runs)
        write_rows(self.q, rows, _q_of(weights, rho), runs)
        write_rows(self.score, rows, scores, runs)

    def finish(self, run, *, cache_path=None) -> None:
        """The attributes and per-sample datasets of ``run`` (an :class:`~qmsr_oracle.oracle.OracleRun`; its per-pair arrays are not used)."""
        _write_head(self.f, Targets(space=run.space.label, solver=run.solver, experts=tuple(run.space.experts),
                                    allowed=tuple(run.space.allowed), index=_cache_rows(run), ndcg=run.ndcg,
                                    bound=run.bound, offsets=run.pair_offsets, weights=None, rho=None, q=None,
                                    score=None, attrs=targets_attrs(run, cache_path=cache_path),
                                    certified=run.certified))


def _strings(values) -> tuple[str, ...]:
    return tuple(v.decode() if isinstance(v, bytes) else str(v) for v in np.atleast_1d(values))


def read_targets(path) -> Targets:
    """Read a targets file; a malformed one raises ``ValueError`` naming the dataset."""
    path = pathlib.Path(path)
    try:
        f = h5py.File(path, "r")
    except (OSError, FileNotFoundError):
        raise ValueError(f"`{path}`: not a readable HDF5 targets file") from None
    with f:
        if f.attrs.get("format") != TARGETS_FORMAT:
            raise ValueError(f"`{path}`: attribute `format` is not `{TARGETS_FORMAT}`")
        need = ["samples/index", "samples/ndcg@10", "pairs/offsets", "pairs/weights", "pairs/rho", "pairs/q", "pairs/score"]
        for name in need:
            if name not in f:
                raise ValueError(f"`{path}`: missing dataset `{name}`")
        for name in ("space", "solver", "experts", "allowed"):
            if name not in f.attrs:
                raise ValueError(f"`{path}`: missing attribute `{name}`")
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()
                 if k not in ("format", "version", "space", "solver", "experts", "allowed")}
        return Targets(space=str(f.attrs["space"]), solver=str(f.attrs["solver"]),
                       experts=_strings(f.attrs["experts"]), allowed=_strings(f.attrs["allowed"]) if len(np.atleast_1d(f.attrs["allowed"])) else (),
                       index=f["samples/index"][()], ndcg=f["samples/ndcg@10"][()],
                       bound=f["samples/bound@10"][()] if "samples/bound@10" in f else None,
                       offsets=f["pairs/offsets"][()], weights=f["pairs/weights"][()],
                       rho=f["pairs/rho"][()], q=f["pairs/q"][()], score=f["pairs/score"][()], attrs=attrs,
                       certified=f["samples/certified"][()] if "samples/certified" in f else None)
