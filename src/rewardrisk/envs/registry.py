"""The environments by name; aliases are resolved here and nowhere else.

- the JAX-native envs (`ENVS`): bandit, point-reacher, noisy-point-reacher, garden, bridge,
  and the paper's noisy robots simulated by Brax, hopper-brax and walker-brax (the `brax`
  extra; `backend=` positional, generalized or mjx);
- the paper's noisy robots (`ROBOTS`, gymnasium envs on the host): hopper, walker
  (PyBullet), hopper-mujoco, walker-mujoco;
- the trading task on real prices (`envs.trading`, JAX-native): trading-spy, trading-eurusd,
  and `trading:PATH` for a user's price file (loader and env options as keyword arguments);
- every Brax env as `brax:NAME` and every gymnax id as `gymnax:ID`, in the compiled path
  (`envs.suites`; keyword arguments: Brax's `episode_length` and the env's own, gymnax's
  `params` table and `gymnax.make`'s);
- any installed gymnasium id as `gym:ID`, e.g. `gym:Pendulum-v1`, or `gym:MODULE:ID` where
  importing MODULE registers ID (gymnasium's form); keyword arguments go to `gymnasium.make`
  (`max_episode_steps` sets the horizon).
"""

from __future__ import annotations

from typing import Any

import gymnasium

from rewardrisk.envs.bandit import Bandit
from rewardrisk.envs.base import FunctionalEnv
from rewardrisk.envs.brax_robots import HopperBrax, WalkerBrax
from rewardrisk.envs.grid import Bridge, Garden
from rewardrisk.envs.host import GYM_PREFIX, ROBOTS, USER_PREFIX, HostEnv, make_robot
from rewardrisk.envs.point_reacher import NoisyPointReacher, PointReacher
from rewardrisk.envs.suites import BRAX_PREFIX, GYMNAX_PREFIX, BraxEnv, GymnaxEnv, make_suite_env, suite_instance
from rewardrisk.envs.trading import PACKAGED as TRADING
from rewardrisk.envs.trading import TRADING_PREFIX, TradingEnv, make_trading
from rewardrisk.errors import RewardRiskError

PREFIXES = (  # (prefix, an example)
    (GYM_PREFIX, "gym:Pendulum-v1"),
    (BRAX_PREFIX, "brax:ant"),
    (GYMNAX_PREFIX, "gymnax:CartPole-v1"),
    (TRADING_PREFIX, "trading:prices.csv"),
)
ENVS = {cls.name: cls for cls in (Bandit, PointReacher, NoisyPointReacher, Garden, Bridge, HopperBrax, WalkerBrax)}
ALIASES = {"mab": "bandit"}


def env_type(name: str) -> type[FunctionalEnv] | type[HostEnv]:
    """The class env `name` is built as, for its declared capabilities, without building it."""
    key = canonical(name)
    if key in ROBOTS or key.startswith(GYM_PREFIX):
        return HostEnv
    if key in TRADING or key.startswith(TRADING_PREFIX):
        return TradingEnv
    if key.startswith(BRAX_PREFIX):
        return BraxEnv
    if key.startswith(GYMNAX_PREFIX):
        return GymnaxEnv
    return ENVS[key]


def canonical(name: str) -> str:
    """The registered name of env `name` (an alias resolved); unknown names list the valid ones."""
    for prefix, example in PREFIXES:
        if name.startswith(prefix):
            if len(name) == len(prefix):
                what = "a price file" if prefix == TRADING_PREFIX else "an id"
                raise RewardRiskError(f"environment {prefix!r} needs {what}, e.g. {example}")
            return name
    key = ALIASES.get(name, name)
    if key not in ENVS and key not in ROBOTS and key not in TRADING:
        valid = ", ".join(sorted(ENVS) + sorted(TRADING) + sorted(ROBOTS))
        raise RewardRiskError(
            f"unknown environment {name!r}; valid: {valid}, trading:PATH for a price file, "
            "brax:NAME or gymnax:ID for a Brax or gymnax env, or gym:ID for any gymnasium id"
        )
    return key


def make(name: str, **kwargs) -> FunctionalEnv | HostEnv:
    """The env called `name` (or an alias), built with its keyword arguments."""
    key = canonical(name)
    try:
        if key.startswith(GYM_PREFIX):
            return HostEnv.from_id(key[len(GYM_PREFIX) :], **kwargs)
        if key.startswith((BRAX_PREFIX, GYMNAX_PREFIX)):
            return make_suite_env(key, **kwargs)
        if key in ROBOTS:
            return make_robot(key, **kwargs)
        if key in TRADING or key.startswith(TRADING_PREFIX):
            return make_trading(key, **kwargs)
        return ENVS[key](**kwargs)
    except TypeError as err:
        raise RewardRiskError(f"environment {key!r} does not take {sorted(kwargs)}: {err}") from None


def as_env(env, *, horizon: int | None = None, gamma: float | None = None, env_params=None) -> FunctionalEnv | HostEnv:
    """Any env a user may hand over: a name (`make`), a functional or host env (as it
    is), a gymnax `Environment` (with `env_params`, else its defaults) or a Brax `Env`
    (`envs.suites`, in the compiled path), a `gymnasium.Env` instance, or a constructor
    returning one (`horizon` for an env without a time limit; `gamma` defaults to `HostEnv`'s)."""
    suite_env = suite_instance(env, env_params)
    if suite_env is not None:
        return suite_env
    if env_params is not None:
        raise RewardRiskError(f"env_params is for a gymnax Environment, got a {type(env).__name__}")
    if isinstance(env, str):
        return make(env)
    if isinstance(env, (FunctionalEnv, HostEnv)):
        return env
    extra: dict[str, Any] = {"horizon": horizon} | ({"gamma": gamma} if gamma is not None else {})
    if isinstance(env, gymnasium.Env):
        return HostEnv.from_instance(env, **extra)
    if callable(env):
        return HostEnv(env, name=USER_PREFIX + getattr(env, "__name__", "env"), **extra)
    raise RewardRiskError(f"env must be a name, a gymnasium.Env or a constructor of one, got {type(env).__name__}")
