"""Result types of the top-k family: one frozen dataclass per kind of answer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SeparationResult", "TopKBatchResult", "TopKResult"]


@dataclass(frozen=True, eq=False)
class TopKResult:
    """Best reachable top-k list of one sample.

    Attributes
    ----------
    status : str
        ``"optimal"`` (certified), or ``"node_limit"`` (the search stopped at
        ``max_nodes``; ``order`` is the best list found, reachable, and
        ``value`` a lower bound of the optimum).
    value : float
        DCG@k of ``order``: :math:`\\sum_p g_{a_p} / \\log_2(p + 2)`.
    order : ndarray of int64, shape (min(k, n),)
        The top list, candidate indices of the sample.
    n_nodes : int
        Search nodes visited (:func:`milp_top_k`: 1; :func:`brute_force_top_k`:
        permutations checked).
    """

    status: str
    value: float
    order: np.ndarray
    n_nodes: int

    @property
    def solution(self) -> np.ndarray:
        """Alias of ``order`` (the family's common field name)."""
        return self.order


@dataclass(frozen=True, eq=False)
class TopKBatchResult:
    """Best reachable top-k lists of many samples (ragged).

    Attributes
    ----------
    status : ndarray of str, shape (n_samples,)
        Per-sample :attr:`TopKResult.status`.
    value : ndarray of float64, shape (n_samples,)
        Per-sample best DCG@k.
    order_offsets : ndarray of int64, shape (n_samples + 1,)
        Sample ``s`` owns ``order[order_offsets[s]:order_offsets[s + 1]]``.
    order : ndarray of int64
        Concatenated top lists, indices local to each sample.
    n_nodes : ndarray of int64, shape (n_samples,)
    """

    status: np.ndarray
    value: np.ndarray
    order_offsets: np.ndarray
    order: np.ndarray
    n_nodes: np.ndarray

    @property
    def solution(self) -> np.ndarray:
        """Alias of ``order``."""
        return self.order


@dataclass(frozen=True, eq=False)
class SeparationResult:
    """Target scores realising a top list with a common margin.

    Attributes
    ----------
    status : str
        ``"separated"`` (every step has margin ``value`` or more),
        ``"tied"`` (some steps are forced to equal scores by a tight pair,
        see the module notes; the index tie-break orders them), or
        ``"not_separated"`` (floating point could not represent the margin:
        the realised order of ``solution`` differs from ``order``).
    value : float
        The margin :math:`\\delta` used on every unforced step
        (``fraction * free_margin``; 0 when no step constrains it).
    solution : ndarray of float64, shape (n,)
        Target scores, :math:`l_i \\le t_i \\le h_i`.
    max_margin : float
        The widest common margin over *all* steps, :math:`\\delta^\\star`:
        0 when a step is forced to a tie, ``inf`` when nothing needs
        separating (``n <= 1``).
    free_margin : float
        The widest common margin over the unforced steps (equal to
        ``max_margin`` when nothing is tied).
    n_forced : int
        Number of forced (tied) steps, unlisted items' steps included.
    """

    status: str
    value: float
    solution: np.ndarray
    max_margin: float
    free_margin: float
    n_forced: int
