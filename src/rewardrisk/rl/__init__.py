"""The RL layer: networks, rollouts, advantages, the PPO and TRPO optimisers, and the
algorithm table (objective x optimiser). Optimisers know nothing of risk beyond
the advantage channels an objective declares (docs/math.md §4)."""

from rewardrisk.rl import host_rollout as _host_rollout  # noqa: F401  (registers the host envs' rollout)
from rewardrisk.rl.algorithms import ALGORITHMS, OPTIMISERS, SETTINGS, Algorithm, custom_algorithm, get_algorithm
from rewardrisk.rl.rollout import Rollout, Segment, make_rollout, rollout_type

__all__ = [
    "ALGORITHMS",
    "OPTIMISERS",
    "SETTINGS",
    "Algorithm",
    "Rollout",
    "Segment",
    "custom_algorithm",
    "get_algorithm",
    "make_rollout",
    "rollout_type",
]
