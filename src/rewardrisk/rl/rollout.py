"""Rollouts with `lax.scan` over vectorised functional envs, and the `Rollout` protocol
both rollout paths implement (this one, and `host_rollout.HostRollout` over gymnasium envs).

Each transition records what docs/math.md §1 needs later: the in-episode time index k,
whether the step terminated the episode (absorbing semantics) or reached the
horizon, and the critic's values. Envs reset automatically at episode ends and
keep their state across calls, so a rollout is a segment of a long-running
vectorised run (the last segment step bootstraps from the critic).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp

from rewardrisk.envs.base import FunctionalEnv
from rewardrisk.errors import RewardRiskError
from rewardrisk.risk.occupancy import discount_sum
from rewardrisk.rl.networks import critic


class Transition(NamedTuple):
    obs: jax.Array  # [E, obs]
    action: jax.Array  # [E, ...] as sampled (before the env clips it)
    log_prob: jax.Array  # [E]
    reward: jax.Array  # [E]
    time: jax.Array  # [E] k of this step
    terminated: jax.Array  # [E]
    truncated: jax.Array  # [E] True at the horizon
    value: jax.Array  # [E, C]
    episode_return: jax.Array  # [E] discounted return of the episode ending here (its tail included), else 0
    tail_reward: jax.Array  # [E] reward per step of the absorbing tail, where this step terminated


class Segment(NamedTuple):
    """What a rollout hands the update, on either path."""

    transitions: Transition  # [n_steps, E] each
    last_value: jax.Array  # [E, C] the critic's value after the segment's last step
    cut: jax.Array | None = None  # [n_steps, E] an env's own truncation before the horizon (host envs)
    cut_value: jax.Array | None = None  # [n_steps, E, C] the critic's value of the final observation there


class Rollout(Protocol):
    """One path from a policy to segments of experience.

    `init_state(key)` is the state a run carries between segments (`RunnerState.env`),
    `collect(state, ...)` takes it and hands it back after `n_steps` vector steps. A
    `compiled` rollout is a pure JAX function, traced into the training program and
    vmapped over runs; otherwise it steps envs on the host, one run at a time, between
    `open(seed, state)` (which starts its envs and returns the state after their
    first observations) and `close()`.
    """

    compiled: bool

    def init_state(self, key) -> Any: ...

    def collect(self, state, policy_params, critic_params, key, n_steps: int) -> tuple[Segment, Any]: ...

    def open(self, seed: int, state) -> Any: ...

    def close(self) -> None: ...


@functools.singledispatch
def make_rollout(env, policy, n_envs: int, gamma: float, *, asynchronous: bool = False, normalize_obs: bool = False):
    """The rollout of `env`'s kind: `ScanRollout` for a functional env, `HostRollout` for a host env
    (each registers itself for its env class)."""
    raise RewardRiskError(f"{type(env).__name__} is not an env rewardrisk can roll out (a FunctionalEnv or HostEnv)")


def rollout_type(env_type: type) -> type[Rollout]:
    """The rollout class envs of `env_type` get (its `compiled` says how their runs train)."""
    # the implementations are registered as classes, so dispatch returns one
    return make_rollout.dispatch(env_type)  # type: ignore[return-value]


class EnvCarry(NamedTuple):
    """Vectorised env state carried between rollouts."""

    state: Any
    obs: jax.Array
    discounted_return: jax.Array  # running sum_k gamma^k r_k of the current episodes


def reset_envs(env, key, n_envs, env_params=None) -> EnvCarry:
    obs, state = jax.vmap(lambda k: env.reset(k, env_params))(jax.random.split(key, n_envs))
    return EnvCarry(state=state, obs=obs, discounted_return=jnp.zeros(n_envs, jnp.float32))


def step_envs(env, key, carry: EnvCarry, action, gamma, env_params=None):
    """One vectorised step with automatic reset.

    Returns (carry, reward, terminated, truncated, k, episode_return, tail_reward, info):
    episode_return is the discounted return of each episode that ends here, the
    absorbing tail paid until the horizon included (0 for running episodes); info
    holds the env's `step_info` of the step (before any reset).
    """
    n_envs = carry.obs.shape[0]
    k_step, k_reset = jax.random.split(key)
    time = carry.state.time
    obs, state, reward, terminated, truncated, info = jax.vmap(lambda k, s, a: env.step(k, s, a, env_params))(
        jax.random.split(k_step, n_envs), carry.state, env.clip_action(action)
    )
    tail = jax.vmap(lambda s: env.tail_reward(s, env_params))(state)
    done = terminated | truncated
    running, ended = close_returns(
        carry.discounted_return, reward, time, terminated, done, tail, gamma, env.horizon, env.absorbing_termination
    )
    reset_obs, reset_state = jax.vmap(lambda k: env.reset(k, env_params))(jax.random.split(k_reset, n_envs))
    pick = lambda fresh, old: jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), fresh, old)  # noqa: E731
    state = jax.tree.map(pick, reset_state, state)
    obs = pick(reset_obs, obs)
    new = EnvCarry(state=state, obs=obs, discounted_return=running.astype(carry.discounted_return.dtype))
    return new, reward, terminated, truncated, time, ended, tail, info


def close_returns(running, reward, time, terminated, done, tail, gamma, horizon: int, absorbing: bool):
    """One step of every env's discounted episode return, for both rollout paths (the host path
    scans it over a segment in one compiled call).

    -> (the running returns after the step, 0 where an episode ended; each ending
    episode's return, its absorbing tail until the horizon included, else 0). In the running
    returns' type (a Python gamma would make them float64 under x64)."""
    gamma = jnp.asarray(gamma, running.dtype)
    ret = running + gamma**time * reward
    if absorbing:
        ret = ret + jnp.where(terminated, tail * discount_sum(gamma, time + 1, horizon), 0.0)
    return jnp.where(done, 0.0, ret), jnp.where(done, ret, 0.0)


def rollout(env, policy, policy_params, critic_params, carry: EnvCarry, key, n_steps, gamma, env_params=None):
    """n_steps vectorised steps -> (Transition [n_steps, E], carry, last value [E, C])."""

    def one_step(carry, key):
        k_act, k_env = jax.random.split(key)
        dist = policy.distribution(policy_params, carry.obs)
        action = policy.sample(k_act, dist)
        log_prob = policy.log_prob(dist, action)
        value = critic(critic_params, carry.obs)
        new, reward, terminated, truncated, time, ep_return, tail, _ = step_envs(
            env, k_env, carry, action, gamma, env_params
        )
        return new, Transition(carry.obs, action, log_prob, reward, time, terminated, truncated, value, ep_return, tail)

    carry, transitions = jax.lax.scan(one_step, carry, jax.random.split(key, n_steps))
    return transitions, carry, critic(critic_params, carry.obs)


class ScanRollout:
    """The `lax.scan` rollout as a `Rollout`: its state is the envs' `EnvCarry`."""

    compiled = True

    def __init__(self, env: FunctionalEnv, policy, n_envs: int, gamma: float, **host_options):
        """`host_options` (asynchronous, normalize_obs) concern host rollouts only."""
        self.env, self.policy, self.n_envs, self.gamma = env, policy, n_envs, gamma

    def init_state(self, key) -> EnvCarry:
        return reset_envs(self.env, key, self.n_envs)

    def collect(self, state: EnvCarry, policy_params, critic_params, key, n_steps: int) -> tuple[Segment, EnvCarry]:
        trans, carry, last_value = rollout(
            self.env, self.policy, policy_params, critic_params, state, key, n_steps, self.gamma
        )
        return Segment(trans, last_value), carry

    def open(self, seed: int, state: EnvCarry) -> EnvCarry:
        return state  # the envs are part of the state

    def close(self) -> None:
        pass


make_rollout.register(FunctionalEnv, ScanRollout)
