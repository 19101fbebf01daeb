"""Occupancy weights and the absorbing tail (docs/math.md §1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewardrisk.errors import RewardRiskError
from rewardrisk.risk import measures as m
from rewardrisk.risk.occupancy import (
    discount_sum,
    episode_sample,
    long_format_sample,
    occupancy_weights,
    pad_episodes,
    resample,
)

pytestmark = pytest.mark.usefixtures("x64")


def test_weights_normalised_not_paper_style():
    w = occupancy_weights(jnp.array([0, 1, 2]), 0.5)
    np.testing.assert_allclose(w, np.array([4.0, 2.0, 1.0]) / 7.0, rtol=1e-14)
    # gamma = 0.999, T = 500: the paper's (1-gamma) gamma^k weights would sum to 0.39
    w = occupancy_weights(jnp.arange(500), 0.999)
    np.testing.assert_allclose(w.sum(), 1.0, rtol=1e-14)
    paper = (1 - 0.999) * 0.999 ** np.arange(500)
    assert abs(paper.sum() - 0.394) < 1e-3


def test_absorbing_tail_weight():
    # step 1 terminates; the tail pays from step 2 up to horizon 5: gamma^2 + gamma^3 + gamma^4
    w = occupancy_weights(jnp.array([0, 1]), 0.5, absorbing_tail=jnp.array([0, 3]))
    raw = np.array([1.0, 0.5, 0.0, 0.25 + 0.125 + 0.0625])
    np.testing.assert_allclose(w, raw / raw.sum(), rtol=1e-14)
    np.testing.assert_allclose(discount_sum(0.5, 2, 5), 0.4375, rtol=1e-14)
    np.testing.assert_allclose(discount_sum(0.5, 5, 2), 0.0)


def test_valid_mask_and_batched_gamma():
    w = occupancy_weights(
        jnp.array([[0, 1, 2], [0, 1, 2]]), jnp.array([0.5, 0.9]), valid=jnp.array([True, True, False])
    )
    np.testing.assert_allclose(w[0], [2 / 3, 1 / 3, 0.0], rtol=1e-14)
    np.testing.assert_allclose(w[1], [1 / 1.9, 0.9 / 1.9, 0.0], rtol=1e-14)


def test_tail_pseudo_sample_equals_simulated_absorbing_steps():
    """One pseudo-sample per terminated episode is the same distribution as the
    absorbing steps simulated until the horizon."""
    rng = np.random.default_rng(0)
    horizon, gamma, r_abs = 6, 0.8, -0.5
    lengths = np.array([6, 2, 4, 1])
    rewards = rng.normal(size=(4, horizon))
    simulated = rewards.copy()
    for n, length in enumerate(lengths):
        simulated[n, length:] = r_abs
    r_tail, w_tail = episode_sample(rewards, gamma, lengths=lengths, horizon=horizon, absorbing_reward=r_abs)
    r_full, w_full = episode_sample(simulated, gamma)
    assert r_tail.shape == (4 * horizon + 4,)
    for fn in (m.expected_reward, m.rmad, m.volatility, m.semi_volatility):
        np.testing.assert_allclose(fn(r_tail, w_tail), fn(r_full, w_full), rtol=1e-12)
    for alpha in (0.05, 0.3, 0.7, 1.0):
        np.testing.assert_allclose(m.rcvar(r_tail, w_tail, alpha), m.rcvar(r_full, w_full, alpha), rtol=1e-12)


def test_episode_sample_jits_and_vmaps():
    rewards = jnp.arange(12.0).reshape(2, 2, 3)
    r, w = jax.jit(lambda x: episode_sample(x, 0.5))(rewards)
    assert r.shape == w.shape == (2, 6)
    np.testing.assert_allclose(w.sum(-1), 1.0)
    gammas = jnp.array([0.5, 0.9])
    _, wv = jax.vmap(lambda g: episode_sample(rewards[0], g))(gammas)
    np.testing.assert_allclose(wv[1, :3], np.array([1, 0.9, 0.81]) / 2 / 2.71, rtol=1e-12)


def test_pad_episodes_any_row_order():
    rewards, lengths, ids = pad_episodes(["b", "a", "a", "b", "a"], [1, 1, 0, 0, 2], [4.0, 2.0, 1.0, 3.0, 5.0])
    assert list(ids) == ["a", "b"]
    np.testing.assert_array_equal(lengths, [3, 2])
    np.testing.assert_array_equal(rewards, [[1.0, 2.0, 5.0], [3.0, 4.0, 0.0]])


def test_bad_gamma():
    with pytest.raises(RewardRiskError, match=r"gamma must lie in \(0, 1\)"):
        occupancy_weights(jnp.arange(3), 1.0)


def test_long_format_sample_equals_matrix_sample():
    episode, step = [1, 0, 0, 1, 0], [1, 1, 0, 0, 2]
    reward = [4.0, 2.0, 1.0, 3.0, 5.0]
    r, w = long_format_sample(episode, step, reward, 0.5, horizon=3, absorbing_reward=-1.0)
    r2, w2 = episode_sample(
        np.array([[1.0, 2.0, 5.0], [3.0, 4.0, 0.0]]), 0.5, lengths=np.array([3, 2]), horizon=3, absorbing_reward=-1.0
    )
    np.testing.assert_allclose(r, r2)
    np.testing.assert_allclose(w, w2, rtol=1e-14)
    # episode 1 pays -1 at step 2 with weight 0.25: J = (1 + 1 + 1.25 + 3 + 2 - 0.25) / 3.5
    np.testing.assert_allclose(m.expected_reward(r, w), (1 + 1 + 1.25 + 3 + 2 - 0.25) / 3.5, rtol=1e-12)
    # horizon 4: episode 0 terminated too (after 3 steps, tail weight 0.125) and episode 1's tail is
    # two steps (0.25 + 0.125): J = (1 + 1 + 1.25 - 0.125 + 3 + 2 - 0.375) / (1.75 + 0.125 + 1.5 + 0.375)
    r, w = long_format_sample(episode, step, reward, 0.5, horizon=4, absorbing_reward=-1.0)
    np.testing.assert_allclose(m.expected_reward(r, w), 7.75 / 3.75, rtol=1e-12)


def _episode_sample_by_hand(rewards, lengths, gamma, horizon, absorbing_reward):
    """One batch element [N, T]: step k < L of each episode weighs gamma^k, a terminated episode's
    tail sum_{j=L}^{H-1} gamma^j at the absorbing reward, padding 0; normalised."""
    n, t = rewards.shape
    mass = np.array([[gamma**k if k < lengths[e] else 0.0 for k in range(t)] for e in range(n)]).reshape(-1)
    r = rewards.reshape(-1)
    if absorbing_reward is not None:
        tail = np.array([sum(gamma**j for j in range(lengths[e], horizon)) for e in range(n)])
        mass, r = np.concatenate([mass, tail]), np.concatenate([r, np.full(n, absorbing_reward)])
    return r, mass / mass.sum()


@pytest.mark.parametrize("absorbing_reward", [None, 0.5])
def test_episode_sample_of_a_batch_of_padded_episodes_by_hand(absorbing_reward):
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(2, 3, 4))  # 2 independent batches of 3 episodes, up to 4 steps
    lengths = np.array([[4, 2, 3], [1, 4, 4]])
    for horizon in (None, 6):
        r, w = episode_sample(
            jnp.asarray(rewards), 0.9, lengths=jnp.asarray(lengths), horizon=horizon, absorbing_reward=absorbing_reward
        )
        for b in range(2):
            r_b, w_b = _episode_sample_by_hand(rewards[b], lengths[b], 0.9, horizon or 4, absorbing_reward)
            kept = w_b > 0
            np.testing.assert_allclose(np.asarray(w[b]), w_b, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(np.asarray(r[b])[kept], r_b[kept], rtol=1e-12)
    full_r, full_w = episode_sample(jnp.asarray(rewards), 0.9, absorbing_reward=absorbing_reward)
    for b in range(2):  # no lengths: every episode runs T_max = 4 steps, the horizon, and none has a tail
        r_b, w_b = _episode_sample_by_hand(rewards[b], [4, 4, 4], 0.9, 4, absorbing_reward)
        np.testing.assert_allclose(np.asarray(full_w[b]), w_b, rtol=1e-12, atol=1e-15)


def test_episode_sample_keeps_the_rewards_float_type():
    r, w = episode_sample(jnp.ones((2, 3), jnp.float32), 0.9, lengths=jnp.array([3, 1]), absorbing_reward=0.5)
    assert r.dtype == jnp.float32


def test_occupancy_weights_are_in_the_default_float_type_whatever_gammas_type():
    """Under x64 a float32 gamma (an array built in float32, say) still gives float64 weights, g^k
    computed in float64 from that gamma's value."""
    gamma = jnp.float32(0.9)
    w = occupancy_weights(jnp.arange(3), gamma)
    assert w.dtype == jnp.float64
    g = float(gamma)
    np.testing.assert_allclose(np.asarray(w), np.array([1.0, g, g * g]) / (1 + g + g * g), rtol=1e-15)


