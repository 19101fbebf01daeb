"""The host rollout and the wrappers by hand: each number a segment records, recomputed here
from the env's rules, the policy and the keys, on tiny envs stepped in this process.

These are the fast unit tests the mutation run (docs/mutation.md) uses for `rl/host_rollout.py`
and `envs/wrappers.py`; `test_host.py` trains through them end to end.
"""

import re

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium import spaces

from rewardrisk.envs.base import Box
from rewardrisk.envs.host import HostEnv
from rewardrisk.envs.wrappers import (
    AbsorbingTermination,
    ActionNoise,
    RewardNoise,
    TimeRemaining,
)
from rewardrisk.errors import RewardRiskError
from rewardrisk.rl.host_rollout import (
    OBS_CLIP,
    HostRollout,
    ObsNorm,
    _episode_returns,
    _segment_noise,
    action_bounds,
    env_action,
    init_obs_norm,
    normalise_obs,
    update_obs_norm,
)
from rewardrisk.rl.networks import CategoricalPolicy, GaussianPolicy, critic, init_critic

GAMMA = 0.9


class Counter(gymnasium.Env):
    """Observation [k, 10 k] (the HostEnv appends the time remaining); reward k + a (the first
    action component, or the integer action); terminates after `fall_at` steps, truncates itself
    after `cut_at` steps."""

    def __init__(self, discrete=False, fall_at=None, cut_at=None):
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Discrete(3) if discrete else spaces.Box(-0.5, 0.5, (2,), np.float32)
        self.fall_at, self.cut_at, self.k, self.received = fall_at, cut_at, 0, []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.array([0.0, 0.0], np.float32), {}

    def step(self, action):
        self.received.append(np.array(action))
        a = float(np.ravel(action)[0])
        reward = self.k + a
        self.k += 1
        terminated = self.fall_at is not None and self.k >= self.fall_at
        truncated = self.cut_at is not None and self.k >= self.cut_at
        return np.array([self.k, 10.0 * self.k], np.float32), reward, terminated, truncated, {}


def host_env(horizon=5, absorbing=None, **kwargs):
    def make():
        env = Counter(**kwargs)
        return AbsorbingTermination(env, absorbing) if absorbing is not None else env

    return HostEnv(make, name="user:counter", gamma=GAMMA, horizon=horizon)


def policy_for(env):
    space = env.action_space
    return GaussianPolicy(space.shape[0]) if isinstance(space, Box) else CategoricalPolicy(space.n)


def networks(env, policy, seed=0, n_values=1):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return policy.init(k1, env.observation_size), init_critic(k2, env.observation_size, n_values)


def segment(env, n_envs, n_steps, key=1, normalize_obs=False, n_values=1):
    """One segment of a fresh rollout (envs reset with seed 0) and the rollout, closed."""
    policy = policy_for(env)
    params, critic_params = networks(env, policy, n_values=n_values)
    rollout = HostRollout(env, policy, n_envs, GAMMA, normalize_obs=normalize_obs)
    state = rollout.open(0)
    try:
        seg, norm = rollout.collect(state, params, critic_params, jax.random.PRNGKey(key), n_steps)
        envs = [e.unwrapped for e in rollout.vec.unwrapped.envs]
    finally:
        rollout.close()
    return seg, norm, envs, (policy, params, critic_params, rollout)


# --- numbers and bounds --------------------------------------------------------------------


def test_obs_norm_starts_from_a_tiny_count_and_weights_batches_by_size():
    norm = init_obs_norm(3)
    assert norm.mean.tolist() == [0, 0, 0] and norm.var.tolist() == [1, 1, 1] and float(norm.n_seen) == 1e-4
    one = update_obs_norm(norm, np.array([[2.0, 4.0, -6.0]]))
    # one observation against a prior of weight 1e-4: the mean moves to it all but 1e-4 / (1 + 1e-4)
    w = 1 / (1 + 1e-4)
    assert one.mean == pytest.approx([2 * w, 4 * w, -6 * w], rel=1e-12)
    assert one.var == pytest.approx(1e-4 * w + np.array([4.0, 16.0, 36.0]) * 1e-4 * w**2, rel=1e-12)
    assert float(one.n_seen) == pytest.approx(1 + 1e-4, rel=1e-12)
    two = update_obs_norm(one, np.array([[0.0, 0.0, 0.0], [4.0, 8.0, -12.0]]))
    assert float(two.n_seen) == pytest.approx(3 + 1e-4, rel=1e-12)
    data = np.array([[2.0, 4.0, -6.0], [0.0, 0.0, 0.0], [4.0, 8.0, -12.0]])
    assert two.mean == pytest.approx(data.mean(0), rel=1e-3) and two.var == pytest.approx(data.var(0), rel=1e-3)


