"""Risk objectives for Stable-Baselines3: `RiskPPO` (SB3's PPO) and `RiskTRPO` (sb3-contrib's TRPO).

Every objective here is an ordinary policy gradient of its transformed reward R~
(docs/math.md §3), so SB3's own algorithms optimise it once the rollout
buffer's rewards are R~ before advantages are computed:

    from rewardrisk.risk.objectives import MeanRMAD
    from rewardrisk.sb3 import RiskPPO

    model = RiskPPO("MlpPolicy", env, objective=MeanRMAD(lam=0.5))
    model.learn(100_000)

After each rollout the algorithm weighs every step by the discounted occupancy
measure, w = gamma^k / sum gamma^k, k the step's time index within its
episode (counted by the algorithm, so any env works; docs/math.md §1), computes
the objective's batch statistics (J, psi, rho, ...) and replaces each reward r
by R~(r). A step that SB3 bootstraps because its episode was truncated keeps
SB3's gamma V(final observation), V being the critic of R~; a termination ends
the episode. Then advantages and returns are SB3's. `learn`, callbacks,
`save`/`load`, VecEnvs and `predict` are SB3's too.

The logger records, per rollout, `risk/J`, `risk/rmad`, `risk/rcvar` (at the
objective's alpha, else `metric_alpha`) and `risk/objective`, each of the
rewards the algorithm sees (after a VecNormalize, of the normalised ones).

`save` stores the objective with the rest of the model, in SB3's format, which
unpickles on `load`: load only files you trust, as SB3 says of its own.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.vec_env import VecEnvWrapper

from rewardrisk.errors import RewardRiskError, check_alpha
from rewardrisk.risk import measures as m
from rewardrisk.risk import objectives as o
from rewardrisk.risk.occupancy import occupancy_weights

__all__ = ["RiskPPO", "RiskTRPO", "StepClock", "RiskRolloutBuffer"]


class StepClock(VecEnvWrapper):
    """Counts each env's time index within its episode and keeps the rewards of the last step as
    the env returned them (SB3 adds its truncation bootstrap to them afterwards)."""

    def __init__(self, venv):
        super().__init__(venv)
        self.time = np.zeros(self.num_envs, np.int64)
        self.last_time = np.zeros(self.num_envs, np.int64)
        self.last_rewards = np.zeros(self.num_envs, np.float64)

    def reset(self):
        self.time[:] = 0
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.last_time = self.time.copy()
        self.last_rewards = np.asarray(rewards, np.float64).copy()
        self.time = np.where(dones, 0, self.time + 1)  # vector envs reset a finished episode at once
        return obs, rewards, dones, infos


class RiskRolloutBuffer(RolloutBuffer):
    """SB3's rollout buffer, keeping each step's raw reward and time index beside the reward SB3
    stores, and handing the rollout to `transform` before advantages are computed."""

    clock: StepClock | None = None
    transform: Any = None  # buffer -> None: replaces buffer.rewards by R~ (the algorithm's)

    def reset(self) -> None:
        super().reset()
        self.raw_rewards = np.zeros((self.buffer_size, self.n_envs), np.float64)
        self.times = np.zeros((self.buffer_size, self.n_envs), np.int64)

    def add(self, obs, action, reward, episode_start, value, log_prob) -> None:
        self.raw_rewards[self.pos] = self.clock.last_rewards
        self.times[self.pos] = self.clock.last_time
        super().add(obs, action, reward, episode_start, value, log_prob)

    def compute_returns_and_advantage(self, last_values, dones) -> None:
        self.transform(self)
        super().compute_returns_and_advantage(last_values, dones)


class _RiskAlgorithm:
    """What RiskPPO and RiskTRPO add to their SB3 parent: the objective, and R~ in the buffer."""

    def __init__(self, policy, env, objective: o.Objective | None = None, *, curriculum_tau: float | None = None,
                 metric_alpha: float = 0.1, _init_setup_model: bool = True, **kwargs):  # fmt: skip
        if _init_setup_model:  # (SB3's `load` builds the model empty, then restores these)
            _check_objective(objective, curriculum_tau)
            check_alpha(metric_alpha, "metric_alpha")
        self.objective = objective
        self.curriculum_tau = curriculum_tau
        self.metric_alpha = metric_alpha
        self.rollouts_done = 0
        if kwargs.get("rollout_buffer_class") not in (None, RiskRolloutBuffer):
            raise RewardRiskError("rollout_buffer_class is RiskRolloutBuffer here; it carries the transformed reward")
        kwargs["rollout_buffer_class"] = RiskRolloutBuffer
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    @staticmethod
    def _wrap_env(env, verbose: int = 0, monitor_wrapper: bool = True):
        env = BaseAlgorithm._wrap_env(env, verbose, monitor_wrapper)
        return env if _clock_of(env) is not None else StepClock(env)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._hook_buffer()

    def set_env(self, env, force_reset: bool = True) -> None:
        super().set_env(env, force_reset)
        self._hook_buffer()

    def _hook_buffer(self) -> None:
        buffer = getattr(self, "rollout_buffer", None)
        if buffer is not None and self.env is not None:
            buffer.clock, buffer.transform = _clock_of(self.env), self._transform_rewards

    def current_objective(self) -> o.Objective:
        """The objective of the next rollout: RCVaR's alpha follows its curriculum (docs/math.md §3.3)."""
        if self.curriculum_tau is None:
            return self.objective
        alpha = o.alpha_curriculum(self.rollouts_done, self.objective.alpha, self.curriculum_tau)
        return dataclasses.replace(self.objective, alpha=alpha)

    def _transform_rewards(self, buffer: RiskRolloutBuffer) -> None:
        """buffer.rewards <- R~(raw reward) + what SB3 added to it (gamma V(final observation) where
        an episode was truncated), with the statistics of this whole rollout (docs/math.md §1, §3)."""
        objective = self.current_objective()
        r = jnp.asarray(buffer.raw_rewards.reshape(-1), jnp.float32)
        w = occupancy_weights(jnp.asarray(buffer.times.reshape(-1)), self.gamma)
        stats = objective.stats(r, w)
        r_tilde = np.asarray(objective.channel_rewards(r, stats)[..., 0], np.float64).reshape(buffer.rewards.shape)
        bootstrap = buffer.rewards - buffer.raw_rewards
        buffer.rewards = (r_tilde + bootstrap).astype(buffer.rewards.dtype)
        self.rollouts_done += 1
        alpha = getattr(objective, "alpha", self.metric_alpha)
        self.logger.record("risk/J", float(m.expected_reward(r, w)))
        self.logger.record("risk/rmad", float(m.rmad(r, w)))
        self.logger.record("risk/rcvar", float(m.rcvar(r, w, alpha)))
        self.logger.record("risk/alpha", float(alpha))
        self.logger.record("risk/objective", float(objective.value(r, w)))


