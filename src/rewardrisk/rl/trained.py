"""A trained policy as every layer plays it: `Agent`, checkpoints, evaluation and the SB3 adapter.

    trained = TrainedPolicy.of(env, network, params, obs_norm)
    action, steps = trained.act(raw_obs, steps, key=key, deterministic=True)

`act` takes an env's own observation (one, or a batch [N, ...]): a gymnasium env's
observation that is not a flat Box is flattened, the time remaining (T - k) / T is
appended where the env's task has a horizon (k each env's step count in its episode,
docs/math.md §5.1), the observation statistics it was trained with normalise it, and the
action comes back as the env takes it (clipped to a Box's bounds, an integer for a
Discrete space). What it needs of the env is kept with it (`describe`), so a saved
policy acts without its env. The parameters of several runs may be stacked
[n_runs, ...]: `run(i)` is one of them.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import gymnasium
import jax
import numpy as np

from rewardrisk.envs.base import Box, Discrete, time_remaining
from rewardrisk.envs.host import flat_observations
from rewardrisk.errors import RewardRiskError
from rewardrisk.rl.host_rollout import ObsNorm, env_action, normalise_obs


def actor(network, params, deterministic: bool = True):
    """`act(key, obs) -> action` on the policy's own observations (inside a JAX program)."""

    def act(key, obs):
        dist = network.distribution(params, obs)
        return network.mode(dist) if deterministic else network.sample(key, dist)

    return act


