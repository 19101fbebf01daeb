"""The reward histograms' samples at the paper's long horizons (docs/math.md §5).

A clock task pays the in-episode time k as its reward, so a sample's value is its time index and
the sample's law can be compared with the occupancy measure written down by hand: without a fall,
P(k) = gamma^k (1 - gamma) / (1 - gamma^T), k < T; with a fall after step 99 (the episode's 100th
step terminates), the steps k < 100 keep their mass and the absorbing tail, paying 0, has the rest,
(gamma^100 - gamma^T) / (1 - gamma^T) = 0.759 at T = 500, gamma = 0.999. A restart chain started in
phase misses both at this gamma (its mean k 111 against 228.7, its tail share 0.30): it mixes over
thousands of steps. Both rollout paths are checked, and the RCVaR a histogram is drawn with is the
RCVaR of the histogram's own sample.
"""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium import spaces

from rewardrisk.envs.base import Discrete, FunctionalEnv
from rewardrisk.envs.host import HostEnv
from rewardrisk.evaluation.episodes import evaluate_episodes, occupancy_samples, rollout_episodes
from rewardrisk.evaluation.host import host_episodes
from rewardrisk.risk import measures as m

T, GAMMA, FALL_AFTER = 500, 0.999, 99
N_SAMPLES = 1_000_000  # TV over 500 values from n draws: about 0.5 sum_k sqrt(2 p_k / (pi n)) = 0.009


class FunctionalClock(FunctionalEnv):
    """Reward k at step k; the step with index `fall_at` terminates (None: never)."""

    name, horizon, gamma = "clock", T, GAMMA
    action_space, observation_size, observation_bounds = Discrete(1), 2, ((0.0, 0.0), (1.0, 1.0))

    def __init__(self, fall_at=None):
        self.fall_at = fall_at

    def _reset(self, key, params):
        return jnp.zeros((), jnp.int32)

    def _step(self, key, k, action, params):
        falls = jnp.bool_(False) if self.fall_at is None else k == self.fall_at
        return k + 1, k.astype(jnp.float32), falls

    def _observe(self, k, params):
        return jnp.zeros(1)


class Clock(gymnasium.Env):
    """The same task as a gymnasium env (its time limit T comes from the HostEnv)."""

    observation_space = spaces.Box(0.0, 1.0, (1,), np.float32)
    action_space = spaces.Discrete(1)

    def __init__(self, fall_at=None):
        self.fall_at, self.k = fall_at, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        k, self.k = self.k, self.k + 1
        return np.zeros(1, np.float32), float(k), k == self.fall_at, False, {}


def exact_law(fall_at):
    """P(k) of the steps k < T, by hand, and the tail's mass (0 without a fall)."""
    k = np.arange(T)
    p = GAMMA**k * (1 - GAMMA) / (1 - GAMMA**T)
    if fall_at is None:
        return p, 0.0
    return np.where(k <= fall_at, p, 0.0), float(p[fall_at + 1 :].sum())


def clock_episodes(path, fall_at, n):
    if path == "jax":
        env = FunctionalClock(fall_at)
        return env, rollout_episodes(env, lambda key, obs: jnp.int32(0), jax.random.PRNGKey(0), n)
    env = HostEnv(lambda: Clock(fall_at), name="user:clock", gamma=GAMMA, horizon=T)
    return env, host_episodes(env, lambda key, obs: np.zeros(len(obs), np.int64), n, seed=0, n_envs=2)


@pytest.mark.parametrize("path", ["jax", "host"])
@pytest.mark.parametrize("fall_at", [None, FALL_AFTER])
def test_occupancy_samples_follow_the_exact_law_at_gamma_0999(path, fall_at):
    env, episodes = clock_episodes(path, fall_at, 2)
    samples = occupancy_samples(env, episodes, GAMMA, N_SAMPLES, seed=0)
    p, tail = exact_law(fall_at)
    freq = np.bincount(samples.astype(int), minlength=T) / len(samples)
    tail_share = freq[0] - p[0]  # the tail pays 0, as does step 0 (whose share is p[0] in law)
    assert tail_share == pytest.approx(tail, abs=0.02)
    freq[0] -= tail_share
    assert 0.5 * (np.abs(freq - p).sum() + abs(tail_share - tail)) < 0.02  # total variation
    k = np.arange(T)
    if fall_at is None:  # the mean time index: 228.7 (a chain started in phase: 111)
        assert np.sum(k * p) == pytest.approx(228.74, abs=0.01)
        assert np.mean(samples) == pytest.approx(np.sum(k * p), rel=0.01)
    else:  # the tail: 0.759 (a chain started in phase: 0.30); the steps' mean time index
        assert tail == pytest.approx(0.759, abs=0.001)
        assert np.mean(samples[samples > 0]) == pytest.approx(np.sum(k[1:] * p[1:]) / p[1:].sum(), rel=0.01)


def test_a_histograms_rcvar_is_its_own_samples():
    """The RCVaR drawn over a histogram (the evaluation's, from the episodes' exact weights) is the
    RCVaR of the histogram's sample, within Monte Carlo error: at alpha 0.9 it averages the tail's
    zeros (mass 0.759) and the lowest steps up to mass 0.9, k < 56 (4.39); 4 sd of the sample's mean
    over its lowest 90 % is under 0.05 at 10^6 draws."""
    env, episodes = clock_episodes("jax", FALL_AFTER, 3)
    out = evaluate_episodes(
        np.asarray(episodes.rewards),
        np.asarray(episodes.lengths),
        GAMMA,
        horizon=T,
        absorbing_reward=np.asarray(episodes.tail_reward),
        alphas=(0.9,),
        n_bootstrap=2,
    )
    samples = occupancy_samples(env, episodes, GAMMA, N_SAMPLES, seed=1)
    own = float(m.rcvar(jnp.asarray(samples, jnp.float32), jnp.full(len(samples), 1.0 / len(samples)), 0.9))
    assert out["rcvar"]["0.9"] == pytest.approx(own, abs=0.05)
    assert 4.3 < own < 4.5  # not the trivial 0 of the tail alone


def test_occupancy_samples_are_seeded_and_never_draw_padding():
    env, episodes = clock_episodes("jax", 3, 2)  # lengths 4: 496 padded steps per episode
    a = occupancy_samples(env, episodes, GAMMA, 5000, seed=[7, 1])
    np.testing.assert_array_equal(a, occupancy_samples(env, episodes, GAMMA, 5000, seed=[7, 1]))
    assert not np.array_equal(a, occupancy_samples(env, episodes, GAMMA, 5000, seed=[7, 2]))
    assert set(np.unique(a)) == {0.0, 1.0, 2.0, 3.0}  # the tail's 0 and steps 0-3, never a pad
