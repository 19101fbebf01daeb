"""Evaluating a policy (docs/math.md §6): every measure on validation episodes, with
bootstrap confidence intervals, and their occupancy-distributed rewards (docs/math.md §5).

A policy here is any function `act(key, obs) -> action` for one observation
(`rl.trained.TrainedPolicy.actor` makes one from a trained policy).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.compute import programs
from rewardrisk.compute.devices import MIN_WIDTH, join_runs, split_runs, training_devices
from rewardrisk.envs.base import FunctionalEnv
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation.measured import EpisodeBatch, measure_runs
from rewardrisk.risk.occupancy import episode_sample, resample
from rewardrisk.risk.summary import DEFAULT_ALPHAS, checked_episodes
from rewardrisk.rl.rollout import EnvCarry, reset_envs, step_envs

Actor = Callable[[jax.Array, jax.Array], jax.Array]


class Episodes(NamedTuple):
    """Complete episodes: rewards [N, T] (0 after an episode's end), lengths [N],
    terminated [N], tail_reward [N], paid per step after an absorbing termination, and
    step_sums: each of the env's `step_metrics` summed over an episode's steps [N]."""

    rewards: jax.Array
    lengths: jax.Array
    terminated: jax.Array
    tail_reward: jax.Array
    step_sums: dict | None = None

    def step_means(self) -> dict:
        """Each step metric averaged over every step of every episode (a float each)."""
        steps = max(float(np.sum(self.lengths)), 1.0)
        return {k: float(np.sum(v)) / steps for k, v in (self.step_sums or {}).items()}


def episodes_sample(env, episodes: Episodes, gamma):
    """The occupancy-weighted reward sample (r, w) of episodes of `env`, absorbing tails included."""
    return episode_sample(
        episodes.rewards,
        gamma,
        lengths=episodes.lengths,
        horizon=env.horizon,
        absorbing_reward=episodes.tail_reward if env.absorbing_termination else None,
    )


def rollout_episodes(env, act: Actor, key, n_episodes: int, env_params=None, starts=None) -> Episodes:
    """n_episodes complete episodes in parallel (see `Episodes`), from fresh resets or from
    `starts` = (obs, state) stacked (an env's `evaluation_starts`)."""
    k_reset, k_run = jax.random.split(key)
    if starts is None:
        carry = reset_envs(env, k_reset, n_episodes, env_params)
    else:
        carry = EnvCarry(state=starts[1], obs=starts[0], discounted_return=jnp.zeros(n_episodes, jnp.float32))
    alive = jnp.ones(n_episodes, bool)
    metrics = tuple(getattr(env, "step_metrics", ()))

    def one_step(state, key):
        carry, alive, tail_reward, sums = state
        k_act, k_env = jax.random.split(key)
        action = jax.vmap(act)(jax.random.split(k_act, n_episodes), carry.obs)
        carry, reward, terminated, truncated, _, _, tail, info = step_envs(env, k_env, carry, action, 1.0, env_params)
        ends_here = alive & terminated
        out = (jnp.where(alive, reward, 0.0), alive, ends_here)
        tail_reward = jnp.where(ends_here, tail, tail_reward)
        sums = {k: sums[k] + jnp.where(alive, info[k], 0.0) for k in metrics}
        return (carry, alive & ~(terminated | truncated), tail_reward, sums), out

    zeros = jnp.zeros(n_episodes, jnp.float32)
    init = (carry, alive, zeros, {k: zeros for k in metrics})
    (_, _, tail_reward, sums), (rewards, alive_steps, terminated) = jax.lax.scan(
        one_step, init, jax.random.split(k_run, env.horizon)
    )
    return Episodes(rewards.T, alive_steps.sum(0), terminated.any(0), tail_reward, sums or None)


def evaluation_rollout(env, act: Actor, key, requested: int) -> Episodes:
    """The env's evaluation episodes (`FunctionalEnv.evaluation_params` and `evaluation_starts`;
    `requested` fresh ones unless the env fixes their number, e.g. one per validation day)."""
    n = env.evaluation_episode_count(requested)
    k_reset, _ = jax.random.split(key)  # the key `rollout_episodes` would reset with
    params = env.evaluation_params
    return rollout_episodes(env, act, key, n, params, starts=env.evaluation_starts(k_reset, n, params))


def evaluate_episodes(
    rewards,
    lengths,
    gamma,
    *,
    horizon,
    absorbing_reward=None,
    objective=None,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    lam=0.5,
    beta=1.0,
    n_bootstrap: int = 200,
    seed: int = 0,
    confidence: float = 0.95,
) -> dict:
    """Every measure of docs/math.md §2 on evaluation episodes, plus bootstrap intervals.

    Bootstrap: resample episodes with replacement `n_bootstrap` times; the
    interval of each reward-based measure (and of `objective`, if given) is the
    percentile interval at `confidence`. One run of `evaluation.measured.measure_runs`.
    """
    rewards = checked_episodes(
        rewards, gamma, horizon=horizon, absorbing_reward=absorbing_reward, alphas=alphas, lam=lam, beta=beta
    )
    n = rewards.shape[0]
    lengths = np.full(n, rewards.shape[1]) if lengths is None else np.broadcast_to(np.asarray(lengths), (n,))
    tail = None if absorbing_reward is None else np.broadcast_to(np.asarray(absorbing_reward, float), (n,))
    (out,) = measure_runs(
        EpisodeBatch(rewards[None], lengths[None], None if tail is None else tail[None]),
        gamma,
        horizon,
        alphas,
        objectives=None if objective is None else [objective],
        n_bootstrap=n_bootstrap,
        seed=seed,
        confidence=confidence,
        lam=lam,
        beta=beta,
        devices=1,
    )
    return out


def occupancy_samples(env, episodes: Episodes, gamma, n_samples: int, seed) -> np.ndarray:
    """Rewards distributed as the discounted occupancy measure of `episodes` (docs/math.md §5).

    The episodes' weighted sample (`episodes_sample`, the one every measure is taken on, its
    absorbing tails included) resampled with its exact weights: n_samples independent draws,
    exact at any horizon and gamma (no chain to mix), from `np.random.default_rng(seed)`.
    Numpy; `episodes` are one run's.
    """
    r, w = episodes_sample(env, episodes, gamma)
    return resample(r, w, n_samples, seed)


# --- one entry for both rollout paths (the host envs' implementations: `evaluation.host`) ------


@functools.singledispatch
def run_evaluations(env, policies, n_episodes: int, seed: int, key_indices=None):
    """Every run's deterministic and stochastic episodes (`policies` a `TrainedPolicy` of runs stacked
    [n_runs, ...]) -> (episodes, episodes), each stacked [n_runs, ...]; numpy arrays. On a JAX env
    run i plays key `key_indices[i]` (default i) of `split(PRNGKey(seed), ...)`, which does not depend
    on how many keys are split: a block of a group's runs plays the keys they play in the group."""
    raise RewardRiskError(f"{type(env).__name__} is not an env rewardrisk can evaluate (a FunctionalEnv or HostEnv)")


@run_evaluations.register
def _(env: FunctionalEnv, policies, n_episodes: int, seed: int, key_indices=None):
    """The runs at once, in one vmapped program, cut into one block per device as training is (of at
    least `MIN_WIDTH` runs: a run's numbers are then those of any wider block)."""
    n_runs = policies.n_runs
    indices = np.arange(n_runs) if key_indices is None else np.asarray(key_indices, np.int64)
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(seed), int(indices.max()) + 1))[indices]
    program = _evaluation_program(env, policies.network, n_episodes)
    placed = training_devices(n_runs)
    blocks = split_runs((policies.params, keys), len(placed), 1 if key_indices is None else MIN_WIDTH)
    outputs = [program(*jax.device_put(block, device)) for block, device in zip(blocks, placed)]
    return join_runs(outputs, n_runs)


@functools.lru_cache(maxsize=16)
def _evaluation_program(env, network, n_episodes: int):
    """(params, keys) [n_runs, ...] -> the deterministic policy's episodes and the stochastic one's,
    compiled once per env, policy and number of episodes. Both play the same keys side by side:
    the program holds the env's step once (a Brax robot's evaluation compiled in half the time)."""

    def one_run(params, key):
        def play(deterministic):  # a traced flag: both policies' episodes are one rollout, vmapped
            def act(k, obs):
                dist = network.distribution(params, obs)
                return jnp.where(deterministic, network.mode(dist), network.sample(k, dist))

            return evaluation_rollout(env, act, key, n_episodes)

        both = jax.vmap(play)(jnp.asarray([True, False]))  # one copy of the env's step in the program
        return jax.tree.map(lambda x: x[0], both), jax.tree.map(lambda x: x[1], both)

    key = programs.key_of(env, network, n_episodes)
    return programs.CachedProgram(jax.vmap(one_run), key, "evaluation")