def test_obs_norm_sums_float32_observations_in_float64():
    batch = np.random.default_rng(0).normal(1e4, 1.0, (1000, 2)).astype(np.float32)  # float32 loses 1e-5 here
    norm = update_obs_norm(ObsNorm(np.zeros(2), np.ones(2), np.asarray(0.0)), batch)
    exact = batch.astype(np.float64)
    np.testing.assert_allclose(norm.mean, exact.mean(0), rtol=1e-12)
    np.testing.assert_allclose(norm.var, exact.var(0), rtol=1e-9)


def test_normalised_observations_are_scaled_clipped_both_ways_and_float32():
    norm = ObsNorm(np.array([1.0, -2.0]), np.array([4.0, 0.25]), np.asarray(10.0))
    out = normalise_obs(norm, np.array([[3.0, -2.5], [100.0, -100.0], [-100.0, 100.0]]))
    assert out.dtype == np.float32
    assert out[0] == pytest.approx([2 / np.sqrt(4 + 1e-8), -0.5 / np.sqrt(0.25 + 1e-8)], rel=1e-6)
    assert out[1].tolist() == [OBS_CLIP, -OBS_CLIP] and out[2].tolist() == [-OBS_CLIP, OBS_CLIP]
    assert normalise_obs(ObsNorm(np.zeros(1), np.zeros(1), np.asarray(1.0)), np.array([[1e-5]]))[0, 0] == pytest.approx(
        1e-5 / 1e-4, rel=1e-5
    )  # the 1e-8 inside the root keeps a constant feature finite
    raw = np.array([[1.5, -7.0]], np.float64)
    assert normalise_obs(None, raw).dtype == np.float32 and normalise_obs(None, raw).tolist() == [[1.5, -7.0]]


def test_env_actions_are_clipped_to_each_bound_or_made_integers():
    space = Box(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), (2,))
    low, high = action_bounds(space)
    assert low.dtype == high.dtype == np.float32 and low.tolist() == [-1, 0] and high.tolist() == [1, 2]
    action = np.array([[-3.0, 5.0], [0.5, -1.0], [2.0, 1.5]])
    expected = [[-1, 2], [0.5, 0], [1, 1.5]]
    assert env_action(space, action).tolist() == expected
    assert env_action(space, action, (low, high)).tolist() == expected
    assert env_action(space, action).dtype == np.float32
    discrete = env_action(spaces.Discrete(3), np.array([2.0, 0.0, 1.0], np.float32))
    assert discrete.dtype == np.int64 and discrete.tolist() == [2, 0, 1]


def test_segment_noise_is_the_noise_rollout_draws_from_each_steps_key():
    policy = GaussianPolicy(2)
    key = jax.random.PRNGKey(7)
    noise = np.asarray(_segment_noise(policy, key, 4, 3))
    assert noise.shape == (4, 3, 2)
    for i, step_key in enumerate(jax.random.split(key, 4)):
        expected = policy.noise(jax.random.split(step_key)[0], (3,))
        np.testing.assert_array_equal(noise[i], np.asarray(expected))


def test_episode_returns_discount_each_episode_and_carry_the_running_return():
    # one env, 5 steps: an episode ends at step 1 (terminated, tail 0.5 for T - k - 1 = 2 steps), one at 4
    reward = jnp.array([[1.0], [2.0], [3.0], [4.0], [5.0]])
    time = jnp.array([[1], [2], [0], [1], [2]], jnp.int32)
    terminated = jnp.array([[False], [True], [False], [False], [False]])
    done = jnp.array([[False], [True], [False], [False], [True]])
    tail = jnp.array([[0.0], [0.5], [0.0], [0.0], [0.0]])
    running = jnp.array([10.0])  # the discounted return of step 0, from the segment before
    after, returns = _episode_returns(running, reward, time, terminated, done, tail, 5, True, GAMMA)
    g = GAMMA
    first = 10.0 + g * 1.0 + g**2 * 2.0 + 0.5 * (g**3 + g**4)
    second = 3.0 + g * 4.0 + g**2 * 5.0
    assert np.asarray(returns)[:, 0] == pytest.approx([0, first, 0, 0, second], rel=1e-6)
    assert float(after[0]) == 0.0
    _, no_tail = _episode_returns(running, reward, time, terminated, done, tail, 5, False, GAMMA)
    assert float(no_tail[1, 0]) == pytest.approx(10.0 + g * 1.0 + g**2 * 2.0, rel=1e-6)


