"""Evaluation on host (gymnasium) envs: complete episodes, as `evaluation.episodes` gives
them for the JAX envs.

An actor here acts on a batch: `act(key, obs [E, obs]) -> actions [E, ...]`;
`TrainedPolicy.batch_actor(deterministic)` makes one from a trained policy,
normalising observations with the statistics it was trained with.
"""

from __future__ import annotations

import jax
import numpy as np

from rewardrisk.envs.host import HostEnv
from rewardrisk.evaluation.episodes import Episodes, run_evaluations
from rewardrisk.rl.host_rollout import env_action


def host_episodes(env, act, n_episodes: int, seed: int, n_envs: int = 8) -> Episodes:
    """n_episodes complete episodes: each of n_envs envs runs its share of them (no bias
    towards short episodes), seeded from `seed`. Arrays are numpy."""
    n_envs = 1 if env.single_instance else max(1, min(n_envs, n_episodes))
    quota = np.full(n_envs, n_episodes // n_envs) + (np.arange(n_envs) < n_episodes % n_envs)
    vec = env.vector_env(n_envs)
    T = env.horizon
    rewards, lengths = np.zeros((n_episodes, T)), np.zeros(n_episodes, np.int64)
    terminated_out, tail = np.zeros(n_episodes, bool), np.zeros(n_episodes)
    slot = np.cumsum(quota) - quota  # the next episode row of each env
    finished = np.zeros(n_envs, np.int64)
    current = np.zeros((n_envs, T))
    time = np.zeros(n_envs, np.int64)
    key = jax.random.PRNGKey(seed)
    try:
        obs, _ = vec.reset(seed=int(seed))
        while (finished < quota).any():
            key, k_act = jax.random.split(key)
            obs, reward, terminated, truncated, _ = vec.step(env_action(env.action_space, act(k_act, obs)))
            current[np.arange(n_envs), np.minimum(time, T - 1)] = reward
            time += 1
            for e in np.flatnonzero(terminated | truncated):
                if finished[e] < quota[e]:
                    row = slot[e] + finished[e]
                    rewards[row, : time[e]] = current[e, : time[e]]
                    lengths[row], terminated_out[row] = time[e], bool(terminated[e])
                    tail[row] = env.absorbing_reward if terminated[e] else 0.0
                    finished[e] += 1
                current[e], time[e] = 0.0, 0
    finally:
        vec.close()
    return Episodes(rewards, lengths, terminated_out, tail)  # type: ignore[arg-type]  # numpy here, as documented


@run_evaluations.register
def _(env: HostEnv, policies, n_episodes: int, seed: int, key_indices=None):
    """Run by run on the host, each with its observation statistics; stacked like the JAX path's
    (`key_indices` concern the JAX path: a host env's runs are evaluated one by one)."""
    n_runs = policies.n_runs
    det, sto = [], []
    for i in range(n_runs):
        run = policies.run(i)
        det.append(host_episodes(env, run.batch_actor(True), n_episodes, seed + i))
        sto.append(host_episodes(env, run.batch_actor(False), n_episodes, seed + n_runs + i))
    stack = lambda eps: jax.tree.map(lambda *xs: np.stack(xs), *eps)  # noqa: E731
    return stack(det), stack(sto)
