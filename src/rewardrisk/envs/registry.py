"""The built-in environments by name; aliases are resolved here and nowhere else."""

from __future__ import annotations

from rewardrisk.envs.bandit import Bandit
from rewardrisk.envs.base import FunctionalEnv
from rewardrisk.envs.grid import Bridge, Garden
from rewardrisk.envs.point_reacher import NoisyPointReacher, PointReacher
from rewardrisk.errors import RewardRiskError

ENVS = {cls.name: cls for cls in (Bandit, PointReacher, NoisyPointReacher, Garden, Bridge)}
ALIASES = {"mab": "bandit"}


def canonical(name: str) -> str:
    """The registered name of env `name` (an alias resolved); unknown names list the valid ones."""
    key = ALIASES.get(name, name)
    if key not in ENVS:
        raise RewardRiskError(f"unknown environment {name!r}; valid: {', '.join(sorted(ENVS))}")
    return key


def make(name: str, **kwargs) -> FunctionalEnv:
    """The env called `name` (or an alias), built with its keyword arguments."""
    key = canonical(name)
    try:
        return ENVS[key](**kwargs)
    except TypeError as err:
        raise RewardRiskError(f"environment {key!r} does not take {sorted(kwargs)}: {err}") from None