# --- a segment by hand ---------------------------------------------------------------------


def test_a_segment_records_what_the_envs_were_sent_and_returned():
    env = host_env(horizon=3)
    seg, norm, envs, (policy, params, critic_params, _) = segment(env, n_envs=2, n_steps=5)
    t = seg.transitions
    assert norm is None
    assert t.obs.shape == (5, 2, 3) and t.action.shape == (5, 2, 2) and t.value.shape == (5, 2, 1)
    assert np.asarray(t.time)[:, 0].tolist() == [0, 1, 2, 0, 1]
    assert np.asarray(t.truncated)[:, 0].tolist() == [False, False, True, False, False]
    assert not np.asarray(t.terminated).any() and not np.asarray(seg.cut).any()
    assert np.asarray(seg.cut_value).shape == (5, 2, 1) and not np.asarray(seg.cut_value).any()
    assert np.asarray(t.obs)[:, 0, 0].tolist() == [0, 1, 2, 0, 1]
    noise = np.asarray(_segment_noise(policy, jax.random.PRNGKey(1), 5, 2))
    params_np, critic_np = jax.tree.map(np.asarray, (params, critic_params))
    for i in range(5):  # the numpy forward pass, exactly
        obs_i = np.asarray(t.obs[i])
        dist_np = policy.distribution(params_np, obs_i, np)
        np.testing.assert_array_equal(np.asarray(t.action[i]), policy.sample_with(dist_np, noise[i], np))
        np.testing.assert_array_equal(np.asarray(t.value[i]), critic(critic_np, obs_i, np).astype(np.float32))
        log_prob = policy.log_prob(dist_np, policy.sample_with(dist_np, noise[i], np), np)
        np.testing.assert_array_equal(np.asarray(t.log_prob[i]), log_prob.astype(np.float32))
    for i in range(5):
        dist = policy.distribution(params, t.obs[i])
        action = np.asarray(policy.sample_with(dist, noise[i], np))
        assert np.asarray(t.action[i]) == pytest.approx(action, abs=1e-6)
        assert np.asarray(t.log_prob[i]) == pytest.approx(np.asarray(policy.log_prob(dist, action)), abs=1e-5)
        for e in range(2):  # the env got the action clipped to its bounds; its reward is k + a_0
            sent = np.clip(action[e], -0.5, 0.5)
            assert envs[e].received[i] == pytest.approx(sent, abs=1e-6)
            assert float(t.reward[i, e]) == pytest.approx(float(t.obs[i, e, 0]) + sent[0], abs=1e-6)
    assert np.asarray(t.value) == pytest.approx(np.asarray(critic(critic_params, t.obs)), abs=1e-6)
    last_obs = np.array([[2.0, 20.0, 1 / 3]] * 2, np.float32)  # two steps into the second episode
    assert np.asarray(seg.last_value) == pytest.approx(np.asarray(critic(critic_params, last_obs)), abs=1e-6)
    rewards = np.asarray(t.reward)
    full = rewards[0] + GAMMA * rewards[1] + GAMMA**2 * rewards[2]
    assert np.asarray(t.episode_return)[2] == pytest.approx(full, rel=1e-6)
    assert not np.asarray(t.episode_return)[[0, 1, 3, 4]].any() and not np.asarray(t.tail_reward).any()


def test_a_discrete_segment_sends_integers_and_records_them():
    env = host_env(horizon=4, discrete=True)
    seg, _, envs, (policy, params, _, _) = segment(env, n_envs=1, n_steps=4)
    t = seg.transitions
    assert t.action.shape == (4, 1) and t.action.dtype == jnp.int32
    sent = [int(a) for a in envs[0].received]
    assert sent == np.asarray(t.action)[:, 0].tolist() and set(sent) <= {0, 1, 2}
    assert np.asarray(t.reward)[:, 0] == pytest.approx([k + a for k, a in enumerate(sent)])
    dist = policy.distribution(params, t.obs)
    assert np.asarray(t.log_prob) == pytest.approx(np.asarray(policy.log_prob(dist, t.action)), abs=1e-5)


