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
by R~(r). The task is the one the library trains (docs/math.md §7):

- `horizon` is the env's time limit (its `TimeLimit`) unless given; reaching it
  ends the task, so nothing is bootstrapped there. `horizon="infinite"` (or an env
  with no time limit) makes it an infinite-horizon task: every truncation keeps
  SB3's bootstrap gamma V(final observation), V being the critic of R~.
- A termination enters an absorbing state paying the env's `absorbing_reward`
  (the `AbsorbingTermination` wrapper's, else 0) a step until the horizon: the
  tail is one more sample of the statistics, and its value
  gamma R~(r_abs) (1 - gamma^L) / (1 - gamma), L = T - k - 1, is added to the
  terminating step's reward.
- A truncation before the horizon keeps SB3's bootstrap.

Then advantages and returns are SB3's. `learn`, callbacks,
`save`/`load`, VecEnvs and `predict` are SB3's too.

The logger records, per rollout, `risk/J`, `risk/rmad`, `risk/rcvar` (at the
objective's alpha, else `metric_alpha`), `risk/objective` (at the curriculum's
alpha, where one runs) and `risk/target_objective` (at the objective's own), each
of the rewards the algorithm sees (after a VecNormalize, of the normalised ones).

`save` stores the objective with the rest of the model, in SB3's format, which
unpickles on `load`: load only files you trust, as SB3 says of its own.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
import numpy as np

try:
    from sb3_contrib import TRPO
    from stable_baselines3 import PPO
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.vec_env import VecEnvWrapper
except ImportError as err:  # SB3 is an extra
    raise ImportError(f"rewardrisk.sb3 needs: pip install 'rewardrisk[sb3]' ({err})") from None

from rewardrisk import envs as _envs  # noqa: F401  (registers the rewardrisk/... gymnasium ids, for gym.make)
from rewardrisk.errors import RewardRiskError, check_alpha
from rewardrisk.risk import objectives as o
from rewardrisk.risk.occupancy import batch_sample
from rewardrisk.rl.advantages import tail_value

__all__ = ["RiskPPO", "RiskTRPO", "StepClock", "RiskRolloutBuffer"]

TIME_LIMIT, INFINITE = "time-limit", "infinite"  # the two horizons that are not a number of steps


class StepClock(VecEnvWrapper):
    """Counts each env's time index within its episode and keeps what the last step was as the env
    returned it: its rewards (SB3 adds its truncation bootstrap to them afterwards) and whether it
    terminated or was truncated."""

    def __init__(self, venv):
        super().__init__(venv)
        self.time = np.zeros(self.num_envs, np.int64)
        self.last_time = np.zeros(self.num_envs, np.int64)
        self.last_rewards = np.zeros(self.num_envs, np.float64)
        self.last_terminated = np.zeros(self.num_envs, bool)
        self.last_truncated = np.zeros(self.num_envs, bool)

    def reset(self):
        self.time[:] = 0
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.last_time = self.time.copy()
        self.last_rewards = np.asarray(rewards, np.float64).copy()
        truncated = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos])
        self.last_truncated = np.asarray(dones, bool) & truncated
        self.last_terminated = np.asarray(dones, bool) & ~truncated
        self.time = np.where(dones, 0, self.time + 1)  # vector envs reset a finished episode at once
        return obs, rewards, dones, infos


class RiskRolloutBuffer(RolloutBuffer):
    """SB3's rollout buffer, keeping each step's raw reward, time index, termination and truncation
    beside the reward SB3 stores, and handing the rollout to `transform` before advantages are
    computed."""

    clock: StepClock | None = None
    transform: Any = None  # buffer -> None: replaces buffer.rewards by R~ (the algorithm's)

    def reset(self) -> None:
        super().reset()
        self.raw_rewards = np.zeros((self.buffer_size, self.n_envs), np.float64)
        self.times = np.zeros((self.buffer_size, self.n_envs), np.int64)
        self.terminated = np.zeros((self.buffer_size, self.n_envs), bool)
        self.truncated = np.zeros((self.buffer_size, self.n_envs), bool)

    def add(self, obs, action, reward, episode_start, value, log_prob) -> None:
        assert self.clock is not None, "RiskRolloutBuffer is filled by a risk algorithm, which sets its clock"
        self.raw_rewards[self.pos] = self.clock.last_rewards
        self.times[self.pos] = self.clock.last_time
        self.terminated[self.pos] = self.clock.last_terminated
        self.truncated[self.pos] = self.clock.last_truncated
        super().add(obs, action, reward, episode_start, value, log_prob)

    def compute_returns_and_advantage(self, last_values, dones) -> None:
        self.transform(self)
        super().compute_returns_and_advantage(last_values, dones)


