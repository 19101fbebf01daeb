"""rewardrisk: risk-averse reinforcement learning with reward-based coherent risk measures.

Modules, in dependency order: `occupancy`, `measures` (SPEC 1-2) <- `objectives`
(SPEC 3) <- `algos` (SPEC 4) <- `train` <- `experiment` <- `cli`; `envs` (SPEC 5)
are used by `train`, `evaluate` and `optimum`.
"""

from rewardrisk import measures, objectives
from rewardrisk.envs.gym_adapter import register as _register_gymnasium_envs
from rewardrisk.errors import CoherenceWarning, RewardRiskError

_register_gymnasium_envs()

__version__ = "0.1.0"
__all__ = ["measures", "objectives", "CoherenceWarning", "RewardRiskError", "__version__"]