@pytest.mark.parametrize("x64", [False, True])
def test_a_termination_resets_the_clock_and_pays_the_absorbing_tail(x64):
    """Under x64 as well, in float32: a Python gamma once made the returns float64 there, which the
    scan over the segment refused."""
    env = host_env(horizon=6, absorbing=0.25, fall_at=2)
    with jax.enable_x64(x64):
        seg, _, _, _ = segment(env, n_envs=1, n_steps=6)
    t = seg.transitions
    assert t.episode_return.dtype == jnp.float32
    term = np.asarray(t.terminated)[:, 0]
    assert term.tolist() == [False, True, False, True, False, True]
    assert np.asarray(t.time)[:, 0].tolist() == [0, 1, 0, 1, 0, 1]
    assert np.asarray(t.tail_reward)[:, 0].tolist() == [0, 0.25, 0, 0.25, 0, 0.25]
    assert not np.asarray(t.truncated).any() and not np.asarray(seg.cut).any()
    r = np.asarray(t.reward)[:, 0]
    tail = 0.25 * sum(GAMMA**j for j in range(2, 6))
    assert np.asarray(t.episode_return)[:, 0] == pytest.approx(
        [0, r[0] + GAMMA * r[1] + tail, 0, r[2] + GAMMA * r[3] + tail, 0, r[4] + GAMMA * r[5] + tail], rel=1e-6
    )


def test_an_envs_own_cut_is_bootstrapped_per_env_and_the_horizon_is_not():
    env = host_env(horizon=3, cut_at=2)  # cuts itself at k = 2 < T = 3: every episode is cut
    seg, _, _, (_, _, critic_params, _) = segment(env, n_envs=2, n_steps=4, n_values=2)
    t = seg.transitions
    assert np.asarray(seg.cut)[:, 0].tolist() == [False, True, False, True]
    assert not np.asarray(t.truncated).any() and np.asarray(t.time)[:, 1].tolist() == [0, 1, 0, 1]
    final = np.array([[2.0, 20.0, 1 / 3]] * 2, np.float32)
    values = np.asarray(critic(critic_params, final))
    cut_value = np.asarray(seg.cut_value)
    assert cut_value.shape == (4, 2, 2)
    assert cut_value[1] == pytest.approx(values, abs=1e-6) and cut_value[3] == pytest.approx(values, abs=1e-6)
    assert not cut_value[[0, 2]].any()
    # at the horizon the env's own truncation is the task's end: no cut
    at_horizon = host_env(horizon=2, cut_at=2)
    seg2, _, _, _ = segment(at_horizon, n_envs=1, n_steps=4)
    assert np.asarray(seg2.transitions.truncated)[:, 0].tolist() == [False, True, False, True]
    assert not np.asarray(seg2.cut).any() and not np.asarray(seg2.cut_value).any()


def test_normalised_observations_follow_the_statistics_of_every_raw_observation():
    env = host_env(horizon=10)
    seg, norm, _, (_, _, critic_params, rollout) = segment(env, n_envs=2, n_steps=3, normalize_obs=True)
    raw = [np.array([[k, 10.0 * k, (10 - k) / 10]] * 2) for k in range(4)]  # the reset's, then each step's
    expected = init_obs_norm(3)
    seen = []
    for batch in raw:
        seen.append(expected)
        expected = update_obs_norm(expected, batch)
    assert norm.mean == pytest.approx(expected.mean) and norm.var == pytest.approx(expected.var)
    assert float(norm.n_seen) == pytest.approx(8 + 1e-4)
    obs = np.asarray(seg.transitions.obs)
    for i in range(3):  # step i acts on the observation normalised by the statistics after it arrived
        assert obs[i] == pytest.approx(normalise_obs(seen[i + 1], raw[i]), abs=1e-6)
    last = normalise_obs(expected, raw[3])
    assert np.asarray(seg.last_value) == pytest.approx(np.asarray(critic(critic_params, last)), abs=1e-6)
    assert rollout.vec is None  # closed


