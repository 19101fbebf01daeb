"""Rollouts with `lax.scan` over vectorised functional envs.

Each transition records what docs/math.md §1 needs later: the in-episode time index k,
whether the step terminated the episode (absorbing semantics) or reached the
horizon, and the critic's values. Envs reset automatically at episode ends and
keep their state across calls, so a rollout is a segment of a long-running
vectorised run (the last segment step bootstraps from the critic).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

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
    ret = carry.discounted_return + gamma**time * reward
    tail = jax.vmap(lambda s: env.tail_reward(s, env_params))(state)
    if env.absorbing_termination:
        ret = ret + jnp.where(terminated, tail * discount_sum(gamma, time + 1, env.horizon), 0.0)
    done = terminated | truncated
    reset_obs, reset_state = jax.vmap(lambda k: env.reset(k, env_params))(jax.random.split(k_reset, n_envs))
    pick = lambda fresh, old: jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), fresh, old)  # noqa: E731
    state = jax.tree.map(pick, reset_state, state)
    obs = pick(reset_obs, obs)
    running = jnp.where(done, 0.0, ret).astype(carry.discounted_return.dtype)
    new = EnvCarry(state=state, obs=obs, discounted_return=running)
    return new, reward, terminated, truncated, time, jnp.where(done, ret, 0.0), tail, info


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
