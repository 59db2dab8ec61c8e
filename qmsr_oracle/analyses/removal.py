"""Expert removal: leave-one-out values and greedy removal / addition curves.

For the subset game :math:`v(S)` of :mod:`._game` (the oracle's mean NDCG@10
when only the experts :math:`S` may be used, :math:`v(\\emptyset)` = Raw):

* ``full`` = :math:`v(\\text{all})`;
* ``leave_one_out[e]`` = :math:`v(\\text{all} \\setminus \\{e\\})`;
* backward elimination: from all K experts, repeatedly remove the expert
  whose removal costs least (the largest :math:`v` after removal; ties to the
  earlier expert in cache order), K steps down to Raw alone;
* forward selection: from Raw, repeatedly add the expert that gains most,
  K steps up to all experts.

The paper's Sec. IV-E describes progressive removal in one sentence; these
curves give it for any cache and either space. Each step solves the oracle
of every candidate subset (``K (K + 1) / 2`` subsets per curve, shared with
the leave-one-out values), with the reuse of :mod:`._game`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from qmsr_oracle.analyses._game import GAME_SPACES, SubsetGame

__all__ = ["RemovalCurves", "expert_removal", "removal_curves"]


@dataclass(frozen=True)
class RemovalCurves:
    """Removal curves of one space.

    Attributes
    ----------
    space : str
    players : tuple of str
    full : float
        :math:`v` with every expert.
    raw : float
        :math:`v(\\emptyset)` (Raw).
    leave_one_out : dict of str to float
    backward : list of (str, float)
        ``(removed expert, v after the removal)``, K entries, the last one Raw.
    forward : list of (str, float)
        ``(added expert, v after the addition)``, K entries, the last one ``full``.
    counts : dict
        ``subsets_solved``, ``interval_solves``, ``search_solves``, ``closure_solves``, ``seconds``.
    n_bounded : dict
        Per subset, the scored samples whose value is a lower bound (not
        certified; :meth:`SubsetGame.n_bounded`, None for a seeded value):
        ``"full"``, ``"leave_one_out"`` (by expert), ``"backward"`` and
        ``"forward"`` (lists beside the curves).
    """

    space: str
    players: tuple
    full: float
    raw: float
    leave_one_out: dict
    backward: list
    forward: list
    counts: dict = field(default_factory=dict)
    n_bounded: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """The ``--json`` keys of ``analyze removal`` (contract), then the counts.

        Each subset's ``n_bounded`` (issue 20 §4): 0 when every scored sample
        is certified, else how many are lower bounds.
        """
        nb = self.n_bounded
        back, fwd = nb.get("backward", [None] * len(self.backward)), nb.get("forward", [None] * len(self.forward))
        return {"full": self.full,
                "leave_one_out": dict(self.leave_one_out),
                "backward": [{"removed": e, "ndcg@10": v, "n_bounded": n} for (e, v), n in zip(self.backward, back)],
                "forward": [{"added": e, "ndcg@10": v, "n_bounded": n} for (e, v), n in zip(self.forward, fwd)],
                "raw": self.raw, "n_bounded": nb.get("full"),
                "leave_one_out_n_bounded": dict(nb.get("leave_one_out", {})), **self.counts}


def removal_curves(game: SubsetGame, *, progress=None) -> RemovalCurves:
    """Leave-one-out values and the backward and forward greedy curves of ``game``.

    Parameters
    ----------
    game : SubsetGame
    progress : callable, optional
        Called with no argument after every subset evaluated (a progress bar's ``update``).
    """
    tick = progress or (lambda: None)
    K, full = game.K, (1 << game.K) - 1

    def v(mask):
        out = game.value(mask)
        tick()
        return out

    loo = {game.players[i]: v(full & ~(1 << i)) for i in range(K)}
    nb = {"full": game.n_bounded(full), "backward": [], "forward": [],
          "leave_one_out": {game.players[i]: game.n_bounded(full & ~(1 << i)) for i in range(K)}}
    backward, cur = [], full
    while cur:
        best = max((i for i in range(K) if cur >> i & 1), key=lambda i: (v(cur & ~(1 << i)), -i))
        cur &= ~(1 << best)
        backward.append((game.players[best], game.value(cur)))
        nb["backward"].append(game.n_bounded(cur))
    forward, cur = [], 0
    while cur != full:
        best = max((i for i in range(K) if not cur >> i & 1), key=lambda i: (v(cur | 1 << i), -i))
        cur |= 1 << best
        forward.append((game.players[best], game.value(cur)))
        nb["forward"].append(game.n_bounded(cur))
    return RemovalCurves(space=game.space, players=game.players, full=game.v_all, raw=game.v_raw,
                         leave_one_out=loo, backward=backward, forward=forward, counts=game.counts(), n_bounded=nb)


def expert_removal(stats, *, solver="exact", split="test", experts=None, spaces=GAME_SPACES, reuse=True,
                   execution=None, rng=0, progress=False, games=None, options=None) -> dict:
    """Removal curves of each space in ``spaces`` (``analyze removal``).

    Parameters
    ----------
    games : dict, optional
        Receives the :class:`SubsetGame` of each space (keyed by space), to
        play on (``report all`` computes the Shapley values on the
        ``unrestricted`` one, its memoised subsets included).
    options : dict, optional
        The surrogate's options (:class:`SubsetGame`'s ``options``).

    Returns
    -------
    dict of str to RemovalCurves
        Keyed by space name.
    """
    from qmsr_oracle._util.progress import progress_bar  # start-up cost: tqdm, not for --help

    out = {}
    for space in spaces:
        t0 = time.perf_counter()
        game = SubsetGame(stats, space=space, solver=solver, split=split, players=experts, reuse=reuse,
                          execution=execution, rng=rng, options=options)
        K = game.K
        with progress_bar(total=K + K * (K + 1), desc=f"removal {space}", unit="subset",
                          enable=progress) as bar:
            curves = removal_curves(game, progress=bar.update)
        curves.counts["seconds"] = time.perf_counter() - t0
        out[space] = curves
        if games is not None:
            games[space] = game
    return out