def test_a_second_segment_continues_the_envs_and_the_statistics():
    env = host_env(horizon=3)
    policy = policy_for(env)
    params, critic_params = networks(env, policy)
    rollout = HostRollout(env, policy, 1, GAMMA, normalize_obs=True)
    with pytest.raises(RuntimeError, match="^HostRollout.collect before open$"):
        rollout.collect(None, params, critic_params, jax.random.PRNGKey(0), 1)
    state = rollout.open(0)
    try:
        first, state = rollout.collect(state, params, critic_params, jax.random.PRNGKey(1), 2)
        second, state = rollout.collect(state, params, critic_params, jax.random.PRNGKey(2), 2)
    finally:
        rollout.close()
    assert np.asarray(first.transitions.time)[:, 0].tolist() == [0, 1]
    assert np.asarray(second.transitions.time)[:, 0].tolist() == [2, 0]
    assert float(state.n_seen) == pytest.approx(5 + 1e-4)
    # the episode's return spans both segments
    r = np.concatenate([np.asarray(first.transitions.reward)[:, 0], np.asarray(second.transitions.reward)[:, 0]])
    assert float(second.transitions.episode_return[0, 0]) == pytest.approx(r[0] + GAMMA * r[1] + GAMMA**2 * r[2])
    # given statistics are where a resumed rollout starts
    resumed = HostRollout(env, policy, 1, GAMMA, normalize_obs=True)
    start = ObsNorm(np.array([5.0, 5.0, 5.0]), np.array([2.0, 2.0, 2.0]), np.asarray(3.0))
    opened = resumed.open(0, start)
    resumed.close()
    assert float(opened.n_seen) == pytest.approx(4.0) and opened.mean == pytest.approx([3.75, 3.75, 4.0])
    plain = HostRollout(env, policy, 1, GAMMA)
    assert plain.init_state(None) is None and plain.open(0, start) is None
    plain.close()
    plain.close()  # closing twice is harmless


# --- wrappers by hand ----------------------------------------------------------------------


class Fixed(gymnasium.Env):
    """A flat Box env that returns what it is told and records the actions it gets."""

    def __init__(self, rewards=(1.0,), terminate_at=None, truncate_at=None, low=-1.0, high=1.0):
        self.observation_space = spaces.Box(-2.0, 3.0, (2,), np.float32)
        self.action_space = spaces.Box(low, high, (2,), np.float32)
        self.rewards, self.terminate_at, self.truncate_at = list(rewards), terminate_at, truncate_at
        self.k, self.received, self.dtypes = 0, [], []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k, self.reset_with = 0, (seed, options)
        return np.array([0.5, -0.5], np.float32), {"reset": True}

    def step(self, action):
        self.received.append(np.array(action, np.float64))
        self.dtypes.append(np.asarray(action).dtype)
        reward = self.rewards[self.k % len(self.rewards)]
        self.k += 1
        obs = np.array([self.k, -self.k], np.float32)
        return obs, reward, self.k == self.terminate_at, self.k == self.truncate_at, {"k": self.k}


def test_time_remaining_bounds_feature_and_the_step_a_termination_wins():
    env = TimeRemaining(Fixed(terminate_at=3), horizon=3)
    space = env.observation_space
    assert space.low.tolist() == [-2, -2, 0] and space.high.tolist() == [3, 3, 1] and space.dtype == np.float32
    obs, info = env.reset(seed=0)
    assert obs.tolist() == [0.5, -0.5, 1.0] and info == {"reset": True}
    obs, r, term, trunc, info = env.step(np.zeros(2))
    assert obs.tolist() == pytest.approx([1, -1, 2 / 3]) and (r, term, trunc) == (1.0, False, False)
    env.step(np.zeros(2))
    obs, _, term, trunc, _ = env.step(np.zeros(2))  # the horizon and a termination at once: terminated only
    assert obs[-1] == 0.0 and term is True and trunc is False
    obs, _ = env.reset()
    assert obs[-1] == 1.0
    truncating = TimeRemaining(Fixed(truncate_at=1), horizon=5)
    truncating.reset()
    assert truncating.step(np.zeros(2))[3] is True  # the env's own truncation passes through
    for bad in (0, -1):
        with pytest.raises(ValueError, match=rf"^horizon must be >= 1, got {bad}$"):
            TimeRemaining(Fixed(), horizon=bad)
    single = TimeRemaining(Fixed(), horizon=1)  # one step, then the horizon
    single.reset()
    obs, *_, trunc, _ = single.step(np.zeros(2))
    assert trunc is True and obs[-1] == 0.0
    image = Fixed()
    image.observation_space = spaces.Box(0, 1, (2, 2), np.float32)
    with pytest.raises(ValueError, match=r"^TimeRemaining needs a flat Box observation, got Box\(0\.0, 1\.0, \(2, 2\)"):
        TimeRemaining(image, horizon=3)
    image.observation_space = spaces.Discrete(4)
    with pytest.raises(ValueError, match=r"^TimeRemaining needs a flat Box observation, got Discrete\(4\)$"):
        TimeRemaining(image, horizon=3)


