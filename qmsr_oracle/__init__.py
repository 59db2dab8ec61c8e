"""qmsr-oracle: the privileged ranking oracle of QMSR as a toolkit.

Public API (everything else is private):
"""

from qmsr_oracle.cache import CacheError, CacheReader, CacheWriter, open_cache, write_cache
from qmsr_oracle._stats import Stats, load_stats, read_stats, reduce_cache, write_stats
from qmsr_oracle.oracle import OracleRun, solve_space
from qmsr_oracle.spaces import SPACES, Space, parse_space
from qmsr_oracle.targets import Targets, distillation_targets, read_targets, write_targets

__all__ = [
    "CacheError", "CacheReader", "CacheWriter", "open_cache", "write_cache",
    "Stats", "load_stats", "read_stats", "reduce_cache", "write_stats",
    "OracleRun", "solve_space",
    "SPACES", "Space", "parse_space",
    "Targets", "distillation_targets", "read_targets", "write_targets",
]
__version__ = "0.1.0"
