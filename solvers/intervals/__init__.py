"""Per-candidate score intervals over the routing action sets, in Gram form.

For one (sample, candidate) pair the fused feature of paper Eq. 9 is
:math:`F(\\lambda) = \\sum_i \\lambda_i f_i` with the K+1 unit features
:math:`f_0 = \\hat R_c` (Raw) and :math:`f_e = \\hat E_{c,e}` and
:math:`\\lambda = (1 - \\sum_e W_{c,e}, W_{c,1}, \\dots, W_{c,K})` in the
probability simplex. Its score (paper Eq. 10) depends on the features only
through the Gram :math:`G_{ij} = f_i^\\top f_j` and :math:`a_i = f_i^\\top
\\hat T`:

.. math::

    \\cos(\\lambda) = \\frac{a^\\top\\lambda}{\\sqrt{\\lambda^\\top G \\lambda}} .

The reachable scores of a candidate form (up to the degenerate case below)
the interval ``[lo, hi]``:

* ``hi`` is the norm of the projection of :math:`\\hat T` onto the cone
  spanned by the allowed features when some allowed vertex cosine is
  positive, :math:`hi = \\sqrt{1 - \\min_{\\lambda \\ge 0}
  \\|V\\lambda - \\hat T\\|^2}` (a non-negative least squares problem, solved
  in Gram form by :func:`nnls_gram_batch`); otherwise the cosine is
  non-positive on the whole cone, :math:`-\\cos` is quasi-concave there and
  ``hi`` is the best vertex.
* ``lo`` is the same with :math:`-\\hat T`; when every allowed vertex cosine
  is positive, ``cos`` is quasi-concave on the simplex (its super-level sets
  are second-order cones) and ``lo`` is the worst vertex.

The single-expert space (paper Eqs. 7-8: Raw plus one expert with strength
:math:`\\rho \\in [0, 1]`) is the union of the K Raw-expert segments; each has
a closed form (:func:`segment_intervals`) and every segment contains Raw, so
the union is an interval.

If the origin lies in the convex hull of the allowed features the fused
feature vanishes somewhere, the cosine is undefined there and the reachable
set may be two disjoint pieces; such rows are flagged ``degenerate`` (``lo``
and ``hi`` are still the infimum and supremum over the points where the
cosine is defined).

The package: ``_api`` (the public functions: input checks, then the path
chosen by ``compiled``), ``_reference`` (the numpy reference: batched NNLS,
the hull and segment kernels), ``_rows`` (its row-deterministic sums and
products), ``_compiled`` (the same per row, compiled with numba, bit for bit;
imported only when a compiled path runs) and ``_result`` (the result types
and statuses both paths share).

References
----------
.. [1] C. L. Lawson and R. J. Hanson, *Solving Least Squares Problems*,
   Prentice-Hall, 1974, ch. 23 (the active-set NNLS algorithm, also behind
   ``scipy.optimize.nnls``).

Examples
--------
>>> import numpy as np
>>> G = np.array([[1.0, 0.0], [0.0, 1.0]])      # Raw and one orthogonal expert
>>> a = np.array([0.6, 0.0])                     # text: cos 0.6 with Raw, 0 with the expert
>>> res = hull_intervals(G, a)
>>> float(res.lo[0]), float(res.hi[0])
(0.0, 0.6)
>>> res = hull_intervals(G, np.array([0.6, 0.8]))
>>> round(float(res.hi[0]), 12), np.round(res.lam_hi[0], 6)
(1.0, array([0.428571, 0.571429]))
"""

from solvers.intervals._api import (bilinear_rows, hull_intervals, nnls_gram_batch, score_of, score_rows, segment_intervals,
                                    validate_gram_batch)
from solvers.intervals._reference import reference_sums, segment_origin_dist2
from solvers.intervals._rows import _dot as dot_rows
from solvers.intervals._result import STATUS_MAX_ITER, STATUS_OPTIMAL, IntervalResult, NNLSResult

__all__ = [
    "IntervalResult",
    "NNLSResult",
    "STATUS_MAX_ITER",
    "STATUS_OPTIMAL",
    "hull_intervals",
    "nnls_gram_batch",
    "score_of",
    "score_rows",
    "dot_rows",
    "bilinear_rows",
    "validate_gram_batch",
    "segment_intervals",
    "segment_origin_dist2",
    "reference_sums",
]
