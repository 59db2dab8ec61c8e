"""qmsr-oracle: the privileged ranking oracle of QMSR as a toolkit.

Public API (everything else is private). The names are loaded on first use
(PEP 562), so that ``import qmsr_oracle.cli`` and ``qmsr-oracle --help``
import neither h5py nor scipy nor torch.
"""

from qmsr_oracle._util.lazy import lazy_exports

_EXPORTS = {
    "qmsr_oracle.cache": ("CacheError", "CacheReader", "CacheWriter", "open_cache", "write_cache"),
    "qmsr_oracle.stats": ("Stats", "load_stats", "read_stats", "reduce_cache", "write_stats"),
    "qmsr_oracle.oracle": ("OracleRun", "distillation_targets", "solve_space", "solve_spaces"),
    "qmsr_oracle.execution": ("Execution",),
    "qmsr_oracle.spaces": ("SPACES", "Space", "parse_space"),
    "qmsr_oracle.targets": ("Targets", "read_targets", "write_targets"),
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
__version__ = "0.1.0"
