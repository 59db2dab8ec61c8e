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
(batched Gram-form NNLS and per-candidate score intervals; ``_intervals_compiled``:
the same per row, compiled with numba, bit for bit), ``topk``
(certified top-k search and target scores; ``topk.references``: MILP and
brute-force references, for the tests), ``realise`` (weights hitting target
scores), ``surrogate`` (LambdaNDCG@10, the paper's oracle), ``dcg`` (the
DCG discount, one definition), ``rowsum`` (row-deterministic sums and dot
products), ``convex_checks`` (cvxpy + Clarabel
references, for the tests) and ``_validate`` (the input checks shared by
the ``_<fn>_iv`` helpers).
"""
