"""The options of the surrogate oracle: one frozen, validated value.

:func:`solvers.surrogate.solve_surrogate` takes its options as keyword
arguments, checks them into a :class:`SurrogateOptions` and hands that one
value to the runners of both action spaces (no dict of settings, no long
tuple). The annealing schedule of :math:`\\gamma` and whether the ``tol``
stop applies follow from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solvers._validate import check_int, check_real

__all__ = ["SurrogateOptions"]


@dataclass(frozen=True)
class SurrogateOptions:
    """Validated options of :func:`~solvers.surrogate.solve_surrogate`.

    Every field is the keyword argument of the same name there (meaning and
    default); construction checks them with the same messages.

    Attributes
    ----------
    gamma : float
        Pairwise score scale :math:`\\gamma` (> 0) of Eq. 15.
    gamma_final : float or None
        End of the geometric annealing of :math:`\\gamma` (None: constant).
    max_iter : int
        Gradient steps per restart (>= 0).
    lr : float
        Adam step size (> 0).
    restarts : int
        Extra runs from random starts (>= 0).
    tol : float
        Stop when no weight moved by more than ``tol`` in a step (>= 0).
    k : int
        Cut-off of NDCG@k and of the truncation.
    truncate : bool
        LambdaMART truncation (pairs with a member in the current top k).
    batch_size : int
        Samples optimised together (>= 1).
    switch_every : int
        ``single``: steps between block updates of the expert choices (>= 1).
    max_rounds : int
        ``single``: rounds of re-choosing per block update (>= 1).
    vertex_starts : bool
        Also run from every allowed expert vertex (all candidates on that
        expert), after the run from Raw and before the random restarts.
    track_loss : bool
        Record the loss of every iterate in the history (a softplus per
        pair and step; without it ``history["loss"]`` is NaN). The
        iterates do not depend on it.
    """

    gamma: float = 500.0
    gamma_final: float | None = None
    max_iter: int = 150
    lr: float = 0.2
    restarts: int = 0
    tol: float = 1e-9
    k: int = 10
    truncate: bool = True
    batch_size: int = 256
    switch_every: int = 5
    max_rounds: int = 3
    vertex_starts: bool = False
    track_loss: bool = True

    def __post_init__(self):
        put = object.__setattr__
        put(self, "gamma", check_real(self.gamma, "gamma", low=0.0, strict=True))
        if self.gamma_final is not None:
            put(self, "gamma_final", check_real(self.gamma_final, "gamma_final", low=0.0, strict=True))
        put(self, "lr", check_real(self.lr, "lr", low=0.0, strict=True))
        for name, low in (("max_iter", 0), ("restarts", 0), ("batch_size", 1), ("switch_every", 1),
                          ("max_rounds", 1)):
            put(self, name, check_int(getattr(self, name), name, low=low))
        put(self, "tol", check_real(self.tol, "tol", low=0.0))
        put(self, "k", check_int(self.k, "k", low=1))
        put(self, "truncate", bool(self.truncate))
        put(self, "vertex_starts", bool(self.vertex_starts))
        put(self, "track_loss", bool(self.track_loss))

    @property
    def can_stop(self) -> bool:
        """Whether the ``tol`` stop applies (not while :math:`\\gamma` is annealed)."""
        return self.gamma_final is None or self.gamma_final == self.gamma

    def gamma_schedule(self) -> np.ndarray:
        """:math:`\\gamma_t` for the steps ``t = 0 .. max_iter``, float64 [max_iter + 1].

        Constant ``gamma``, or the geometric schedule
        :math:`\\gamma (\\gamma_{final}/\\gamma)^{t/T}` with ``T = max_iter``.
        """
        gamma, gamma_final, max_iter = self.gamma, self.gamma_final, self.max_iter
        if gamma_final is None or max_iter == 0:
            return np.full(max_iter + 1, gamma)
        t = np.arange(max_iter + 1) / max_iter
        return gamma * (gamma_final / gamma) ** t
