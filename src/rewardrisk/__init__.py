"""rewardrisk: risk-averse reinforcement learning with reward-based coherent risk measures.

Layers, bottom to top (each imports only the ones below; README "Layout"):
`errors`, `io`, `interrupts` < `compute` (devices, programs kept on disk) < `risk`
(occupancy, measures, objectives) < `envs` < `rl` (networks, rollouts, advantages, PPO,
TRPO, algorithms, the trained policy) < `evaluation` < `training` < `experiments`,
`agent`, `sb3` < `cli`. The mathematics is in docs/math.md.
"""

from rewardrisk.errors import CoherenceWarning, RewardRiskError
from rewardrisk.risk import measures, objectives

__version__ = "0.1.0"
__all__ = ["Agent", "measures", "objectives", "CoherenceWarning", "RewardRiskError", "__version__"]


def __getattr__(name):
    # `rewardrisk.Agent` imports JAX, gymnasium and the training stack only when asked for
    if name == "Agent":
        from rewardrisk.agent import Agent

        return Agent
    raise AttributeError(f"module 'rewardrisk' has no attribute {name!r}")
