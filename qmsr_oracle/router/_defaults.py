"""The router's training defaults, importable without torch (the command line's help shows them)."""

__all__ = ["DEFAULT_EPOCHS", "DEFAULT_GAMMA", "DEFAULT_PATIENCE", "RANK_LOSSES", "DEFAULT_RANK_LOSS"]

DEFAULT_EPOCHS = 6
DEFAULT_PATIENCE = 2
#: The pairwise scale gamma of the LambdaNDCG@10 rank term (paper Eq. 15; `train --gamma`).
DEFAULT_GAMMA = 10.0

#: The forms of the rank term: ``paper`` (Eq. 15 as written: the mean of the samples' LambdaNDCG@10)
#: and ``raw-normalised`` (each sample's LambdaNDCG@10 divided by its value at Raw, a constant of the
#: step, so that every sample weighs about 1 at Raw however wrong Raw already is; issue 19 §2).
RANK_LOSSES = ("paper", "raw-normalised")
DEFAULT_RANK_LOSS = "paper"
