"""The QMSR student router (paper Sec. III): model, training, evaluation.

- :class:`Router` (an ``nn.Module``, Eq. 1-5) and :class:`RouterConfig`;
- :func:`train_router` (Eq. 12-16 against the oracle's targets, Eq. 11);
- :func:`save_router` / :func:`load_router` (safetensors + JSON config);
- :func:`evaluate_router` (Table 1 with Raw, best fixed, Uniform and the
  share of the oracle's gain).
"""

from qmsr_oracle.router.evaluate import RouterEvaluation, evaluate_router, oracle_gain_share
from qmsr_oracle.router.io import load_router, save_router
from qmsr_oracle.router.model import Router, RouterConfig, RouterOutput
from qmsr_oracle.router.train import LossWeights, TrainConfig, TrainResult, train_router

__all__ = [
    "Router", "RouterConfig", "RouterOutput",
    "TrainConfig", "LossWeights", "TrainResult", "train_router",
    "save_router", "load_router",
    "RouterEvaluation", "evaluate_router", "oracle_gain_share",
]
