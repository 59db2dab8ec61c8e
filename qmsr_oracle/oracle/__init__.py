"""Oracle runs: the best ranking an action space allows, and weights reaching it.

For a sample with candidates c and IoU gains :math:`Y_c`, the oracle of a
space :math:`\\mathcal W` solves

.. math::

    \\max_{W_c \\in \\mathcal W\\ \\forall c} \\ \\mathrm{NDCG@10}\\big(
    (\\cos(F_c(W_c), T))_c ;\\ Y\\big),

(paper Sec. "Privileged Ranking Oracle", Eq. 9-11). Each candidate's weights
are its own and the action set is connected, so the scores a candidate can
reach form an interval ``[lo_c, hi_c]`` (``solvers.intervals``), and the
oracle is a combinatorial search over the top-10 lists those intervals
allow (``solvers.topk``), certified optimal. The optimum is then
realised: target scores with the widest common separation
(``separation_targets``), Raw kept wherever it already satisfies its
constraints, and weights hitting each target by bisection along the path from
Raw to the interval's extreme point (``solvers.realise``).

Degenerate candidates (the origin within ``DEGENERATE_TOL`` of the action
set, e.g. an expert equal to ``-Raw``: the cosine is undefined there and the
reachable scores may be two pieces) get inner scores, reachable and safely
realisable (the Raw-expert segments clear of the origin, and the other
experts' vertices, searched exactly as isolated points,
:mod:`._degenerate`), and the outer interval ``[-1, 1]``; their
list is proven optimal when both searches agree (or when the best weights
known reach the outer bound), else the sample gets the best weights known
(the inner list's realisation, the surrogate's on that sample alone, or Raw:
the largest realised NDCG@10), is bounded by the outer search and is counted
in ``n_degenerate``. The same
check guards intervals whose NNLS hit its iteration limit, and a search
stopped at its node limit proves nothing (``n_uncertified``).

A sample is **certified** only when its list is proven optimal *and* its
realised weights, re-scored, reach the bound (``CERTIFY_TOL``); every other
scored sample is *bounded* (``bound`` an upper bound, ``ndcg`` a lower one).
Gains are divided by the sample's largest IoU before the search (NDCG is
scale-invariant, the search's tolerances are absolute), and every score is
summed row by row in a fixed order, so identical candidates tie exactly and
the lower index ranks first. The behaviour on every edge case is listed in
``docs/theory/edge-cases.md``.

The ``surrogate`` solver is the paper's method (LambdaNDCG@10, Eq. 15): its
value is a lower bound of the exact optimum.

Modules, from the bottom: :mod:`._result` (:class:`OracleRun`, the
tolerances, :func:`finish_run`), :mod:`._fixed`, :mod:`._degenerate`,
:mod:`._exact` (the exact solver's stages), :mod:`._surrogate`,
:mod:`._arrays` (:data:`SOLVERS` and one chunk's body), :mod:`._chunked`
(chunked and streamed solves) and :mod:`._api` (the entry points).
"""

from qmsr_oracle.oracle._api import distillation_targets, solve_space, solve_spaces
from qmsr_oracle.oracle._chunked import solve_chunked, solve_streamed
from qmsr_oracle.oracle._arrays import SOLVERS
from qmsr_oracle.oracle._degenerate import DEGENERATE_TOL
from qmsr_oracle.oracle._result import CERTIFY_TOL, SEPARATION_TOL, OracleRun, finish_run

__all__ = ["OracleRun", "solve_space", "solve_spaces", "distillation_targets", "solve_chunked", "solve_streamed",
           "SOLVERS", "CERTIFY_TOL", "SEPARATION_TOL", "DEGENERATE_TOL", "finish_run"]
