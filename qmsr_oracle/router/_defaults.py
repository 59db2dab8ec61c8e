"""The router's training defaults, importable without torch (the command line's help shows them)."""

__all__ = ["DEFAULT_EPOCHS", "DEFAULT_PATIENCE"]

DEFAULT_EPOCHS = 6
DEFAULT_PATIENCE = 2
