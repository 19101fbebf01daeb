"""Rollouts over gymnasium vector envs on the host, for the same update as `rollout`.

The segment's sampling noise is drawn in one compiled call, from the keys the
`lax.scan` rollout splits; each vector step's policy step (action, log-probability,
critic values) is then the networks' numpy forward pass, which costs a fraction of
a jit call's dispatch (docs/benchmarks.md §7). The envs step in this process
(`SyncVectorEnv`) or in subprocesses (`AsyncVectorEnv`). A segment comes back as
the very `Transition` the `lax.scan` rollout builds, so occupancy weights,
advantages and the PPO/TRPO update are shared. Beyond it the host path reports *cuts*: an env's own
truncation before the horizon, bootstrapped from the critic's value of the final
observation (a truncation is not a termination, docs/math.md §5.1).

Observation normalisation (optional): a running mean and variance of the raw
observations (updated every step, as SB3's VecNormalize does), observations
scaled to (obs - mean) / sqrt(var + 1e-8) and clipped to [-10, 10]. The
statistics are part of the run's state and of its checkpoints.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs.base import Box
from rewardrisk.envs.host import HostEnv
from rewardrisk.rl.networks import critic
from rewardrisk.rl.rollout import Segment, Transition, close_returns, make_rollout

OBS_CLIP = 10.0
OBS_EPS = 1e-8


class ObsNorm(NamedTuple):
    """Running statistics of the raw observations (float64 on the host)."""

    mean: np.ndarray
    var: np.ndarray
    n_seen: np.ndarray  # scalar: how many observations the statistics summarise


def init_obs_norm(size: int) -> ObsNorm:
    return ObsNorm(np.zeros(size), np.ones(size), np.asarray(1e-4))


def update_obs_norm(norm: ObsNorm, batch: np.ndarray) -> ObsNorm:
    """Chan et al.'s parallel update of mean and variance with a batch [n, size]."""
    batch = np.asarray(batch, np.float64)
    n = batch.shape[0]
    mean_b, var_b = batch.mean(0), batch.var(0)
    total = norm.n_seen + n
    delta = mean_b - norm.mean
    mean = norm.mean + delta * n / total
    m2 = norm.var * norm.n_seen + var_b * n + delta**2 * norm.n_seen * n / total
    return ObsNorm(mean, m2 / total, np.asarray(total))


def normalise_obs(norm: ObsNorm | None, obs) -> np.ndarray:
    if norm is None:
        return np.asarray(obs, np.float32)
    scaled = (np.asarray(obs, np.float64) - norm.mean) / np.sqrt(norm.var + OBS_EPS)
    return np.clip(scaled, -OBS_CLIP, OBS_CLIP).astype(np.float32)


def action_bounds(action_space: Box) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(action_space.low, np.float32), np.asarray(action_space.high, np.float32)


def env_action(action_space, action, bounds=None) -> np.ndarray:
    """A policy's action as a gymnasium env takes it: clipped to a Box's bounds (`bounds`: its
    `action_bounds`, converted once by a caller that steps often), or an integer."""
    if not isinstance(action_space, Box):
        return np.asarray(action).astype(np.int64)
    low, high = bounds if bounds is not None else action_bounds(action_space)
    return np.clip(action, low, high).astype(np.float32, copy=False)


@functools.partial(jax.jit, static_argnums=(0, 2, 3))
def _segment_noise(policy, key, n_steps: int, n_envs: int):
    """The sampling noise of each step, from the k_act `rollout` splits for it:
    split(split(key, n)[i])[0]. One call a segment; a step then only transforms its noise."""
    act_keys = jax.vmap(lambda k: jax.random.split(k)[0])(jax.random.split(key, n_steps))
    return jax.vmap(lambda k: policy.noise(k, (n_envs,)))(act_keys)


@functools.partial(jax.jit, static_argnums=(6, 7, 8))
def _episode_returns(running, reward, time, terminated, done, tail, horizon: int, absorbing: bool, gamma: float):
    """Each ending episode's discounted return over a segment [T, E], by the `lax.scan`
    rollout's own step (`close_returns`), in one call -> (running returns after it, returns)."""

    def step(ret, xs):
        reward, time, terminated, done, tail = xs
        return close_returns(ret, reward, time, terminated, done, tail, gamma, horizon, absorbing)

    return jax.lax.scan(step, running, (reward, time, terminated, done, tail))


