"""Analyses of the action space (paper Sec. IV-E): which experts are needed, and together.

* :mod:`.removal`: leave-one-out values, backward elimination and forward
  selection curves of the oracle's mean NDCG@10;
* :mod:`.shapley`: Shapley values of the experts, exact or sampled;
* :mod:`.complementarity`: experts harmful alone that the combination needs.

The first two are functions of the subset game of :mod:`._game`.
:data:`ANALYSES` (:mod:`.registry`) is what ``qmsr-oracle analyze`` runs:
each analysis' options, runner and report writer. The routing-transfer
study of a trained router is :mod:`qmsr_oracle.router.transfer`.
"""

from qmsr_oracle.analyses._game import GAME_SPACES, SubsetGame
from qmsr_oracle.analyses.complementarity import complementarity, rescue_events, summarise_events
from qmsr_oracle.analyses.registry import ANALYSES, Analysis
from qmsr_oracle.analyses.removal import RemovalCurves, expert_removal, removal_curves
from qmsr_oracle.analyses.shapley import ShapleyResult, expert_shapley, shapley_exact, shapley_permutation

__all__ = [
    "ANALYSES", "Analysis",
    "GAME_SPACES", "SubsetGame",
    "complementarity", "rescue_events", "summarise_events",
    "RemovalCurves", "expert_removal", "removal_curves",
    "ShapleyResult", "expert_shapley", "shapley_exact", "shapley_permutation",
]
