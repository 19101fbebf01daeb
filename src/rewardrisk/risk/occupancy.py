"""Occupancy weights: the distribution reward-based measures are taken under (docs/math.md §1).

A batch of sampled steps stands for the normalised, finite-horizon discounted
occupancy measure through the weights w_i = gamma^{k_i} / sum_j gamma^{k_j}.
Steps of an absorbing tail (a fallen robot paid r_abs until the horizon) are not
simulated: each terminated episode adds one pseudo-sample (r_abs, weight
sum_{j=k_e+1}^{T-1} gamma^j) before normalisation.

Everything here is fixed-shape (padding carries zero weight), so it jit-compiles
and vmaps, except `resample` (numpy), which draws from a weighted sample.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rewardrisk.errors import check_gamma


def normalise(w, axis: int = -1):
    """Weights divided by their sum along `axis` (the sample axis)."""
    w = jnp.asarray(w)
    return w / jnp.sum(w, axis=axis, keepdims=True)


def discount_sum(gamma, start, stop, xp=jnp):
    """sum_{j=start}^{stop-1} gamma^j, elementwise; 0 where stop <= start (`xp`: jnp, or np on the host)."""
    gamma = xp.asarray(gamma)
    start = xp.asarray(start)
    stop = xp.maximum(xp.asarray(stop), start)
    return (gamma**start - gamma**stop) / (1.0 - gamma)


def occupancy_weights(time_index, gamma, absorbing_tail=None, valid=None):
    """Normalised occupancy weights of a batch of steps (docs/math.md §1).

    Args:
      time_index: [..., n] in-episode (0-based) time index k of each step.
      gamma: discount in (0, 1); broadcasts against the leading dimensions.
      absorbing_tail: optional [..., n] number of absorbing steps that follow
        each step (T - k_e - 1 on the last step of a terminated episode whose
        environment has absorbing semantics, 0 elsewhere).
      valid: optional [..., n] mask; invalid (padding) steps get weight 0.

    Returns:
      [..., n] weights summing to 1, or, with `absorbing_tail`, [..., 2n]: the
      step weights followed by the tail pseudo-samples' weights, normalised
      together. Pair the latter with `jnp.concatenate([r, r_abs], -1)`.
    """
    check_gamma(gamma)
    k = jnp.asarray(time_index)
    g = jnp.asarray(gamma, dtype=jnp.result_type(float))[..., None]
    w = g**k
    if valid is not None:
        w = jnp.where(valid, w, 0.0)
    if absorbing_tail is not None:
        tail = jnp.asarray(absorbing_tail)
        w_tail = discount_sum(g, k + 1, k + 1 + tail)
        if valid is not None:
            w_tail = jnp.where(valid, w_tail, 0.0)
        w = jnp.concatenate([w, w_tail], axis=-1)
    return normalise(w)


def batch_sample(rewards, time_index, terminated, tail_reward, horizon, gamma):
    """A training batch's weighted sample, each termination followed by its absorbing tail
    (docs/math.md §1.2): a step that terminated its episode at time k is followed by
    L = T - k - 1 unsimulated steps paying its `tail_reward`, one pseudo-sample (weight 0
    unless it terminated) after the steps -> (r, w, L), r and w flat, L shaped as the batch.
    The trainer's and the SB3 adapter's."""
    tail_length = jnp.where(terminated, horizon - time_index - 1, 0)
    w = occupancy_weights(jnp.reshape(time_index, -1), gamma, absorbing_tail=jnp.reshape(tail_length, -1))
    r = jnp.concatenate([jnp.reshape(rewards, -1), jnp.reshape(tail_reward, -1)])
    return r, w, tail_length


def episode_sample(rewards, gamma, *, lengths=None, horizon=None, absorbing_reward=None):
    """The weighted reward sample (r, w) of a batch of episodes (docs/math.md §1).

    Args:
      rewards: [..., N, T_max] per-step rewards; entries past an episode's length
        are ignored (padding).
      gamma: discount in (0, 1).
      lengths: optional [N] (or [..., N]) episode lengths; default T_max.
      horizon: the task's horizon T (default T_max). An episode shorter than T
        terminated at its last step.
      absorbing_reward: with it, each terminated episode pays this reward from
        its termination until the horizon, as one pseudo-sample.

    Returns:
      (r, w) of shape [..., N*T_max] (or [..., N*T_max + N] with the absorbing
      tail), w summing to 1.
    """
    rewards = jnp.asarray(rewards)
    *batch, n_episodes, t_max = rewards.shape
    horizon = t_max if horizon is None else horizon
    k = jnp.broadcast_to(jnp.arange(t_max), rewards.shape)
    if lengths is None:
        lengths = jnp.full(rewards.shape[:-1], t_max)
    lengths = jnp.broadcast_to(jnp.asarray(lengths), rewards.shape[:-1])
    valid = k < lengths[..., None]
    flat = (*batch, n_episodes * t_max)
    if absorbing_reward is None:
        w = occupancy_weights(k.reshape(flat), gamma, valid=valid.reshape(flat))
        return rewards.reshape(flat), w
    # One pseudo-sample per episode, attached to its last step.
    tail = jnp.where(k == lengths[..., None] - 1, horizon - lengths[..., None], 0)
    w = occupancy_weights(k.reshape(flat), gamma, absorbing_tail=tail.reshape(flat), valid=valid.reshape(flat))
    w_steps, w_tail = w[..., : n_episodes * t_max], w[..., n_episodes * t_max :]
    # Sum each episode's tail weights (only its last step carries one).
    w_tail = w_tail.reshape((*batch, n_episodes, t_max)).sum(-1)
    r_tail = jnp.broadcast_to(jnp.asarray(absorbing_reward, rewards.dtype), w_tail.shape)
    return (
        jnp.concatenate([rewards.reshape(flat), r_tail], axis=-1),
        jnp.concatenate([w_steps, w_tail], axis=-1),
    )


def resample(r, w, n: int, seed) -> np.ndarray:
    """n independent draws from the weighted sample (r, w) [m], each r_i with probability
    w_i / sum(w), from `np.random.default_rng(seed)`: the inverse of w's cumulative sum at uniform
    points. An entry of weight 0 (padding, the tail of an episode that did not terminate) is never
    drawn. Numpy, float64."""
    cumulative = np.cumsum(np.asarray(w, np.float64))
    # u < 1 makes u C < C in floating point too, so the first i with cumulative[i] > u C exists
    draws = np.random.default_rng(seed).random(n) * cumulative[-1]
    return np.asarray(r, np.float64)[np.searchsorted(cumulative, draws, side="right")]


def long_format_sample(episode, step, reward, gamma, *, horizon=None, absorbing_reward=None):
    """(r, w) from long-format columns (episode, step, reward), any row order.

    Episodes shorter than `horizon` terminated; see `episode_sample`.
    """
    rewards, lengths, _ = pad_episodes(episode, step, reward)
    return episode_sample(rewards, gamma, lengths=lengths, horizon=horizon, absorbing_reward=absorbing_reward)


def pad_episodes(episode, step, reward, *, fill=0.0):
    """Long format (episode, step, reward columns) to a padded [N, T_max] matrix.

    `step` must run 0..L-1 within each episode (any row order). Returns
    (rewards [N, T_max], lengths [N], episode ids [N]) as numpy arrays.
    """
    episode = np.asarray(episode)
    step = np.asarray(step, dtype=np.int64)
    reward = np.asarray(reward, dtype=float)
    ids, row = np.unique(episode, return_inverse=True)
    lengths = np.bincount(row, minlength=len(ids))
    out = np.full((len(ids), int(lengths.max())), fill, dtype=float)
    out[row, step] = reward
    return out, lengths, ids
