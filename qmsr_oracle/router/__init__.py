"""The QMSR student router (paper Sec. III): model, training, evaluation.

- :class:`Router` (an ``nn.Module``, Eq. 1-5) and :class:`RouterConfig`;
- :func:`train_router` (Eq. 12-16 against the oracle's targets, Eq. 11);
- :func:`save_router` / :func:`load_router` (safetensors + JSON config);
- :func:`evaluate_router` (Table 1 with Raw, best fixed, Uniform and the
  share of the oracle's gain);
- :data:`VARIANTS` (:mod:`.variants`: the variants and their behaviour flags);
- :func:`routing_transfer` / :func:`transfer_of_router` (:mod:`.transfer`:
  the routing-transfer study, paper Table 3).

The names are loaded on first use (PEP 562): importing a torch-free part
(``qmsr_oracle.router._defaults``, ``qmsr_oracle.router.variants``, for the
command line's help) imports no torch.
"""

from qmsr_oracle._util.lazy import lazy_exports

_EXPORTS = {
    "qmsr_oracle.router.model": ("Router", "RouterConfig", "RouterOutput"),
    "qmsr_oracle.router.train": ("TrainConfig", "LossWeights", "TrainResult", "train_router"),
    "qmsr_oracle.router.io": ("save_router", "load_router"),
    "qmsr_oracle.router.evaluate": ("RouterEvaluation", "evaluate_router", "oracle_gain_share"),
    "qmsr_oracle.router.variants": ("VARIANTS", "Variant"),
    "qmsr_oracle.router._defaults": ("DEFAULT_EPOCHS", "DEFAULT_GAMMA", "DEFAULT_PATIENCE", "RANK_LOSSES", "DEFAULT_RANK_LOSS"),
    "qmsr_oracle.router.transfer": ("TransferResult", "routing_transfer", "transfer_of_router"),
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
