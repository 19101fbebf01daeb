"""The RL layer: networks, rollouts, advantages, the PPO and TRPO policy updates, the
algorithm table (objective x policy update) and the trained policy every layer plays
(`TrainedPolicy`). Policy updates know nothing of risk beyond the advantage channels an
objective declares (docs/math.md §4)."""

from rewardrisk.rl import host_rollout as _host_rollout  # noqa: F401  (registers the host envs' rollout)
from rewardrisk.rl.algorithms import ALGORITHMS, SETTINGS, UPDATES, Algorithm, custom_algorithm, get_algorithm
from rewardrisk.rl.rollout import Rollout, Segment, make_rollout, rollout_type
from rewardrisk.rl.trained import TrainedPolicy

__all__ = [
    "ALGORITHMS",
    "SETTINGS",
    "UPDATES",
    "Algorithm",
    "Rollout",
    "Segment",
    "TrainedPolicy",
    "custom_algorithm",
    "get_algorithm",
    "make_rollout",
    "rollout_type",
]