class _RiskAlgorithm:
    """What RiskPPO and RiskTRPO add to their SB3 parent: the objective, and R~ in the buffer."""

    def __init__(
        self,
        policy,
        env,
        objective: o.Objective | None = None,
        *,
        curriculum_tau: float | None = None,
        metric_alpha: float = 0.1,
        horizon: int | str = TIME_LIMIT,
        _init_setup_model: bool = True,
        **kwargs,
    ):
        if _init_setup_model:  # (SB3's `load` builds the model empty, then restores these)
            _check_objective(objective, curriculum_tau)
            check_alpha(metric_alpha, "metric_alpha")
            _check_horizon(horizon)
        self.objective: o.Objective = objective  # type: ignore[assignment]  # checked above; None only while loading
        self.horizon = horizon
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
        return dataclasses.replace(self.objective, alpha=alpha)  # type: ignore[type-var]  # objectives are dataclasses

    def task_horizon(self) -> float:
        """T of the task (docs/math.md §7): the given horizon, else the env's time limit, else inf."""
        if self.horizon == INFINITE:
            return math.inf
        if self.horizon != TIME_LIMIT:
            return float(self.horizon)
        try:
            limits = self.env.get_attr("_max_episode_steps")  # gymnasium's TimeLimit
        except AttributeError:
            return math.inf
        if len(set(limits)) != 1:
            raise RewardRiskError(f"the envs have different time limits {sorted(set(limits))}; give horizon=T")
        return float(limits[0])

    def absorbing_rewards(self) -> np.ndarray:
        """[n_envs] reward a step after a termination: the env's `absorbing_reward`, else 0 (§1.2)."""
        try:
            return np.asarray(self.env.get_attr("absorbing_reward"), np.float64)
        except AttributeError:
            return np.zeros(self.env.num_envs)

    def _transform_rewards(self, buffer: RiskRolloutBuffer) -> None:
        """buffer.rewards <- R~(raw reward), plus gamma times the absorbing tail's value at a
        termination, plus SB3's gamma V(final observation) at a truncation before the horizon, with
        the statistics of this whole rollout and its tails (docs/math.md §1, §3, §7)."""
        objective = self.current_objective()
        T, k, gamma = self.task_horizon(), buffer.times, float(self.gamma)
        if (k >= T).any():
            raise RewardRiskError(
                f"an episode ran past the horizon {int(T)}: end it there (gymnasium's TimeLimit), "
                "or give horizon='infinite'"
            )
        terminated = buffer.terminated
        r_abs = np.broadcast_to(self.absorbing_rewards(), k.shape)
        tail_reward = np.where(terminated, r_abs, 0.0)
        as32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        r, w, tail_length = batch_sample(
            as32(buffer.raw_rewards), jnp.asarray(k), terminated, as32(tail_reward), T, gamma
        )
        stats = objective.stats(r, w)

        def transformed(x):
            return np.asarray(objective.channel_rewards(jnp.asarray(x, jnp.float32), stats)[..., 0], np.float64)

        tail_length = np.asarray(tail_length, np.float64)
        tail = np.where(terminated, np.asarray(tail_value(transformed(r_abs), gamma, tail_length), np.float64), 0.0)
        sb3_bootstrap = np.where(buffer.truncated & (k + 1 < T), buffer.rewards - buffer.raw_rewards, 0.0)
        new = transformed(buffer.raw_rewards) + gamma * tail + sb3_bootstrap
        buffer.rewards = new.astype(buffer.rewards.dtype)
        self.rollouts_done += 1
        target = None if objective is self.objective else self.objective  # "objective": the curriculum's alpha
        for name, value in o.batch_measures(objective, r, w, target=target, metric_alpha=self.metric_alpha).items():
            self.logger.record(f"risk/{name}", float(value))


def _clock_of(env) -> StepClock | None:
    while env is not None:
        if isinstance(env, StepClock):
            return env
        env = getattr(env, "venv", None)
    return None


def _check_horizon(horizon) -> None:
    if horizon in (TIME_LIMIT, INFINITE):
        return
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise RewardRiskError(
            f"horizon must be an integer >= 1, {TIME_LIMIT!r} (the env's time limit) or {INFINITE!r}, got {horizon!r}"
        )


def _check_objective(objective, curriculum_tau) -> None:
    if objective is None:
        raise RewardRiskError(
            "objective is required: a rewardrisk objective, e.g. MeanRMAD(lam=0.5) or RCVaR(alpha=0.2)"
        )
    if not isinstance(objective, o.Objective):
        raise RewardRiskError(
            f"objective must be a rewardrisk.risk.objectives objective, got {type(objective).__name__}"
        )
    if objective.n_channels != 1:
        raise RewardRiskError(
            "SB3's algorithms learn one value; this objective has "
            f"{objective.n_channels} advantage channels (two_channels=False gives one)"
        )
    if curriculum_tau is not None:
        if not hasattr(objective, "alpha"):
            raise RewardRiskError(f"curriculum_tau applies to RCVaR, not {type(objective).__name__}")
        if not curriculum_tau > 0:
            raise RewardRiskError(f"curriculum_tau must be > 0, got {curriculum_tau}")


class RiskPPO(_RiskAlgorithm, PPO):
    """SB3's PPO on the transformed reward of `objective` (module docstring).

    Args:
      policy, env: as PPO's.
      objective: a `rewardrisk.objectives` objective (`MeanRMAD(lam=0.5)`, `RCVaR(alpha=0.2)`, ...).
      curriculum_tau: RCVaR's alpha curriculum half-life, in rollouts (docs/math.md §3.3).
      metric_alpha: the RCVaR level logged for objectives other than RCVaR.
      horizon: the task's horizon: the env's time limit (the default) or "infinite".
      **kwargs: every other argument of PPO's.
    """


class RiskTRPO(_RiskAlgorithm, TRPO):
    """sb3-contrib's TRPO on the transformed reward of `objective` (module docstring).

    Args:
      policy, env: as TRPO's.
      objective, curriculum_tau, metric_alpha, horizon: as `RiskPPO`'s.
      **kwargs: every other argument of sb3-contrib's TRPO.
    """
