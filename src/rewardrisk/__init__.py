"""rewardrisk: risk-averse reinforcement learning with reward-based coherent risk measures.

Modules, in dependency order: `measures` (SPEC 1-2) <- `objectives` (SPEC 3).
"""

from rewardrisk import measures, objectives
from rewardrisk.errors import CoherenceWarning, RewardRiskError

__version__ = "0.1.0"
__all__ = ["measures", "objectives", "CoherenceWarning", "RewardRiskError", "__version__"]
