"""qmsr-oracle: the privileged ranking oracle of QMSR as a toolkit.

Public API (everything else is private). The names are loaded on first use
(PEP 562), so that ``import qmsr_oracle.cli`` and ``qmsr-oracle --help``
import neither h5py nor scipy nor torch.
"""

import importlib

_EXPORTS = {
    "qmsr_oracle.cache": ("CacheError", "CacheReader", "CacheWriter", "open_cache", "write_cache"),
    "qmsr_oracle.stats": ("Stats", "load_stats", "read_stats", "reduce_cache", "write_stats"),
    "qmsr_oracle.oracle": ("OracleRun", "distillation_targets", "solve_space", "solve_spaces"),
    "qmsr_oracle.execution": ("Execution",),
    "qmsr_oracle.spaces": ("SPACES", "Space", "parse_space"),
    "qmsr_oracle.targets": ("Targets", "read_targets", "write_targets"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [name for names in _EXPORTS.values() for name in names]
__version__ = "0.1.0"


def __getattr__(name):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'qmsr_oracle' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