class HostRollout:
    """A vector of wrapped envs of one HostEnv, kept running between segments; its
    state is the observation statistics (an `ObsNorm`, or None without normalisation)."""

    compiled = False

    def __init__(
        self,
        env: HostEnv,
        policy,
        n_envs: int,
        gamma: float,
        *,
        asynchronous: bool = False,
        normalize_obs: bool = False,
    ):
        self.env, self.policy, self.n_envs, self.gamma = env, policy, n_envs, float(gamma)
        self.asynchronous, self.normalize_obs = asynchronous, normalize_obs
        self.vec: gymnasium.vector.VectorEnv | None = None
        self.norm: ObsNorm | None = None
        space = env.action_space
        self._continuous = isinstance(space, Box)
        self._n_act = space.shape[0] if isinstance(space, Box) else 1
        self._bounds = action_bounds(space) if isinstance(space, Box) else None  # once, not every step
        self._values = jax.jit(critic)

    def init_state(self, key) -> ObsNorm | None:
        return init_obs_norm(self.env.observation_size) if self.normalize_obs else None

    def open(self, seed: int, state: ObsNorm | None = None) -> ObsNorm | None:
        """Start the envs, seeded with `seed`; -> the statistics after their first observations."""
        self.vec = vec = self.env.vector_env(self.n_envs, self.asynchronous)
        self.norm = (state if state is not None else self.init_state(None)) if self.normalize_obs else None
        raw, _ = vec.reset(seed=int(seed))
        self._raw = np.asarray(raw, np.float64)
        self._observe_raw(self._raw)
        self.time = np.zeros(self.n_envs, np.int64)
        self.discounted_return = jnp.zeros(self.n_envs, jnp.float32)
        return self.norm

    def _act(self, policy_params, critic_params, obs, noise) -> np.ndarray:
        """[E, action + 1 + C]: action, log-probability, values; in numpy, on numpy parameters
        (no dispatch a step; see `networks`)."""
        dist = self.policy.distribution(policy_params, obs, np)
        action = self.policy.sample_with(dist, noise, np)
        flat = action.reshape(obs.shape[0], -1).astype(np.float32)
        log_prob = self.policy.log_prob(dist, action, np)[:, None]
        return np.concatenate([flat, log_prob, critic(critic_params, obs, np)], axis=-1, dtype=np.float32)

    def _observe_raw(self, raw):
        if self.norm is not None:
            self.norm = update_obs_norm(self.norm, raw)

    def observation(self) -> np.ndarray:
        return normalise_obs(self.norm, self._raw)

    def collect(self, state, policy_params, critic_params, key, n_steps: int) -> tuple[Segment, ObsNorm | None]:
        """n_steps vector steps; each step's sampling noise from the k_act `rollout` splits for it.

        The loop only acts and steps (the noise of the whole segment drawn in one call, not one a
        step); returns and tails follow in one pass over the segment. `state`: the statistics
        `open` or the last segment returned (the rollout keeps them in float64 between steps)."""
        if self.vec is None:
            raise RuntimeError("HostRollout.collect before open")
        if self.normalize_obs:
            self.norm = state
        E, T, n_act = self.n_envs, self.env.horizon, self._n_act
        noise = np.asarray(_segment_noise(self.policy, key, n_steps, E))
        policy_np, critic_np = jax.tree.map(np.asarray, (policy_params, critic_params))  # once a segment
        obs_l: list[np.ndarray] = []
        packed_l: list[np.ndarray] = []
        reward_l: list[np.ndarray] = []
        term_l: list[np.ndarray] = []
        trunc_l: list[np.ndarray] = []
        time_l: list[np.ndarray] = []
        cut_value = None
        for i in range(n_steps):
            obs = self.observation()
            packed = self._act(policy_np, critic_np, obs, noise[i])
            action = packed[:, :n_act] if self._continuous else packed[:, 0]
            raw, reward, terminated, truncated, info = self.vec.step(
                env_action(self.env.action_space, action, self._bounds)
            )
            truncated = truncated & ~terminated
            if truncated.any():
                cut = truncated & (self.time + 1 < T)
                if cut.any():  # an env's own truncation: bootstrap from the critic at its final observation
                    final = np.stack([info["final_obs"][e] if cut[e] else raw[e] for e in range(E)])
                    values = np.asarray(self._values(critic_params, normalise_obs(self.norm, final)))
                    cut_value = np.zeros((n_steps,) + values.shape, np.float32) if cut_value is None else cut_value
                    cut_value[i] = np.where(cut[:, None], values, 0.0)
            obs_l.append(obs)
            packed_l.append(packed)
            reward_l.append(reward)
            term_l.append(terminated)
            trunc_l.append(truncated)
            time_l.append(self.time)
            self.time = np.where(terminated | truncated, 0, self.time + 1)
            self._raw = raw
            self._observe_raw(raw)
        packed = np.stack(packed_l)
        reward = jnp.asarray(np.stack(reward_l), jnp.float32)
        terminated, truncated, time = np.stack(term_l), np.stack(trunc_l), np.stack(time_l)
        at_horizon = truncated & (time + 1 >= T)
        cut = truncated & ~at_horizon
        tail = jnp.asarray(np.where(terminated, self.env.absorbing_reward, 0.0), jnp.float32)
        time_j, terminated_j = jnp.asarray(time, jnp.int32), jnp.asarray(terminated)
        self.discounted_return, episode_return = _episode_returns(
            self.discounted_return,
            reward,
            time_j,
            terminated_j,
            jnp.asarray(terminated | truncated),
            tail,
            T,
            self.env.absorbing_termination,
            self.gamma,
        )
        action = packed[..., :n_act] if self._continuous else packed[..., 0].astype(np.int32)
        trans = Transition(
            obs=jnp.asarray(np.stack(obs_l)),
            action=jnp.asarray(action),
            log_prob=jnp.asarray(packed[..., n_act]),
            reward=reward,
            time=time_j,
            terminated=terminated_j,
            truncated=jnp.asarray(at_horizon),
            value=jnp.asarray(packed[..., n_act + 1 :]),
            episode_return=episode_return,
            tail_reward=tail,
        )
        last_value = self._values(critic_params, self.observation())
        if cut_value is None:
            cut_value = np.zeros(packed.shape[:2] + (packed.shape[-1] - n_act - 1,), np.float32)
        return Segment(trans, last_value, jnp.asarray(cut), jnp.asarray(cut_value)), self.norm

    def close(self) -> None:
        if self.vec is not None:
            self.vec.close()
            self.vec = None


make_rollout.register(HostEnv, HostRollout)
