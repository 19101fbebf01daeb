"""gymnasium wrappers that give any env the task semantics of docs/math.md §1 and the
paper's noisy robots (§5).

    env = TimeRemaining(AbsorbingTermination(env, reward=0.0), horizon=500)

- `TimeRemaining`: the finite horizon T and the feature (T - k) / T appended to the
  observation. Reaching T is a truncation (nothing is bootstrapped there).
- `AbsorbingTermination`: declares that a termination enters an absorbing state paying
  `reward` a step until the horizon; training counts that tail exactly (§1.2).
  A truncation is never a termination.
- `ActionNoise`, `RewardNoise`: the robots' noise (§5): the env receives
  a + Normal(0, a^6) per component, and the reward gets +x or -x with probability
  1/2, x = min(0.5, 0.5 mean(a^6)), a the agent's action.
- `HopperReward`, `MujocoHopperReward`: Hopper's reward re-weighted from the env's own
  reward components, clipped below at 0.5 (so with the reward noise every reward is >= 0).
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from rewardrisk.envs.base import time_remaining


def _agent_action(env, action) -> np.ndarray:
    """The action as the env's bounds allow it (what the noise scales are computed from)."""
    a = np.asarray(action, np.float64)
    space = env.action_space
    return np.clip(a, space.low, space.high) if isinstance(space, spaces.Box) else a


class TimeRemaining(gymnasium.Wrapper):
    """Horizon T: truncates at step T and appends (T - k) / T to a flat Box observation."""

    def __init__(self, env, horizon: int):
        super().__init__(env)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        space = env.observation_space
        if not (isinstance(space, spaces.Box) and len(space.shape) == 1):
            raise ValueError(f"TimeRemaining needs a flat Box observation, got {space}")
        self.horizon = int(horizon)
        self.observation_space = spaces.Box(
            np.append(space.low, 0.0).astype(np.float32),
            np.append(space.high, 1.0).astype(np.float32),
            dtype=np.float32,
        )
        self._time = 0

    def _observe(self, obs):
        return np.append(np.asarray(obs, np.float32), np.float32(time_remaining(self._time, self.horizon)))

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._time = 0
        return self._observe(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._time += 1
        truncated = bool(truncated or (self._time >= self.horizon and not terminated))
        return self._observe(obs), reward, bool(terminated), truncated, info


class AbsorbingTermination(gymnasium.Wrapper):
    """Termination is absorbing: `reward` is paid every step after it until the horizon
    (not simulated; the trainer counts the tail, docs/math.md §1.2)."""

    def __init__(self, env, reward: float = 0.0):
        super().__init__(env)
        if not np.isfinite(reward):
            raise ValueError(f"absorbing reward must be finite, got {reward}")
        self.absorbing_reward = float(reward)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated:
            info = {**info, "absorbing_reward": self.absorbing_reward}
        return obs, reward, terminated, truncated, info


class _Seeded(gymnasium.Wrapper):
    """A wrapper with its own random stream, reseeded whenever the env is."""

    def __init__(self, env, stream: int):
        super().__init__(env)
        self._stream = stream
        self._rng = np.random.default_rng([stream])

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng([seed, self._stream])
        return self.env.reset(seed=seed, options=options)


class ActionNoise(_Seeded):
    """The env receives a + eps, eps ~ Normal(0, a^6) per component (std |a|^3)."""

    def __init__(self, env):
        super().__init__(env, stream=1)

    def step(self, action):
        a = _agent_action(self.env, action)
        noisy = a + np.abs(a) ** 3 * self._rng.standard_normal(a.shape)
        space = self.action_space
        assert isinstance(space, gymnasium.spaces.Box)  # the noisy robots' actions are continuous
        return self.env.step(np.clip(noisy, space.low, space.high).astype(np.float32))


class RewardNoise(_Seeded):
    """r + s x, s = +-1 with probability 1/2, x = min(cap, cap mean(a^6)); a the agent's action."""

    def __init__(self, env, cap: float = 0.5):
        super().__init__(env, stream=2)
        self.cap = float(cap)

    def step(self, action):
        a = _agent_action(self.env, action)
        obs, reward, terminated, truncated, info = self.env.step(action)
        x = min(self.cap, self.cap * float(np.mean(a**6)))
        sign = 1.0 if self._rng.random() < 0.5 else -1.0
        return obs, float(reward) + sign * x, terminated, truncated, info


class HopperReward(gymnasium.Wrapper):
    """PyBullet Hopper's reward from its components (docs/math.md §5):

        2 alive + 1.5 progress - 1.5 mean|a v| - 0.05 mean(a^2) + joints-at-limit + feet-collision,

    clipped below at `floor` (0.5). PyBullet's own electricity cost is
    -2 mean|a v| - 0.1 mean(a^2), with a the action the env received."""

    def __init__(self, env, floor: float = 0.5):
        super().__init__(env)
        self.floor = float(floor)

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        # PyBullet's walker keeps the step's reward components
        alive, progress, electricity, joints_at_limit, feet_collision = self.env.unwrapped.rewards  # type: ignore[attr-defined]
        stall = float(np.mean(np.square(np.asarray(action, np.float64))))
        work = -(electricity + 0.1 * stall) / 2.0  # mean |a v|
        reward = 2.0 * alive + 1.5 * progress - 1.5 * work - 0.05 * stall + joints_at_limit + feet_collision
        return obs, max(self.floor, float(reward)), terminated, truncated, info


class MujocoHopperReward(gymnasium.Wrapper):
    """The same re-weighting on MuJoCo's Hopper-v5 components (its `info`):
    2 survive + 1.5 forward + 0.5 ctrl (MuJoCo has no electricity term; the control
    cost is halved as PyBullet's stall-torque cost is), clipped below at `floor`."""

    def __init__(self, env, floor: float = 0.5):
        super().__init__(env)
        self.floor = float(floor)

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        reward = 2.0 * info["reward_survive"] + 1.5 * info["reward_forward"] + 0.5 * info["reward_ctrl"]
        return obs, max(self.floor, float(reward)), terminated, truncated, info
