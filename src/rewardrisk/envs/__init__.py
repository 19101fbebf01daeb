"""Environments: JAX functional envs (docs/math.md §5), also registered with gymnasium.

bandit, point-reacher, noisy-point-reacher (continuous actions); garden, bridge
(tabular grid-worlds with discrete actions, `envs.grid`); hopper-brax, walker-brax
(the paper's noisy robots simulated by Brax, `envs.brax_robots`); and on the host, any
gymnasium env (`envs.host`: `gym:ID`, a user's env, the noisy robots hopper, walker,
hopper-mujoco, walker-mujoco) with the wrappers of `envs.wrappers`.

`make(name, **kwargs)` returns a functional env; `canonical(name)` resolves an
alias; `ENVS` lists the names. Importing this package registers the gymnasium
ids `rewardrisk/Bandit-v0`, ... (`envs.gym_adapter`);
`gymnasium.make("rewardrisk.envs:rewardrisk/Bandit-v0")` imports it itself.
"""

from __future__ import annotations

from rewardrisk.envs import gym_adapter
from rewardrisk.envs.bandit import Bandit
from rewardrisk.envs.base import Box, Discrete, Env, EnvState, FunctionalEnv, PolicyFamily, TabularModel
from rewardrisk.envs.brax_robots import BraxRobot, HopperBrax, WalkerBrax
from rewardrisk.envs.grid import Bridge, Garden, GridWorld
from rewardrisk.envs.host import ROBOTS, HostEnv
from rewardrisk.envs.point_reacher import NoisyPointReacher, PointReacher
from rewardrisk.envs.registry import ALIASES, ENVS, as_env, canonical, env_type, make
from rewardrisk.envs.rendering import headless_gl

headless_gl()  # MuJoCo's offscreen backend, chosen before MuJoCo is first imported (`envs.rendering`)
gym_adapter.register()

__all__ = [
    "ALIASES",
    "ENVS",
    "ROBOTS",
    "Bandit",
    "Box",
    "BraxRobot",
    "Bridge",
    "Discrete",
    "Env",
    "EnvState",
    "FunctionalEnv",
    "Garden",
    "GridWorld",
    "HopperBrax",
    "HostEnv",
    "NoisyPointReacher",
    "PointReacher",
    "PolicyFamily",
    "TabularModel",
    "WalkerBrax",
    "as_env",
    "canonical",
    "env_type",
    "make",
]
