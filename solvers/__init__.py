"""Pure numerical kernels of qmsr-oracle.

Nothing in this package knows about caches, files or the command line: every
function takes arrays and returns arrays or a frozen result dataclass.

Where each equation of the paper lives (numbers as in the paper; all scores
are computed from the sufficient statistics of a candidate: the Gram ``G``
of its K+1 unit features and their dots ``a`` with the unit text feature):

=========  ======================================  ====================================================
Eq.        what                                    function
=========  ======================================  ====================================================
7          single-expert fusion                    ``intervals.segment_intervals`` (score range over
           F = (1 - rho) R + rho E_e               rho), ``realise.hit_scores`` (the rho hitting a
                                                   target score), ``surrogate.single`` (the
                                                   surrogate's runner)
8, 10      retrieval score S = cos(F, T)           ``intervals.score_of``
9          unrestricted composition, W in the      ``projections.project_capped_simplex`` (and
           capped simplex                          ``_torch``), ``intervals.hull_intervals`` (score
                                                   range, via ``intervals.nnls_gram_batch``),
                                                   ``realise.hit_scores`` (weights hitting a target),
                                                   ``surrogate.unrestricted`` (the surrogate's runner)
11         targets rho*, q* from W*                not a kernel: ``qmsr_oracle.targets``
12-14, 16  the student router's training           not here (a router reuses ``surrogate``)
15         LambdaNDCG@10                           ``surrogate.lambda_ndcg_loss`` (the loss, for a
                                                   router too), ``surrogate.solve_surrogate`` (the
                                                   paper's oracle), ``dcg.discounts`` (its discount)
15, exact  the exact NDCG@10 optimum over the      ``topk.solve_top_k``, ``topk.solve_top_k_batch``,
           scores Eqs. 7-10 allow                  ``topk.separation_targets`` (scores realising it)
=========  ======================================  ====================================================

Modules: ``projections`` (capped simplex, unit interval), ``intervals``
(batched Gram-form NNLS and per-candidate score intervals: a package of
``_api``, the numpy ``_reference`` and its fixed-order ``_rows``, the numba
twin ``_compiled`` and the shared ``_result``), ``topk`` (certified top-k
search and target scores; ``topk._compiled``: its numba twin;
``topk.references``: MILP and brute-force references, for the tests),
``realise`` (weights hitting target scores; ``realise_compiled``: its
bisection in numba), ``ranking`` (the stable per-sample descending sort of
the metrics; ``ranking_compiled``), ``fused_gram`` (the reduction's Grams and
text dots in one pass; ``fused_gram_compiled``: its kernel), ``surrogate``
(LambdaNDCG@10, the paper's oracle), ``dcg`` (the DCG discount, one
definition), ``rowsum`` (row-deterministic sums and dot products),
``exact_dots`` (certified exact Grams and dots), ``ragged`` (the rows of
ragged groups), ``convex_checks`` (cvxpy + Clarabel references, for the
tests), ``_validate`` (the input checks shared by the ``_<fn>_iv`` helpers)
and ``_jit`` (the numba options of every compiled twin and the one table of
sizes from which ``compiled=None`` runs them).

Compiled twins: ``X_compiled.py`` beside its reference ``X.py``, or
``_compiled.py`` inside a family package; each entry point takes
``compiled: bool | None = None`` (True/False force a path, None chooses by
size from ``COMPILED_MIN_SIZE``), and both paths give the same bits.
Compiled modules import numba at their top and are imported inside
functions, when a compiled path first runs. Nothing here starts a pool of
workers: ``topk.solve_top_k_batch`` takes the caller's ``map_chunks``.
"""

from solvers._jit import COMPILED_MIN_SIZE, MinSize, use_compiled  # the one table of sizes (no numba: light)

__all__ = ["COMPILED_MIN_SIZE", "MinSize", "use_compiled"]
