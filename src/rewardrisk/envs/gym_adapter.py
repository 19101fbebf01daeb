"""gymnasium adapter: the very same JAX dynamics behind the gymnasium.Env API.

`import rewardrisk` registers `rewardrisk/Bandit-v0`, `rewardrisk/PointReacher-v0`
and `rewardrisk/NoisyPointReacher-v0`, so peers (SB3, ...) run our dynamics.

Reaching the horizon is reported as `terminated`, not `truncated`: the task is
finite-horizon with the time remaining in the observation, so nothing follows
the horizon (SPEC 1), and peers that bootstrap on truncation (SB3) would
otherwise see a different task.
"""

from __future__ import annotations

import gymnasium
import jax
import numpy as np
from gymnasium import spaces

from rewardrisk.envs import ENVS, Box, make

GYM_IDS = {
    "bandit": "rewardrisk/Bandit-v0",
    "point-reacher": "rewardrisk/PointReacher-v0",
    "noisy-point-reacher": "rewardrisk/NoisyPointReacher-v0",
}


class GymnasiumEnv(gymnasium.Env):
    """A functional env as a gymnasium.Env (one instance, numpy in and out)."""

    metadata = {"render_modes": []}

    def __init__(self, env: str):
        self.env = make(env)
        space = self.env.action_space
        if isinstance(space, Box):
            self.action_space = spaces.Box(space.low, space.high, space.shape, np.float32)
        else:
            self.action_space = spaces.Discrete(space.n)
        low, high = self.env.observation_bounds
        self.observation_space = spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)
        self._jit_reset = jax.jit(self.env.reset)
        self._jit_step = jax.jit(self.env.step)
        self._state = None

    def _key(self):
        return jax.random.PRNGKey(int(self.np_random.integers(2**31 - 1)))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        obs, self._state = self._jit_reset(self._key())
        return np.asarray(obs, np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float32 if isinstance(self.env.action_space, Box) else np.int32)
        obs, self._state, reward, terminated, truncated, _ = self._jit_step(self._key(), self._state, action)
        return np.asarray(obs, np.float32), float(reward), bool(terminated) or bool(truncated), False, {}


def register() -> None:
    for name, gym_id in GYM_IDS.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(id=gym_id, entry_point=GymnasiumEnv, kwargs={"env": name}, disable_env_checker=True)


assert set(GYM_IDS) == set(ENVS)
