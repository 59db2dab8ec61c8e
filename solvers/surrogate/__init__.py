"""LambdaNDCG@10 surrogate oracle: the paper's method (Eq. 9-11 and 15).

For one image-query sample with candidates :math:`c`, IoU gains :math:`Y_c`
and routing weights :math:`W_c`, the fused score of a candidate is (paper
Eq. 9-10, all features unit length)

.. math::

    \\lambda_c = \\big(1 - \\textstyle\\sum_e W_{c,e},\\ W_{c,1}, \\dots, W_{c,K}\\big),
    \\qquad
    S_c = \\frac{a_c^\\top \\lambda_c}{\\sqrt{\\lambda_c^\\top G_c \\lambda_c}},

with :math:`G_c` the Gram matrix of the candidate's K+1 unit features (index
0 Raw) and :math:`a_c` their dot products with the unit text feature. The
weights of all candidates of a sample are optimised jointly by the
LambdaNDCG@10 loss (paper Eq. 15)

.. math::

    \\mathcal L = \\sum_{Y_i > Y_j} |\\Delta\\mathrm{NDCG}_{ij}|\\,
    \\operatorname{softplus}\\!\\big(-\\gamma (S_i - S_j)\\big),
    \\qquad
    |\\Delta\\mathrm{NDCG}_{ij}| = \\frac{|Y_i - Y_j|\\,
    \\big|\\frac{1}{\\log_2(r_i + 2)} - \\frac{1}{\\log_2(r_j + 2)}\\big|}
    {\\mathrm{IDCG@10}},

where :math:`r` are the 0-based ranks of the current ranking (by :math:`S`,
ties broken by candidate index) and IDCG@10 is that of the whole list sorted by
IoU. With truncation (the default) only pairs with at least one member in the
current top 10 count: the LambdaMART convention of LightGBM and XGBoost
(``lambdarank_truncation_level`` / ``lambdarank_pair_method="topk"``;
Burges, "From RankNet to LambdaRank to LambdaMART", 2010). The weights
:math:`|\\Delta\\mathrm{NDCG}_{ij}|` are constants of each step (no gradient
flows through the ranking).

Two action spaces are solved, both from Raw (:math:`W = 0`) and moved only
by the loss's gradients; the best iterate by true NDCG@10 is kept per
sample, so the result is never worse than Raw:

* ``unrestricted`` (paper Eq. 9): Adam steps on :math:`W` (one second
  moment per candidate, so mass moves between experts along the gradient)
  followed by the exact Euclidean projection onto the capped simplex
  (:func:`solvers.projections.project_capped_simplex_torch`);
* ``single`` (the paper's single-expert teacher, Eq. 7): each candidate keeps
  a strength :math:`\\rho_{c,e} \\in [0, 1]` for every expert and a chosen
  expert :math:`e_c`; projected Adam steps on the strengths alternate with
  block updates of the choices (every candidate re-chooses the expert whose
  score gives the lowest loss with the others fixed, a descent step on the
  loss with the step's :math:`|\\Delta\\mathrm{NDCG}|` held fixed).

Modules: ``loss`` (:func:`lambda_ndcg_loss`, Eq. 15: the kernel a
student router trained on the same objective reuses), ``options``
(:class:`SurrogateOptions`), ``unrestricted`` and ``single`` (the two
action spaces' scores and runners), ``iterate`` (Adam with its bounded
step, the best-iterate tracker), ``driver`` (:func:`solve_surrogate`)
and ``_rows`` (softplus of some rows of an array with the whole array's
bits: the incremental rounds of ``single``'s block updates).

References
----------
.. [1] C. J. C. Burges, "From RankNet to LambdaRank to LambdaMART: An
   Overview", Microsoft Research MSR-TR-2010-82, 2010.
.. [2] X. Wang, C. Li, N. Golbandi, M. Bendersky, M. Najork, "The LambdaLoss
   Framework for Ranking Metric Optimization", CIKM 2018 (allRank's
   ``lambdaLoss``; the untruncated loss equals its ``lambdaRank_scheme``).
.. [3] D. P. Kingma and J. Ba, "Adam: A Method for Stochastic
   Optimization", ICLR 2015.
"""

from solvers.surrogate.options import SURROGATE_PRESETS, TUNABLE, SurrogateOptions, surrogate_preset

__all__ = ["RUNNERS", "SURROGATE_PRESETS", "SurrogateOptions", "SurrogateResult", "TUNABLE", "lambda_ndcg_loss",
           "solve_surrogate", "surrogate_preset"]

#: Loaded on first use (PEP 562): they import torch, the options do not (the
#: command line builds its surrogate options from them without loading torch).
_LAZY = {"RUNNERS": "driver", "SurrogateResult": "driver", "solve_surrogate": "driver",
         "lambda_ndcg_loss": "loss"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f"solvers.surrogate.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'solvers.surrogate' has no attribute {name!r}")
