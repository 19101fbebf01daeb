"""Environments: JAX functional envs (SPEC 5), also registered with gymnasium.

bandit, point-reacher, noisy-point-reacher (continuous actions); garden, bridge
(tabular grid-worlds with discrete actions, `envs.grid`).

`make(name)` returns a functional env; `ENVS` lists the names.
"""

from __future__ import annotations

from rewardrisk.envs.bandit import Bandit
from rewardrisk.envs.base import Box, Discrete, EnvState, FunctionalEnv
from rewardrisk.envs.grid import Bridge, Garden, GridWorld
from rewardrisk.envs.point_reacher import NoisyPointReacher, PointReacher
from rewardrisk.errors import RewardRiskError

ENVS = {cls.name: cls for cls in (Bandit, PointReacher, NoisyPointReacher, Garden, Bridge)}
ALIASES = {"mab": "bandit"}


def make(name: str, **kwargs) -> FunctionalEnv:
    """The env called `name` (or an alias), built with its keyword arguments."""
    key = ALIASES.get(name, name)
    if key not in ENVS:
        raise RewardRiskError(f"unknown environment {name!r}; valid: {', '.join(sorted(ENVS))}")
    try:
        return ENVS[key](**kwargs)
    except TypeError as err:
        raise RewardRiskError(f"environment {key!r} does not take {sorted(kwargs)}: {err}") from None


__all__ = ["ENVS", "make", "Box", "Discrete", "EnvState", "FunctionalEnv", "GridWorld"]