@dataclasses.dataclass(frozen=True, eq=False)
class TrainedPolicy:
    """A policy network with its trained parameters and what it sees of its env (module docstring).

    Fields:
      network: the policy (`rl.networks.GaussianPolicy` or `CategoricalPolicy`).
      params: its parameters (leaves stacked [n_runs, ...] for several runs).
      action_space: the env's actions (`envs.Box` or `envs.Discrete`).
      observation_size: the size of the observations the network takes, the time feature included.
      horizon: T of the time feature a policy observation ends with and an env's own lacks
        (a gymnasium env's task); None where the env's observations carry what the policy sees.
      obs_norm: the observation statistics it was trained with (gymnasium envs), stacked like params.
      raw_space: a gymnasium env's own observation space where it is not a flat Box (None otherwise).
    """

    network: Any
    params: Any
    action_space: Box | Discrete
    observation_size: int
    horizon: int | None = None
    obs_norm: ObsNorm | None = None
    raw_space: gymnasium.spaces.Space | None = None

    @classmethod
    def of(cls, env, network, params, obs_norm: ObsNorm | None = None) -> TrainedPolicy:
        """The policy trained on `env` (a functional or host env)."""
        raw = getattr(env, "raw_observation_space", None)
        flat_box = isinstance(raw, gymnasium.spaces.Box) and len(raw.shape) == 1
        appends = getattr(env, "appends_time_remaining", False) and not env.infinite_horizon
        return cls(
            network,
            params,
            env.action_space,
            int(env.observation_size),
            int(env.horizon) if appends else None,
            obs_norm,
            None if raw is None or flat_box else raw,
        )

    # --- runs --------------------------------------------------------------------------------
    @property
    def n_runs(self) -> int:
        """How many runs' parameters are stacked (leading axis of every leaf)."""
        return int(jax.tree.leaves(self.params)[0].shape[0])

    def run(self, i: int) -> TrainedPolicy:
        """Run i of stacked runs."""
        pick = lambda tree: None if tree is None else jax.tree.map(lambda x: np.asarray(x[i]), tree)  # noqa: E731
        norm = pick(self.obs_norm)
        return dataclasses.replace(self, params=pick(self.params), obs_norm=None if norm is None else ObsNorm(*norm))

    # --- acting --------------------------------------------------------------------------------
    def actor(self, deterministic: bool = True):
        """`act(key, obs)` on policy observations, for the JAX rollouts (no normalisation: JAX envs have none)."""
        return actor(self.network, self.params, deterministic)

    def batch_actor(self, deterministic: bool = True):
        """`act(key, obs [E, obs]) -> actions` on a host env's (wrapped) observations, normalised
        with the trained statistics; the parameters are constants of its compiled program."""
        act = jax.jit(actor(self.network, self.params, deterministic))
        return lambda key, obs: np.asarray(act(key, normalise_obs(self.obs_norm, obs)))

    def act(self, observation, steps=None, episode_start=None, *, key, deterministic: bool = True):
        """The action(s) for an env's own observation(s) -> (actions, step counts to pass back).

        Args:
          observation: one observation or a batch [N, ...], as the env returns it, or as the
            policy sees it (the time remaining appended).
          steps: each env's step count in its episode, where the policy sees the time remaining
            (None: every env at step 0); returned + 1 for the next call.
          episode_start: True where an env has just been reset (its count starts again at 0).
          key: the sampling key of a stochastic action.
          deterministic: the mean (or most likely) action instead of a sample.
        """
        obs, single = self.flattened(observation)
        obs, counts = self.with_time_remaining(obs, steps, episode_start)
        obs = normalise_obs(self.obs_norm, obs)
        action = np.asarray(_act_batch(self.network, deterministic)(self.params, key, obs))
        action = env_action(self.action_space, action)
        if counts is steps:  # nothing appended: the state goes back as it came
            return (action[0] if single else action), steps
        return (action[0], counts[0]) if single else (action, counts)

    def flattened(self, observation) -> tuple[np.ndarray, bool]:
        """-> (observations [N, size], whether one was given), a gymnasium space flattened."""
        if self.raw_space is not None:
            flat = flat_observations(self.raw_space, observation, self.observation_size)
            if flat is not None:
                return flat
        obs = np.asarray(observation, np.float32)
        if obs.ndim not in (1, 2):
            raise RewardRiskError(f"observation must be one observation or a batch [N, obs], got shape {obs.shape}")
        return np.atleast_2d(obs), obs.ndim == 1

    def with_time_remaining(self, obs: np.ndarray, steps, episode_start):
        """The policy's observations: an env's own ones get the time feature of their step counts
        appended -> (observations, the counts of the next step, or `steps` as given)."""
        size, n = self.observation_size, obs.shape[0]
        if obs.shape[-1] == size:
            return obs, steps
        if obs.shape[-1] != size - 1 or self.horizon is None:
            sizes = f"{size - 1} (the env's own) or {size} (with the time remaining)" if self.horizon else size
            raise RewardRiskError(f"observation has size {obs.shape[-1]}; this env's has size {sizes}")
        counts = np.zeros(n, np.int64) if steps is None else np.broadcast_to(np.asarray(steps, np.int64), (n,)).copy()
        if episode_start is not None:
            counts[np.broadcast_to(np.asarray(episode_start, bool), (n,))] = 0
        if np.any(counts < 0):
            raise RewardRiskError(f"state must hold step counts >= 0, got {steps}")
        remaining = time_remaining(counts, self.horizon).astype(np.float32)
        return np.concatenate([obs, remaining[:, None]], axis=1), counts + 1

    # --- as data ---------------------------------------------------------------------------------
    def describe(self) -> dict:
        """What it needs of its env, as JSON (`from_description` reads it back)."""
        space = self.action_space
        if isinstance(space, Discrete):
            actions: dict = {"n": space.n}
        else:  # a bound is a float or one per component
            actions = {"low": space.low, "high": space.high, "shape": list(space.shape)}
        raw = self.raw_space
        return {
            "actions": actions,
            "observation_size": self.observation_size,
            "horizon": self.horizon,
            "discrete_observations": int(raw.n) if isinstance(raw, gymnasium.spaces.Discrete) else None,
            "flattened": raw is not None,
        }

    @staticmethod
    def interface(description: dict) -> dict:
        """The keyword arguments of `TrainedPolicy` that `describe` kept (the network and parameters aside);
        a flattened space other than a Discrete one cannot be kept: it needs the env."""
        actions = description["actions"]
        if "n" in actions:
            space: Box | Discrete = Discrete(int(actions["n"]))
        else:
            bound = lambda b: tuple(b) if isinstance(b, list) else b  # noqa: E731
            space = Box(bound(actions["low"]), bound(actions["high"]), tuple(actions["shape"]))
        n = description.get("discrete_observations")
        raw: gymnasium.spaces.Discrete | None = gymnasium.spaces.Discrete(n) if n is not None else None
        if description.get("flattened") and raw is None:
            raise RewardRiskError("its observations are a gymnasium space that only its env can flatten")
        return {
            "action_space": space,
            "observation_size": int(description["observation_size"]),
            "horizon": description["horizon"],
            "raw_space": raw,
        }


@functools.lru_cache(maxsize=64)
def _act_batch(network, deterministic: bool):
    """(params, key, obs [N, obs]) -> actions [N, ...], compiled once per network and mode."""

    @jax.jit
    def act(params, key, obs):
        return actor(network, params, deterministic)(key, obs)

    return act
