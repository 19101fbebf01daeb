"""Generalised advantage estimation per channel, with docs/math.md §1.2's bootstraps.

At each step t the value bootstrapped after the step is
  - the exact tail value V_tail (of the transformed reward) if the episode
    terminated into an absorbing state (0 if the env has none);
  - 0 at the horizon (finite-horizon task);
  - the critic's V(s_{t+1}) otherwise, including the cut at the end of a rollout;
  - at a *cut* (a host env's own truncation before the horizon), the critic's value
    of the final observation, `cut_values`, after which the episode does not continue.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rewardrisk.risk.occupancy import discount_sum


def tail_value(transformed_absorbing_reward, gamma, tail_length):
    """V_tail = R~(r_abs) (1 - gamma^L) / (1 - gamma), L = T - k_e - 1 absorbing steps."""
    return transformed_absorbing_reward * discount_sum(gamma, 0, tail_length)


def gae(rewards, values, last_value, terminated, truncated, tail_values, gamma, gae_lambda, cut=None, cut_values=None):
    """Advantages and value targets, all channels at once.

    Args:
      rewards, values, tail_values: [T, E, C]; last_value: [E, C];
      terminated, truncated: [T, E] (truncated = reached the horizon);
      cut, cut_values: [T, E] and [T, E, C], or None (no cuts).
    Returns:
      (advantages, targets), each [T, E, C].
    """
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    term, trunc = terminated[..., None], truncated[..., None]
    if cut is not None:
        next_values = jnp.where(cut[..., None], cut_values, next_values)
        trunc_or_cut = trunc | cut[..., None]
    else:
        trunc_or_cut = trunc
    bootstrap = jnp.where(term, tail_values, jnp.where(trunc, 0.0, next_values))
    deltas = (rewards + gamma * bootstrap - values).astype(values.dtype)  # x64's float64 tails: the critic's type
    continues = 1.0 - jnp.logical_or(term, trunc_or_cut).astype(values.dtype)

    def backward(next_adv, x):
        delta, cont = x
        adv = delta + gamma * gae_lambda * cont * next_adv
        return adv, adv

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(last_value), (deltas, continues), reverse=True)
    return advantages, advantages + values