def test_time_remaining_gives_float32_observations_of_a_float64_env():
    class Float64(Fixed):
        def reset(self, *, seed=None, options=None):
            obs, info = super().reset(seed=seed, options=options)
            return obs.astype(np.float64) + 1e-9, info

    obs, _ = TimeRemaining(Float64(), horizon=4).reset()
    assert obs.dtype == np.float32 and obs.tolist() == [np.float32(0.5 + 1e-9), np.float32(-0.5 + 1e-9), 1.0]


def test_absorbing_termination_marks_only_terminations_and_refuses_non_finite_rewards():
    env = AbsorbingTermination(Fixed(terminate_at=2), reward=-0.5)
    assert env.absorbing_reward == -0.5
    env.reset()
    assert env.step(np.zeros(2))[4] == {"k": 1}
    assert env.step(np.zeros(2))[4] == {"k": 2, "absorbing_reward": -0.5}
    assert AbsorbingTermination(Fixed()).absorbing_reward == 0.0
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="absorbing reward must be finite"):
            AbsorbingTermination(Fixed(), reward=bad)


def test_action_noise_is_reproducible_per_seed_scaled_by_the_clipped_action_and_clipped():
    def received(seed, action, low=-1.0, high=1.0):
        env = ActionNoise(Fixed(low=low, high=high))
        env.reset(seed=seed)
        for _ in range(3):
            env.step(action)
        return np.array(env.unwrapped.received)

    a = np.array([0.6, -0.3])
    first, again, other = received(4, a), received(4, a), received(5, a)
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)
    eps = np.random.default_rng([4, 1]).standard_normal((3, 2))
    assert first == pytest.approx(np.clip(a + np.abs(a) ** 3 * eps, -1, 1), abs=1e-6)
    # an action beyond the bounds is noised as the bound (scale 1), then clipped
    big = received(4, np.array([3.0, -3.0]), low=-1.0, high=1.0)
    assert big == pytest.approx(np.clip(np.array([1.0, -1.0]) + eps, -1, 1), abs=1e-6)
    assert np.abs(big).max() <= 1.0
    env = ActionNoise(Fixed())
    env.reset()  # no seed: the wrapper's own stream
    env.step(a)
    eps0 = np.random.default_rng([1]).standard_normal(2)
    assert env.unwrapped.received[0] == pytest.approx(np.clip(a + np.abs(a) ** 3 * eps0, -1, 1), abs=1e-6)


def test_reward_noise_signs_from_its_stream_and_size_from_the_clipped_action():
    env = RewardNoise(Fixed(rewards=(2.0,), low=-2.0, high=2.0), cap=0.5)
    env.reset(seed=3)
    rng = np.random.default_rng([3, 2])
    a = np.array([0.8, -0.9])
    x = 0.5 * np.mean(a**6)
    for _ in range(6):
        sign = 1.0 if rng.random() < 0.5 else -1.0
        assert env.step(a)[1] == pytest.approx(2.0 + sign * x, rel=1e-12)
    capped = RewardNoise(Fixed(rewards=(0.0,), low=-2.0, high=2.0), cap=0.5)
    capped.reset(seed=3)
    assert abs(capped.step(np.array([1.5, 1.5]))[1]) == 0.5  # 0.5 mean(a^6) > 0.5: capped
    clipped = RewardNoise(Fixed(rewards=(0.0,), low=-1.0, high=1.0), cap=0.2)
    clipped.reset(seed=3)
    assert abs(clipped.step(np.array([5.0, 0.0]))[1]) == pytest.approx(0.1)  # the agent's a clipped to 1
    assert clipped.unwrapped.received[0].tolist() == [5.0, 0.0]  # the env gets the action as sent


