"""gymnasium adapter: the very same JAX dynamics behind the gymnasium.Env API.

`import rewardrisk.envs` registers `rewardrisk/Bandit-v0`, `rewardrisk/PointReacher-v0`,
`rewardrisk/NoisyPointReacher-v0`, `rewardrisk/Garden-v0`, `rewardrisk/Bridge-v0`,
`rewardrisk/HopperBrax-v0` and `rewardrisk/WalkerBrax-v0` (keyword arguments such as `backend=`
go to the env), the trading task `rewardrisk/TradingSPY-v0` and `rewardrisk/TradingEURUSD-v0`,
and the noisy host robots `rewardrisk/NoisyHopperBullet-v0`, `rewardrisk/NoisyWalkerBullet-v0`,
`rewardrisk/NoisyHopperMujoco-v0`, `rewardrisk/NoisyWalkerMujoco-v0` (`noise=False` drops the
noise), so
peers (SB3, ...) run our dynamics; `gymnasium.make("rewardrisk.envs:rewardrisk/Bandit-v0")`
does the import itself. (gymnasium 1.x loads no plugin entry points.)

Reaching the horizon is reported as `terminated`, not `truncated`: the task is
finite-horizon with the time remaining in the observation, so nothing follows
the horizon (docs/math.md §1.2), and peers that bootstrap on truncation (SB3) would
otherwise see a different task. Each id is registered with its horizon as
`max_episode_steps`, so a peer can read the task's horizon from its `TimeLimit`
(`rewardrisk.sb3` does), and `absorbing_reward` is the env's (docs/math.md §1.2).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import numpy as np
from gymnasium import spaces

from rewardrisk.envs.base import Box, FunctionalEnv
from rewardrisk.envs.host import make_robot
from rewardrisk.envs.registry import ENVS, make
from rewardrisk.errors import RewardRiskError

GYM_IDS = {
    "bandit": "rewardrisk/Bandit-v0",
    "point-reacher": "rewardrisk/PointReacher-v0",
    "noisy-point-reacher": "rewardrisk/NoisyPointReacher-v0",
    "garden": "rewardrisk/Garden-v0",
    "bridge": "rewardrisk/Bridge-v0",
    "hopper-brax": "rewardrisk/HopperBrax-v0",
    "walker-brax": "rewardrisk/WalkerBrax-v0",
}
# the trading task on its packaged prices: its horizon (decisions a day) is the data's
TRADING_IDS = {"trading-spy": "rewardrisk/TradingSPY-v0", "trading-eurusd": "rewardrisk/TradingEURUSD-v0"}
# the paper's noisy robots on the host simulators, with their wrappers (noise, Hopper's reward,
# the absorbing fall) and their 500-step time limit: `gymnasium.make(id, noise=False)` drops the noise
ROBOT_IDS = {
    "hopper": "rewardrisk/NoisyHopperBullet-v0",
    "walker": "rewardrisk/NoisyWalkerBullet-v0",
    "hopper-mujoco": "rewardrisk/NoisyHopperMujoco-v0",
    "walker-mujoco": "rewardrisk/NoisyWalkerMujoco-v0",
}
ALL_IDS = {**GYM_IDS, **TRADING_IDS, **ROBOT_IDS}


class GymnasiumEnv(gymnasium.Env):
    """A functional env as a gymnasium.Env (one instance, numpy in and out)."""

    metadata = {"render_modes": []}

    def __init__(self, env: str, **kwargs):
        made = make(env, **kwargs)
        if not isinstance(made, FunctionalEnv):
            raise RewardRiskError(f"{env!r} is already a gymnasium env; use it directly")
        self.env: FunctionalEnv = made
        space = self.env.action_space
        if isinstance(space, Box):
            self.action_space = spaces.Box(space.low, space.high, space.shape, np.float32)
        else:
            self.action_space = spaces.Discrete(space.n)
        low, high = self.env.observation_bounds
        self.observation_space = spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)
        self._jit_reset = jax.jit(self._reset_fn)
        self._jit_step = jax.jit(self._step_fn)
        self._state: Any = None
        self._rng: Any = None
        self.absorbing_reward = float(self.env.absorbing_reward)

    # One compiled call per step: the JAX key travels with the state (no key built per step).
    def _reset_fn(self, key):
        key, k_reset = jax.random.split(key)
        obs, state = self.env.reset(k_reset)
        return key, obs, state

    def _step_fn(self, key, state, action):
        key, k_step = jax.random.split(key)
        obs, state, reward, terminated, truncated, _ = self.env.step(k_step, state, action)
        return key, obs, state, reward, terminated | truncated

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None or self._rng is None:
            self._rng = jax.random.PRNGKey(int(self.np_random.integers(2**31 - 1)))
        self._rng, obs, self._state = self._jit_reset(self._rng)
        return np.asarray(obs, np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if isinstance(self.env.action_space, Box):
            action = np.asarray(action, np.float32)
        else:
            action = np.int32(np.asarray(action).item())  # a Discrete action is one integer
        self._rng, obs, self._state, reward, done = self._jit_step(self._rng, self._state, action)
        obs, reward, done = jax.device_get((obs, reward, done))
        return np.asarray(obs, np.float32), float(reward), bool(done), False, {}


def trading_env(env: str, **kwargs) -> gymnasium.Env:
    """A trading task as a gymnasium env, its time limit the task's horizon (read from its data)."""
    adapted = GymnasiumEnv(env, **kwargs)
    return gymnasium.wrappers.TimeLimit(adapted, adapted.env.horizon)


def robot_env(env: str, noise: bool = True) -> gymnasium.Env:
    """A noisy robot exactly as `rewardrisk train --env NAME` steps it: the time remaining appended,
    truncated at the horizon (`rewardrisk.sb3` ends the task there; SB3's own PPO bootstraps)."""
    return make_robot(env, noise=noise).make_env()


def register() -> None:
    """Every bundled env as a gymnasium id (the Brax and host simulators are imported on `make`)."""
    entries: dict[str, tuple[Any, int | None]] = {
        **{gym_id: (GymnasiumEnv, ENVS[name].horizon) for name, gym_id in GYM_IDS.items()},
        **{gym_id: (trading_env, None) for gym_id in TRADING_IDS.values()},
        **{gym_id: (robot_env, None) for gym_id in ROBOT_IDS.values()},  # their own TimeLimit, inside
    }
    names = {gym_id: name for name, gym_id in ALL_IDS.items()}
    for gym_id, (entry_point, limit) in entries.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(
                id=gym_id,
                entry_point=entry_point,
                kwargs={"env": names[gym_id]},
                disable_env_checker=True,
                max_episode_steps=limit,
            )


assert set(GYM_IDS) == set(ENVS)