def test_resample_draws_each_value_with_its_weight_and_never_a_zero_weight():
    """Weights (0, 1, 0, 3, 0) over values (9, 1, 9, 2, 9): 1 with probability 1/4, 2 with 3/4, never 9
    (the zero weights sit first, between and last). 4 sd of a share of 200,000 draws: 0.004."""
    r, w = np.array([9.0, 1.0, 9.0, 2.0, 9.0]), np.array([0.0, 1.0, 0.0, 3.0, 0.0], np.float32)
    draws = resample(r, w, 200_000, seed=3)
    assert draws.dtype == np.float64 and draws.shape == (200_000,)
    assert set(np.unique(draws)) == {1.0, 2.0}
    assert np.mean(draws == 1.0) == pytest.approx(0.25, abs=0.004)
    np.testing.assert_array_equal(draws, resample(r, w, 200_000, seed=3))  # seeded
    assert not np.array_equal(draws, resample(r, w, 200_000, seed=4))
    # unnormalised weights as given; a lone value is always drawn; the last entry too; float32 values
    assert resample(np.array([5.0]), np.array([2.0]), 3, seed=0).tolist() == [5.0, 5.0, 5.0]
    last = resample(np.array([1.0, 2.0], np.float32), np.array([1.0, 1.0]), 1000, seed=0)
    assert set(np.unique(last)) == {1.0, 2.0} and last.dtype == np.float64
    # the draw's inverse cumulative sum by hand at the generator's own uniforms
    u = np.random.default_rng(3).random(5) * 4.0
    np.testing.assert_array_equal(resample(r, w, 5, seed=3), np.where(u < 1.0, 1.0, 2.0))