class Components(Fixed):
    """Reports MuJoCo Hopper's reward components in `info`, and PyBullet's in `rewards`."""

    def __init__(self, survive, forward, ctrl):
        super().__init__()
        self.parts = {"reward_survive": survive, "reward_forward": forward, "reward_ctrl": ctrl}
        self.rewards = [survive, forward, ctrl, 0.0, 0.0]

    def step(self, action):
        obs, reward, term, trunc, info = super().step(action)
        return obs, reward, term, trunc, {**info, **self.parts}


@pytest.mark.parametrize(
    "survive, forward, ctrl, expected",
    [(0.5, 2.0, -0.4, 0.5 * 2 + 2.0 * 1.5 - 0.4 * 0.5), (1.0, -1.0, -0.1, 2.0 - 1.5 - 0.05), (0.25, 0.1, 0.0, 0.65)],
)
def test_mujoco_hopper_reward_weighs_its_components_and_floors_at_one_half(survive, forward, ctrl, expected):
    from rewardrisk.envs.wrappers import MujocoHopperReward

    env = MujocoHopperReward(Components(survive, forward, ctrl))
    assert env.floor == 0.5
    env.reset()
    assert env.step(np.zeros(2))[1] == pytest.approx(max(0.5, expected), rel=1e-12)
    assert MujocoHopperReward(Components(survive, forward, ctrl), floor=-10.0).step(np.zeros(2))[1] == pytest.approx(
        expected, rel=1e-12
    )


def test_the_noise_wrappers_default_cap_and_streams():
    assert RewardNoise(Fixed()).cap == 0.5
    assert [w(Fixed())._stream for w in (ActionNoise, RewardNoise)] == [1, 2]


def test_the_seeded_wrappers_pass_the_seed_and_options_on_and_send_float32_actions():
    for wrapper in (ActionNoise, RewardNoise):
        env = wrapper(Fixed())
        env.reset(seed=7, options={"level": 2})
        assert env.unwrapped.reset_with == (7, {"level": 2})
    noisy = ActionNoise(Fixed())
    noisy.reset(seed=0)
    noisy.step(np.array([0.1, 0.2], np.float64))
    assert noisy.unwrapped.dtypes == [np.float32]


def test_reward_noise_sizes_from_the_action_in_float64_and_takes_discrete_actions():
    env = RewardNoise(Fixed(rewards=(0.0,), low=-2.0, high=2.0), cap=0.5)
    env.reset(seed=1)
    a = np.array([0.7, -1.1], np.float32)
    x = 0.5 * np.mean(a.astype(np.float64) ** 6)
    assert abs(env.step(a)[1]) == pytest.approx(x, rel=1e-15)

    class Choice(Fixed):
        def __init__(self):
            super().__init__(rewards=(1.0,))
            self.action_space = spaces.Discrete(3)

    discrete = RewardNoise(Choice(), cap=0.5)
    discrete.reset(seed=1)
    assert abs(discrete.step(1)[1] - 1.0) == pytest.approx(0.5)  # mean(1^6) = 1: the cap
    assert discrete.step(0)[1] == 1.0  # no action, no noise


def test_pybullet_hopper_reward_from_its_components_by_hand():
    from rewardrisk.envs.wrappers import HopperReward

    class Walker(Fixed):
        def __init__(self, components):
            super().__init__()
            self.rewards = components  # PyBullet's walker keeps the step's components here

    action = np.array([0.3, -0.7], np.float32)
    stall = float(np.mean(action.astype(np.float64) ** 2))
    work = -(-0.3 + 0.1 * stall) / 2.0
    expected = 2.0 * 0.5 + 1.5 * 2.0 - 1.5 * work - 0.05 * stall - 0.1 - 0.2
    env = HopperReward(Walker([0.5, 2.0, -0.3, -0.1, -0.2]))  # alive, progress, electricity, joints, feet
    env.reset()
    assert env.floor == 0.5 and env.step(action)[1] == pytest.approx(expected, rel=1e-15)
    assert HopperReward(Walker([0.0, -1.0, 0.0, 0.0, 0.0])).step(action)[1] == 0.5  # floored


class Drawn(Counter):
    """Starts at a random point of its own seeded stream: the first observation shows the seed."""

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return np.array([self.np_random.uniform(), 0.0], np.float32), info


