"""rewardrisk: risk-averse reinforcement learning with reward-based coherent risk measures.

Layers, bottom to top (each imports only the ones below; README "Layout"):
`errors`, `io` < `risk` (occupancy, measures, objectives) < `envs` < `rl`
(networks, rollouts, advantages, PPO, TRPO, algorithms) < `training` <
`evaluation` < `experiments` < `cli`. The mathematics is in docs/math.md.
"""

from rewardrisk.errors import CoherenceWarning, RewardRiskError
from rewardrisk.risk import measures, objectives

__version__ = "0.1.0"
__all__ = ["measures", "objectives", "CoherenceWarning", "RewardRiskError", "__version__"]
