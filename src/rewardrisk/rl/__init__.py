"""The RL layer: networks, rollouts, advantages, the PPO and TRPO optimisers, and the
algorithm table (objective x optimiser). Optimisers know nothing of risk beyond
the advantage channels an objective declares (docs/math.md §4)."""

from rewardrisk.rl.algorithms import ALGORITHMS, OPTIMISERS, Algorithm, custom_algorithm, get_algorithm

__all__ = ["ALGORITHMS", "OPTIMISERS", "Algorithm", "custom_algorithm", "get_algorithm"]
