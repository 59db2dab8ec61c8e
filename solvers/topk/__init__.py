"""Exact top-k search over interval scores, and target scores realising its lists.

The combinatorial core of the oracle. A sample has ``n`` candidates;
candidate ``i`` can reach any score :math:`t_i \\in [l_i, h_i]` independently
of the others (the interval of its action set, paper Eqs. 9-10) and has gain
:math:`g_i \\ge 0` (its IoU). A score vector ranks the candidates by score,
descending, ties broken by candidate index (earlier first), i.e. by the key
:math:`(-t_i, i)`. With discounts :math:`d_p = 1 / \\log_2(p + 2)` the
search solves

.. math::

    \\max_{t \\in \\prod_i [l_i, h_i]} \\ \\mathrm{DCG@k}(t)
    = \\max_{a \\in \\mathcal R} \\sum_{p=0}^{m-1} g_{a_p} d_p ,
    \\qquad m = \\min(k, n),

where :math:`\\mathcal R` is the set of *reachable* top lists
:math:`a = (a_0, \\dots, a_{m-1})`: those that are the first ``m`` entries of
the ranking of some ``t`` in the box. Dividing by IDCG@k gives the exact
NDCG@k oracle value of the sample (the metric of the paper's Sec.
"Implementation details"; the paper's oracle optimises the LambdaNDCG@10
surrogate of Eq. 15 instead, whose value is a lower bound of this one).

Modules: ``search`` (:func:`solve_top_k`, :func:`solve_top_k_batch`: the
branch and bound; ``compiled=`` picks it or its numba twin ``_compiled``,
and a batch's chunks run through the caller's ``map_chunks``), ``ties`` (the exact search when interval ends tie),
``reachability`` (the theorem: which top lists a box allows), ``bounds``
(the search's admissible bounds), ``separation``
(:func:`separation_targets`), ``results`` (the result dataclasses) and
``references`` (:func:`~solvers.topk.references.milp_top_k` and
:func:`~solvers.topk.references.brute_force_top_k`, imported by the tests
only, as :mod:`solvers.convex_checks` is). The reachability theorem with
its proof, the search's rules and why they compose, the tie search and
measured costs: ``docs/theory/exact-oracle.md``.

Examples
--------
>>> import numpy as np
>>> lo = np.array([0.5, 0.0, 0.0])
>>> hi = np.array([0.6, 0.4, 0.55])
>>> res = solve_top_k(lo, hi, np.array([0.0, 1.0, 0.6]), k=2)
>>> res.status, res.order.tolist(), round(res.value, 6)
('optimal', [0, 1], 0.63093)
>>> sep = separation_targets(lo, hi, res.order, k=2)
>>> bool(sep.solution[0] > sep.solution[1] > sep.solution[2])
True
"""

from solvers.topk.results import SeparationResult, TopKBatchResult, TopKResult
from solvers.topk.search import solve_top_k, solve_top_k_batch
from solvers.topk.separation import separation_targets

__all__ = [
    "SeparationResult",
    "TopKBatchResult",
    "TopKResult",
    "separation_targets",
    "solve_top_k",
    "solve_top_k_batch",
]
