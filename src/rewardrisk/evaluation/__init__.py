"""The evaluation layer: validation episodes and bootstrap intervals, exact scores (dynamic
programming, closed forms) and the fixed-policy optimum (docs/math.md §6)."""

from rewardrisk.evaluation import host as _host  # noqa: F401  (registers the host envs' evaluation)
from rewardrisk.evaluation.episodes import policy_episodes, run_evaluations

__all__ = ["policy_episodes", "run_evaluations"]