def test_open_seeds_the_envs_and_asynchronous_rollouts_step_in_subprocesses():
    env = HostEnv(Drawn, name="user:drawn", gamma=GAMMA, horizon=3)
    policy = policy_for(env)

    def first_obs(seed):
        rollout = HostRollout(env, policy, 2, GAMMA)
        rollout.open(seed)
        obs = rollout.observation()
        rollout.close()
        return obs

    np.testing.assert_array_equal(first_obs(3), first_obs(3))
    assert not np.allclose(first_obs(3)[:, 0], first_obs(4)[:, 0]) and first_obs(3)[0, 0] != first_obs(3)[1, 0]
    rollout = HostRollout(env, policy, 2, GAMMA, asynchronous=True)
    rollout.open(3)
    try:
        assert isinstance(rollout.vec.unwrapped, gymnasium.vector.AsyncVectorEnv)
        np.testing.assert_array_equal(rollout.observation(), first_obs(3))  # the same seeds in subprocesses
    finally:
        rollout.close()


def test_a_cut_in_one_env_bootstraps_it_alone_from_its_normalised_final_observation():
    class EvenSeedCuts(Counter):  # seeded 0 (env 0) it cuts itself after 2 steps; seeded 1 (env 1) it runs on
        def reset(self, *, seed=None, options=None):
            if seed is not None:
                self.cut_at = 2 if seed % 2 == 0 else None
            return super().reset(seed=seed, options=options)

    env = HostEnv(EvenSeedCuts, name="user:one-cut", gamma=GAMMA, horizon=4)
    seg, norm, _, (_, _, critic_params, _) = segment(env, n_envs=2, n_steps=3, normalize_obs=True)
    assert np.asarray(seg.cut).tolist() == [[False, False], [True, False], [False, False]]
    final = np.array([[2.0, 20.0, 2 / 4]])
    raw = [np.array([[k, 10.0 * k, (4 - k) / 4]] * 2) for k in range(3)]
    stats = init_obs_norm(3)
    for batch in raw[:2]:  # the reset's and the first step's observations, then the second step's:
        stats = update_obs_norm(stats, batch)
    expected = np.asarray(critic(critic_params, normalise_obs(stats, final)))[0]
    cut_value = np.asarray(seg.cut_value)
    assert cut_value[1, 0] == pytest.approx(expected, abs=1e-6)  # statistics before the cut's observation
    assert cut_value[1, 1].tolist() == [0.0] and not cut_value[[0, 2]].any()


def test_a_host_trainer_takes_its_rollout_settings_and_one_env_for_one_instance():
    from rewardrisk.training import TrainConfig
    from rewardrisk.training.trainer import Trainer, default_n_envs

    config = TrainConfig(env="user:counter", algo="ppo", batch_size=8, total_steps=8)
    plain = Trainer(config, env=host_env())
    assert (plain.rollout.asynchronous, plain.rollout.normalize_obs) == (False, False)
    assert plain.n_envs == default_n_envs(8, 5) == 8
    told = Trainer(config.replace(vectorization="async", normalize_obs=True), env=host_env())
    assert (told.rollout.asynchronous, told.rollout.normalize_obs) == (True, True)
    one = Trainer(config, env=HostEnv.from_instance(Counter(), gamma=GAMMA, horizon=5))
    assert one.env.single_instance and (one.n_envs, one.n_steps) == (1, 8)


def test_a_trainer_refuses_another_gamma_for_an_env_without_a_time_limit():
    from rewardrisk.envs.host import InfiniteHorizonWarning
    from rewardrisk.training import TrainConfig
    from rewardrisk.training.trainer import Trainer

    with pytest.warns(InfiniteHorizonWarning):
        endless = HostEnv(Counter, name="user:counter", gamma=GAMMA)
    config = TrainConfig(env="user:counter", algo="ppo", batch_size=8, total_steps=8)
    assert Trainer(config.replace(gamma=GAMMA), env=endless).gamma == GAMMA
    message = (
        "gamma: user:counter has no time limit and was built for gamma=0.9; build it with gamma=0.5 "
        "(Agent(..., gamma=) does), or give it a horizon"
    )
    with pytest.raises(RewardRiskError, match=f"^{re.escape(message)}$"):
        Trainer(config.replace(gamma=0.5), env=endless)
