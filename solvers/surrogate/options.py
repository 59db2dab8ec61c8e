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

__all__ = ["SurrogateOptions", "SURROGATE_PRESETS", "TUNABLE", "surrogate_preset"]


@dataclass(frozen=True)
class SurrogateOptions:
    """Validated options of :func:`~solvers.surrogate.solve_surrogate`.

    Every field is the keyword argument of the same name there (meaning and
    default); construction checks them with the same messages.

    The defaults (issue 20): the run from Raw and two seeded random
    restarts, 40 steps each. One run from Raw (the paper's method, the
    ``paper`` preset of :data:`SURROGATE_PRESETS`) stalls on worlds whose
    experts sit far from Raw (0.89 / 0.92 of the exact optimum in
    ``docs/results/surrogate.md``); the restarts reach at least 0.95 of it
    there and on the paper's regime, in fewer gradient steps than the
    paper's 150 (``docs/results/surrogate.md`` has the study).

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
    max_iter: int = 40
    lr: float = 0.2
    restarts: int = 2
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

    def as_dict(self) -> dict:
        """Every field by name (the keyword arguments that rebuild this value)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


#: The fields a user tunes from the command line (``--restarts``, ``--max-iter``,
#: ``--gamma``, ``--gamma-final``, ``--lr``, ``--vertex-starts``), in that order.
TUNABLE = ("restarts", "max_iter", "gamma", "gamma_final", "lr", "vertex_starts")

#: Named option sets (``--surrogate NAME``). ``default``: :class:`SurrogateOptions`'
#: defaults. ``paper``: the paper's plain method (one run from Raw, constant
#: :math:`\gamma` = 500, 150 Adam steps of size 0.2), the defaults before
#: issue 20, for comparisons with the paper's numbers.
SURROGATE_PRESETS: dict[str, SurrogateOptions] = {
    "default": SurrogateOptions(),
    "paper": SurrogateOptions(gamma=500.0, gamma_final=None, max_iter=150, lr=0.2, restarts=0,
                              vertex_starts=False),
}


def surrogate_preset(name: str, **overrides) -> SurrogateOptions:
    """The options of preset ``name`` (:data:`SURROGATE_PRESETS`) with ``overrides`` (fields) applied."""
    if name not in SURROGATE_PRESETS:
        raise ValueError(f"`--surrogate`: unknown preset `{name}`; choose one of {', '.join(SURROGATE_PRESETS)}")
    base = SURROGATE_PRESETS[name].as_dict()
    unknown = sorted(set(overrides) - set(base))
    if unknown:
        raise ValueError(f"`{unknown[0]}` is not an option of the surrogate")
    return SurrogateOptions(**{**base, **overrides})