def _clock_of(env) -> StepClock | None:
    while env is not None:
        if isinstance(env, StepClock):
            return env
        env = getattr(env, "venv", None)
    return None


def _check_objective(objective, curriculum_tau) -> None:
    if objective is None:
        raise RewardRiskError("objective is required: a rewardrisk objective, e.g. MeanRMAD(lam=0.5) or RCVaR(alpha=0.2)")
    if not isinstance(objective, o.Objective):
        raise RewardRiskError(f"objective must be a rewardrisk.risk.objectives objective, got {type(objective).__name__}")
    if objective.n_channels != 1:
        raise RewardRiskError("SB3's algorithms learn one value; this objective has "
                              f"{objective.n_channels} advantage channels (two_channels=False gives one)")  # fmt: skip
    if curriculum_tau is not None:
        if not hasattr(objective, "alpha"):
            raise RewardRiskError(f"curriculum_tau applies to RCVaR, not {type(objective).__name__}")
        if not curriculum_tau > 0:
            raise RewardRiskError(f"curriculum_tau must be > 0, got {curriculum_tau}")


class RiskPPO(_RiskAlgorithm, PPO):
    """SB3's PPO on the transformed reward of `objective` (module docstring). Every other argument
    is PPO's; `curriculum_tau` runs RCVaR's alpha curriculum over rollouts."""


class RiskTRPO(_RiskAlgorithm, TRPO):
    """sb3-contrib's TRPO on the transformed reward of `objective` (module docstring). Every other
    argument is TRPO's; `curriculum_tau` runs RCVaR's alpha curriculum over rollouts."""
