"""Action spaces of the routing oracle, in one registry.

Every space is a set of per-candidate convex combinations ``lam`` of the
candidate's K+1 unit features (index 0 = Raw):

* ``raw``: ``lam = e_0`` (Raw only);
* ``uniform``: ``W_e = 1/|allowed|`` for every allowed expert, no Raw;
* ``fixed:NAME``: the expert NAME alone (``W_NAME = 1``);
* ``single``: Raw plus one expert per candidate with a strength
  ``rho in [0, 1]`` (``F = (1 - rho) R + rho E_e``, paper Eq. 7);
* ``unrestricted``: Raw plus all allowed experts, ``W`` in the capped simplex
  (paper Eq. 9).

Any space may be restricted to a subset of experts (``--experts A,B``). The
CLI's choices and every "unknown space" message come from ``sorted(SPACES)``.

Every space has a *kind* (:data:`KINDS`), which says how the oracle treats it:
``fixed`` (scored with one action, not searched), ``single`` (searched over
the score segments Raw-to-expert, the surrogate's ``single`` runner, at most
one expert per realised row) and ``unrestricted`` (searched over the convex
hull of Raw and the experts, the ``unrestricted`` runner). A new kind is one
:class:`Kind` entry (its interval kernel in :mod:`solvers.intervals`, its
surrogate runner in :data:`solvers.surrogate.RUNNERS`) and a parser in
:data:`SPACES`; the oracle, ``verify`` and the analyses read these entries.

Examples
--------
>>> s = parse_space("single", ("A", "B", "C"), experts=["C", "A"])
>>> s.name, s.allowed, s.vertex_mask.tolist()
('single', ('A', 'C'), [True, True, False, True])
>>> parse_space("fixed:B", ("A", "B")).fixed_lam.tolist()
[0.0, 0.0, 1.0]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Space", "SPACES", "SPACE_KIND", "Kind", "KINDS", "kind_of", "parse_space", "space_names", "searched_kinds"]


@dataclass(frozen=True)
class Kind:
    """How the oracle treats the spaces of one kind.

    Attributes
    ----------
    name : str
        The kind's name (``Space.kind``).
    searched : bool
        Whether the oracle searches it (False: every candidate gets the space's one action).
    intervals : str or None
        The score-interval kernel of :mod:`solvers.intervals` (``segment_intervals``,
        ``hull_intervals``) of a searched kind.
    surrogate : str or None
        The surrogate's runner (a key of :data:`solvers.surrogate.RUNNERS`).
    one_expert : bool
        Whether a realised row holds at most one expert (``verify`` checks it).
    """

    name: str
    searched: bool
    intervals: str | None = None
    surrogate: str | None = None
    one_expert: bool = False

    def interval_kernel(self):
        """The kernel function ``(G, a, *, allowed, tol, _checked) -> IntervalResult``."""
        if self.intervals is None:
            raise ValueError(f"space kind `{self.name}` is not searched: it has no score intervals")
        import solvers.intervals  # numpy only; kept out of `import qmsr_oracle.spaces` (the CLI's help)

        return getattr(solvers.intervals, self.intervals)


KINDS = {
    "fixed": Kind("fixed", searched=False),
    "single": Kind("single", searched=True, intervals="segment_intervals", surrogate="single", one_expert=True),
    "unrestricted": Kind("unrestricted", searched=True, intervals="hull_intervals", surrogate="unrestricted"),
}


def searched_kinds() -> tuple[str, ...]:
    """The kinds the oracle searches, in registry order (the analyses' games are over these)."""
    return tuple(name for name, kind in KINDS.items() if kind.searched)


@dataclass(frozen=True, eq=False)
class Space:
    """A parsed action space.

    Attributes
    ----------
    name : str
        Canonical name (``raw``, ``uniform``, ``fixed:NAME``, ``single``, ``unrestricted``).
    kind : str
        ``"fixed"`` (one action for every candidate), ``"single"`` (one expert per
        candidate, Eq. 7) or ``"unrestricted"`` (Raw and the experts mixed in the
        capped simplex, Eq. 9); the last two are also the names of the
        surrogate's runners (:data:`solvers.surrogate.RUNNERS`).
    experts : tuple of str
        All K expert names of the cache, in its order.
    allowed : tuple of str
        The experts this space may use, in cache order.
    fixed_lam : ndarray [K+1] or None
        The action of a fixed space.
    """

    name: str
    kind: str
    experts: tuple[str, ...]
    allowed: tuple[str, ...]
    fixed_lam: np.ndarray | None = None

    @property
    def vertex_mask(self) -> np.ndarray:
        """bool [K+1]: Raw (always) and the allowed experts."""
        mask = np.zeros(len(self.experts) + 1, dtype=bool)
        mask[0] = True
        for e in self.allowed:
            mask[1 + self.experts.index(e)] = True
        return mask

    @property
    def label(self) -> str:
        """Name with the expert subset when it is not all experts."""
        if self.kind == "fixed" or len(self.allowed) == len(self.experts):
            return self.name
        return f"{self.name}[{','.join(self.allowed)}]"


def _raw(experts, allowed, arg):
    lam = np.zeros(len(experts) + 1)
    lam[0] = 1.0
    return Space("raw", SPACE_KIND["raw"], experts, (), lam)


def _uniform(experts, allowed, arg):
    if not allowed:
        raise ValueError("`--experts`: the `uniform` space needs at least one expert; found none")
    lam = np.zeros(len(experts) + 1)
    for e in allowed:
        lam[1 + experts.index(e)] = 1.0 / len(allowed)
    return Space("uniform", SPACE_KIND["uniform"], experts, allowed, lam)


def _fixed(experts, allowed, arg):
    if arg is None:
        raise ValueError(f"`--space`: `fixed` needs an expert name, as in `fixed:{experts[0]}`; experts: {', '.join(experts)}")
    if arg not in experts:
        raise ValueError(f"`--space`: unknown expert `{arg}` in `fixed:{arg}`; experts: {', '.join(experts)}")
    lam = np.zeros(len(experts) + 1)
    lam[1 + experts.index(arg)] = 1.0
    return Space(f"fixed:{arg}", SPACE_KIND["fixed"], experts, (arg,), lam)


def _single(experts, allowed, arg):
    return Space("single", SPACE_KIND["single"], experts, allowed)


def _unrestricted(experts, allowed, arg):
    return Space("unrestricted", SPACE_KIND["unrestricted"], experts, allowed)


SPACES = {
    "raw": _raw,
    "uniform": _uniform,
    "fixed": _fixed,
    "single": _single,
    "unrestricted": _unrestricted,
}


#: The kind (a key of :data:`KINDS`) of each registered space.
SPACE_KIND = {"raw": "fixed", "uniform": "fixed", "fixed": "fixed", "single": "single", "unrestricted": "unrestricted"}


def kind_of(label: str) -> Kind:
    """The :class:`Kind` of a space's name or label (``single``, ``single[A,B]``, ``fixed:NAME``, ``raw``).

    >>> kind_of("single[A,C]").one_expert, kind_of("fixed:B").searched
    (True, False)
    """
    base = str(label).split("[", 1)[0].partition(":")[0]
    if base not in SPACE_KIND:
        raise ValueError(f"`--space`: unknown space `{label}`; choose one of {', '.join(space_names())}")
    return KINDS[SPACE_KIND[base]]


def space_names() -> list[str]:
    """Registry names as the CLI shows them (``fixed:NAME`` for the parametric one)."""
    return [("fixed:NAME" if n == "fixed" else n) for n in sorted(SPACES)]


def parse_space(name: str, all_experts, *, experts=None) -> Space:
    """Parse a space name against the cache's experts.

    Parameters
    ----------
    name : str
        ``raw``, ``uniform``, ``fixed:NAME``, ``single`` or ``unrestricted``.
    all_experts : sequence of str
        The cache's expert names (K of them, in order).
    experts : sequence of str or str, optional
        Allowed subset (names, or one comma-separated string); all by default.
    """
    all_experts = tuple(str(e) for e in all_experts)
    if not isinstance(name, str) or not name:
        raise ValueError(f"`--space` must be one of {', '.join(space_names())}; found {name!r}")
    base, _, arg = name.partition(":")
    if base not in SPACES:
        raise ValueError(f"`--space`: unknown space `{name}`; choose one of {', '.join(space_names())}")
    if arg and base != "fixed":
        raise ValueError(f"`--space`: `{base}` takes no `:argument`; found `{name}`")
    if experts is None:
        allowed = all_experts
    else:
        if isinstance(experts, str):
            experts = [e.strip() for e in experts.split(",") if e.strip()]
        unknown = [e for e in experts if e not in all_experts]
        if unknown:
            raise ValueError(f"`--experts`: unknown expert `{unknown[0]}`; the cache's experts are {', '.join(all_experts)}")
        chosen = set(experts)
        allowed = tuple(e for e in all_experts if e in chosen)
    return SPACES[base](all_experts, allowed, arg or None)
