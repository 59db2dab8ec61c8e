"""Pure numerical kernels of qmsr-oracle.

Nothing in this package knows about caches, files or the command line: every
function takes arrays and returns arrays or a frozen result dataclass.
Modules: ``projections`` (capped simplex, unit interval), ``intervals``
(batched Gram-form NNLS and per-candidate score intervals), ``topk``
(certified top-k search, target scores; ``topk.references``: MILP and
brute-force references), ``dcg`` (the DCG discount),
``realise`` (weights hitting target scores), ``surrogate`` (LambdaNDCG@10,
the paper's oracle) and ``convex_checks`` (cvxpy + Clarabel references).
"""
