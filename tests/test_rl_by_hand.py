"""The RL layer pinned by value: PPO's loss and first update, TRPO's line search
and critic fit, minibatches, the discounted episode return and the absorbing
tail in training. Every expectation is computed here by hand (or by a few lines
of numpy), never by the code under test.

The policies below are one-parameter (or one-table) doubles whose log-probabilities,
entropies and KLs have closed forms, so each number can be checked on paper; the
policy updates under test are the library's own.
"""

import dataclasses
import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewardrisk import envs
from rewardrisk.envs.base import Box, FunctionalEnv
from rewardrisk.errors import RewardRiskError
from rewardrisk.risk.occupancy import occupancy_weights
from rewardrisk.rl.minibatches import minibatch_epochs
from rewardrisk.rl.ppo import Batch, PPOConfig, make_optimizer, ppo_loss, ppo_update
from rewardrisk.rl.rollout import reset_envs, rollout
from rewardrisk.rl.trpo import TRPOConfig, fisher_indices, fit_critic, make_critic_optimizer, trpo_policy_step
from rewardrisk.training import Trainer, paper_config
from rewardrisk.training.engines import program_key

pytestmark = pytest.mark.usefixtures("x64")

LOG_2PI = math.log(2 * math.pi)


@dataclasses.dataclass(frozen=True)
class TablePolicy:
    """Sample i (its observation is the index i) has log-probability params["log_prob"][i];
    its entropy is exp(log_prob), so the entropy bonus has a hand-computable value too."""

    def distribution(self, params, obs):
        return params["log_prob"][obs[:, 0].astype(jnp.int32)]

    def log_prob(self, dist, action):
        return dist

    def entropy(self, dist):
        return jnp.exp(dist)


def constant_critic(value, obs_size=1, n_channels=1):
    """Critic MLP with zero weights: it outputs `value` for every observation."""
    sizes = (obs_size, 64, 64, n_channels)
    layers = [{"w": jnp.zeros((a, b)), "b": jnp.zeros(b)} for a, b in zip(sizes[:-1], sizes[1:])]
    layers[-1]["b"] = jnp.full(n_channels, float(value))
    return layers


# Four samples, old log-probabilities 0, new ratios 1.5, 1.5, 0.5, 0.9, advantages 1, -1, 2, -2.
RATIOS = np.array([1.5, 1.5, 0.5, 0.9])
ADVANTAGES = np.array([1.0, -1.0, 2.0, -2.0])
TARGETS = np.array([1.0, 0.0, 0.5, 2.0])


def hand_batch():
    n = len(RATIOS)
    adv = jnp.asarray(ADVANTAGES)
    return Batch(
        obs=jnp.arange(n, dtype=jnp.float64)[:, None],
        action=jnp.zeros(n),
        log_prob=jnp.zeros(n),
        advantage=adv,
        advantages=adv[:, None],
        targets=jnp.asarray(TARGETS)[:, None],
    )


def hand_params(ratios=RATIOS, value=0.5):
    return {"policy": {"log_prob": jnp.log(jnp.asarray(ratios))}, "critic": constant_critic(value)}


def test_ppo_loss_by_hand_clipped_and_unclipped():
    """Normalised advantages are A / sqrt(2.5) (mean 0, population std sqrt(2.5)). With clip 0.2:
    sample 0 (A > 0, ratio 1.5) takes the clipped 1.2 A; sample 1 (A < 0, ratio 1.5) the unclipped
    1.5 A; sample 2 (A > 0, ratio 0.5) the unclipped 0.5 A; sample 3 is inside the clip range."""
    cfg = PPOConfig(clip=0.2, vf_coef=0.5, ent_coef=0.1)
    loss, info = ppo_loss(hand_params(), TablePolicy(), hand_batch(), cfg)
    a = 1.0 / math.sqrt(2.5)
    policy_loss = -(1.2 * 1 * a + 1.5 * -1 * a + 0.5 * 2 * a + 0.9 * -2 * a) / 4  # = 0.275 a
    value_loss = ((0.5 - 1.0) ** 2 + (0.5 - 0.0) ** 2 + 0.0**2 + (0.5 - 2.0) ** 2) / 4  # = 0.6875
    entropy = (1.5 + 1.5 + 0.5 + 0.9) / 4
    approx_kl = sum((r - 1) - math.log(r) for r in RATIOS) / 4
    np.testing.assert_allclose(float(info["policy_loss"]), policy_loss, rtol=1e-7)
    np.testing.assert_allclose(float(info["value_loss"]), value_loss, rtol=1e-12)
    np.testing.assert_allclose(float(info["entropy"]), entropy, rtol=1e-12)
    np.testing.assert_allclose(float(info["kl"]), approx_kl, rtol=1e-12)
    np.testing.assert_allclose(float(loss), policy_loss + 0.5 * value_loss - 0.1 * entropy, rtol=1e-7)


def test_occupancy_weighted_surrogates_by_hand():
    """surrogate_weights="occupancy" (docs/math.md §4.0): PPO's clipped terms of the test above are
    weighted per step, after the minibatch's normalisation; the trainer's weights are gamma^k scaled
    to mean 1 over the batch's steps."""
    weight = np.array([2.0, 1.0, 0.5, 0.5])
    batch = hand_batch()._replace(weight=jnp.asarray(weight))
    _, info = ppo_loss(hand_params(), TablePolicy(), batch, PPOConfig(clip=0.2))
    a = 1.0 / math.sqrt(2.5)
    terms = np.array([1.2 * 1 * a, 1.5 * -1 * a, 0.5 * 2 * a, 0.9 * -2 * a])
    np.testing.assert_allclose(float(info["policy_loss"]), -np.mean(weight * terms), rtol=1e-7)
    trainer = Trainer(
        paper_config("noisy-point-reacher", "ppo", batch_size=20, n_envs=2, surrogate_weights="occupancy")
    )
    k = np.tile(np.arange(10), 2)
    w = occupancy_weights(jnp.asarray(k), 0.9)
    np.testing.assert_allclose(np.asarray(trainer.surrogate_weights(w)), 0.9**k / np.mean(0.9**k), rtol=1e-6)
    assert Trainer(paper_config("noisy-point-reacher", "ppo")).surrogate_weights(w) is None
    with pytest.raises(RewardRiskError, match="surrogate_weights must be one of uniform, occupancy"):
        Trainer(paper_config("bandit", "ppo", surrogate_weights="gamma"))


def test_ppo_loss_clip_range_and_no_clip_when_ratios_are_one():
    """At ratio 1 every branch agrees and the loss is -mean(normalised A) = 0; a wider
    clip (0.6) leaves sample 0 unclipped, so its full ratio 1.5 counts."""
    _, info = ppo_loss(hand_params(ratios=np.ones(4)), TablePolicy(), hand_batch(), PPOConfig())
    np.testing.assert_allclose(float(info["policy_loss"]), 0.0, atol=1e-12)
    _, info = ppo_loss(hand_params(), TablePolicy(), hand_batch(), PPOConfig(clip=0.6))
    a = 1.0 / math.sqrt(2.5)
    np.testing.assert_allclose(float(info["policy_loss"]), -(1.5 - 1.5 + 1.0 - 1.8) * a / 4, rtol=1e-7)


def test_ppo_loss_clips_below_and_uses_the_old_log_probabilities():
    """Old log-probabilities -1 (the ratio is exp(new - old)); one sample with A < 0 and ratio 0.5
    takes the lower clip 0.8: min(0.5 A, 0.8 A) = 0.8 A for A < 0."""
    old = -1.0
    batch = hand_batch()._replace(log_prob=jnp.full(4, old))
    ratios = np.array([1.5, 0.5, 0.5, 0.9])
    params = {"policy": {"log_prob": jnp.log(jnp.asarray(ratios)) + old}, "critic": constant_critic(0.5)}
    _, info = ppo_loss(params, TablePolicy(), batch, PPOConfig(clip=0.2))
    a = 1.0 / math.sqrt(2.5)
    # A = 1, -1, 2, -2: clipped 1.2, lower-clipped 0.8 * -1, unclipped 0.5 * 2, inside 0.9 * -2
    np.testing.assert_allclose(float(info["policy_loss"]), -(1.2 - 0.8 + 1.0 - 1.8) * a / 4, rtol=1e-7)
    np.testing.assert_allclose(float(info["kl"]), sum((r - 1) - math.log(r) for r in ratios) / 4, rtol=1e-7)


def test_ppo_update_first_adam_step_follows_the_clipped_gradient():
    """One epoch, one minibatch of all four samples. Adam's first step moves every parameter
    by -lr * sign(gradient) (up to eps); the clipped sample 0 has zero gradient and stays.
    The critic's output bias has gradient 0.5 * 2 * mean(0.5 - targets) = -0.375 < 0, so it rises."""
    lr = 0.01
    cfg = PPOConfig(learning_rate=lr, n_epochs=1, minibatch_size=4, ent_coef=0.0)
    optimizer = make_optimizer(cfg, n_updates=1, batch_size=4)
    params = hand_params()
    new, _, info = ppo_update(
        params, optimizer.init(params), optimizer, TablePolicy(), hand_batch(), jax.random.PRNGKey(0), cfg
    )
    step = np.asarray(new["policy"]["log_prob"] - params["policy"]["log_prob"])
    # d loss / d log_prob_i = -ratio_i a_i / 4 on the unclipped samples 1, 2, 3
    np.testing.assert_allclose(step, [0.0, -lr, lr, -lr], rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(float(new["critic"][-1]["b"][0] - 0.5), lr, rtol=1e-3)
    np.testing.assert_array_equal(np.asarray(new["critic"][0]["w"]), 0.0)  # zero hidden units: no gradient
    assert set(info) == {"policy_loss", "value_loss", "entropy", "kl"}


def test_ppo_update_learning_rate_decays_linearly_to_zero():
    """Two updates of one minibatch: the first step is taken at lr, the second at lr / 2."""
    lr = 0.01
    cfg = PPOConfig(learning_rate=lr, n_epochs=1, minibatch_size=4)
    optimizer = make_optimizer(cfg, n_updates=2, batch_size=4)
    params = hand_params()
    state = optimizer.init(params)
    first, state, _ = ppo_update(params, state, optimizer, TablePolicy(), hand_batch(), jax.random.PRNGKey(0), cfg)
    second, _, _ = ppo_update(first, state, optimizer, TablePolicy(), hand_batch(), jax.random.PRNGKey(1), cfg)
    # sample 2's gradient keeps its sign (A > 0, ratio 0.5 e^lr stays below 0.8): Adam's second
    # step with a steady sign is again -lr_t * sign(g), now with lr_t = lr / 2
    step1 = float(first["policy"]["log_prob"][2] - params["policy"]["log_prob"][2])
    step2 = float(second["policy"]["log_prob"][2] - first["policy"]["log_prob"][2])
    np.testing.assert_allclose([step1, step2], [lr, lr / 2], rtol=2e-2)


def test_ppo_advantage_normalisation_makes_the_update_invariant_to_scale_and_shift():
    cfg = PPOConfig(learning_rate=0.01, n_epochs=2, minibatch_size=2)
    optimizer = make_optimizer(cfg, n_updates=1, batch_size=4)
    params = hand_params()
    batch = hand_batch()
    moved = batch._replace(advantage=10.0 * batch.advantage + 3.0)

    def policy_after(b):
        new, _, _ = ppo_update(params, optimizer.init(params), optimizer, TablePolicy(), b, jax.random.PRNGKey(3), cfg)
        return np.asarray(new["policy"]["log_prob"])

    np.testing.assert_allclose(policy_after(moved), policy_after(batch), rtol=1e-6, atol=1e-9)


# --- TRPO ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LogStdPolicy:
    """pi(a) = Normal(0, exp(s)^2) with one parameter s. KL(s0 || s1) = s1 - s0 + e^{2(s0-s1)}/2 - 1/2,
    whose second derivative at s1 = s0 is 2: the Fisher matrix is [[2]]."""

    def distribution(self, params, obs):
        return jnp.broadcast_to(params["s"], obs.shape[:1])

    def log_prob(self, s, a):
        return -0.5 * (a * jnp.exp(-s)) ** 2 - s - 0.5 * LOG_2PI

    def entropy(self, s):
        return s + 0.5 * (LOG_2PI + 1.0)

    def kl(self, s0, s1):
        return s1 - s0 + jnp.exp(2 * (s0 - s1)) / 2 - 0.5


def log_std_case():
    """Actions near the mean are good (+1), far ones bad (-1): a narrower policy improves."""
    actions = np.array([-2.0, -0.3, 0.1, 0.5, 1.7, -0.8, 2.5, 0.05])
    adv = np.where(np.abs(actions) < 1.0, 1.0, -1.0)
    n = len(actions)
    batch = Batch(
        obs=jnp.zeros((n, 1)),
        action=jnp.asarray(actions),
        log_prob=jnp.asarray(-0.5 * actions**2 - 0.5 * LOG_2PI),
        advantage=jnp.asarray(adv),
        advantages=jnp.asarray(adv)[:, None],
        targets=jnp.zeros((n, 1)),
    )
    return actions, adv, batch


def numpy_surrogate(s, actions, adv):
    ratio = np.exp(-0.5 * actions**2 * (np.exp(-2 * s) - 1) - s)
    return np.mean(ratio * adv)


def test_line_search_backtracks_when_the_full_step_exceeds_max_kl():
    """In one dimension conjugate gradient solves (F + damping) x = g exactly, so the full
    step is -sqrt(2 max_kl / 2.1) (s must shrink). KL grows faster than quadratically as s
    falls, so with max_kl 0.5 the full step's KL is 0.80 and the line search must back off."""
    actions, adv, batch = log_std_case()
    cfg = TRPOConfig(max_kl=0.5, cg_iters=3, cg_damping=0.1, line_search_steps=10, line_search_shrink=0.8)
    a = (adv - adv.mean()) / adv.std()
    g = np.mean(a * (actions**2 - 1))  # d/ds mean(ratio a) at s = 0
    assert g < 0
    full = np.sign(g) * math.sqrt(2 * cfg.max_kl / 2.1)
    kl = lambda d: d + math.exp(-2 * d) / 2 - 0.5  # noqa: E731
    fractions = 0.8 ** np.arange(10)
    old = numpy_surrogate(0.0, actions, adv)
    ok = [kl(f * full) <= cfg.max_kl and numpy_surrogate(f * full, actions, adv) > old for f in fractions]
    assert kl(full) > cfg.max_kl and numpy_surrogate(full, actions, adv) > old  # the KL test alone rejects it
    first = ok.index(True)
    assert first == 1
    surrogate = lambda ratio, advs: jnp.mean(ratio * advs[..., 0])  # noqa: E731
    new, info = trpo_policy_step(LogStdPolicy(), {"s": jnp.zeros(())}, batch, cfg, surrogate)
    np.testing.assert_allclose(float(new["s"]), fractions[first] * full, rtol=1e-6)
    np.testing.assert_allclose(float(info["step_fraction"]), 0.8, rtol=1e-12)
    assert float(info["step_accepted"]) == 1.0
    np.testing.assert_allclose(float(info["kl"]), kl(fractions[first] * full), rtol=1e-6)
    np.testing.assert_allclose(
        float(info["policy_loss"]), -numpy_surrogate(fractions[first] * full, actions, adv), rtol=1e-6
    )
    np.testing.assert_allclose(float(info["entropy"]), 0.5 * (LOG_2PI + 1.0), rtol=1e-12)  # of the old policy


def test_the_line_search_keeps_float32_parameters_under_x64_with_a_float64_objective():
    """Under x64 the line-search objective is float64 (the batch statistics are) and the policy
    float32: the step is the backtracking one above, in float32. A Python shrink factor and a KL
    started in the objective's type once made the candidates float64 there, which the loop refused."""
    _, _, batch = log_std_case()  # float32: built outside x64
    cfg = TRPOConfig(max_kl=0.5, cg_iters=3, cg_damping=0.1, line_search_steps=10, line_search_shrink=0.8)
    with jax.enable_x64(True):
        surrogate = lambda ratio, advs: jnp.mean(ratio.astype(jnp.float64) * advs[..., 0])  # noqa: E731
        new, info = trpo_policy_step(LogStdPolicy(), {"s": jnp.zeros((), jnp.float32)}, batch, cfg, surrogate)
    assert new["s"].dtype == jnp.float32
    np.testing.assert_allclose(float(new["s"]), -0.8 * math.sqrt(2 * 0.5 / 2.1), rtol=1e-6)
    assert float(info["step_fraction"]) == pytest.approx(0.8, rel=1e-6)


def test_line_search_takes_the_full_step_when_it_is_allowed():
    """Damping 0.5 shortens the full step to -sqrt(2 max_kl / 2.5), whose KL (0.0086) is allowed."""
    actions, adv, batch = log_std_case()
    cfg = TRPOConfig(max_kl=0.01, cg_damping=0.5)
    new, info = trpo_policy_step(
        LogStdPolicy(), {"s": jnp.zeros(())}, batch, cfg, lambda ratio, advs: jnp.mean(ratio * advs[..., 0])
    )
    np.testing.assert_allclose(float(new["s"]), -math.sqrt(2 * 0.01 / 2.5), rtol=1e-6)
    assert float(info["step_fraction"]) == 1.0


def test_line_search_rejects_when_every_candidate_is_worse():
    """The direction comes from the advantages, but the line-search objective is their negative
    (as RMAD-TRPO's own L can disagree with its direction): no candidate improves, theta stays."""
    _, _, batch = log_std_case()
    worse = lambda ratio, advs: -jnp.mean(ratio * advs[..., 0])  # noqa: E731
    new, info = trpo_policy_step(LogStdPolicy(), {"s": jnp.zeros(())}, batch, TRPOConfig(max_kl=0.5), worse)
    assert float(new["s"]) == 0.0
    assert float(info["step_accepted"]) == 0.0 and float(info["step_fraction"]) == 0.0 and float(info["kl"]) == 0.0
    np.testing.assert_allclose(float(info["policy_loss"]), -float(worse(jnp.ones(8), batch.advantages)))


def test_fit_critic_first_adam_step_and_loss_by_hand():
    """One epoch of one minibatch: the returned loss is mean((0.5 - targets)^2) = 0.6875 (before
    the step), and the output bias moves up by the learning rate (its gradient is negative)."""
    cfg = TRPOConfig(vf_iters=1, vf_lr=0.02, minibatch_size=4)
    optimizer = make_critic_optimizer(cfg)
    params = constant_critic(0.5)
    obs, targets = jnp.arange(4.0)[:, None], jnp.asarray(TARGETS)[:, None]
    new, _, loss = fit_critic(params, optimizer.init(params), optimizer, obs, targets, jax.random.PRNGKey(0), cfg)
    np.testing.assert_allclose(float(loss), 0.6875, rtol=1e-12)
    np.testing.assert_allclose(float(new[-1]["b"][0]), 0.5 + 0.02, rtol=1e-4)


def test_fit_critic_converges_to_the_targets_mean_on_a_constant_input():
    cfg = TRPOConfig(vf_iters=300, vf_lr=0.05, minibatch_size=4)
    optimizer = make_critic_optimizer(cfg)
    params = constant_critic(0.0)
    obs, targets = jnp.zeros((4, 1)), jnp.asarray(TARGETS)[:, None]
    new, _, _ = fit_critic(params, optimizer.init(params), optimizer, obs, targets, jax.random.PRNGKey(0), cfg)
    np.testing.assert_allclose(float(new[-1]["b"][0]), TARGETS.mean(), atol=1e-3)


def test_minibatch_epochs_visit_each_sample_once_per_epoch():
    def step(carry, idx):
        return carry, idx

    _, order = minibatch_epochs(step, 0, jax.random.PRNGKey(0), n=12, size=4, n_epochs=3)
    order = np.asarray(order)
    assert order.shape == (3, 3, 4)
    for epoch in order:
        assert sorted(epoch.reshape(-1).tolist()) == list(range(12))
    assert not np.array_equal(order[0], order[1])  # reshuffled every epoch
    _, order = minibatch_epochs(step, 0, jax.random.PRNGKey(0), n=10, size=4, n_epochs=2)
    assert np.asarray(order).shape == (2, 2, 4)  # 10 // 4 minibatches, two samples left out per epoch


# --- rollouts: the discounted episode return ------------------------------------------------


class Clock(FunctionalEnv):
    """Reward = the in-episode time index k, horizon 6."""

    name, horizon, gamma = "clock", 6, 0.7
    action_space, observation_size, observation_bounds = Box(-1.0, 1.0, (1,)), 2, ((0, 0), (1, 1))

    def _reset(self, key, params):
        return jnp.zeros(())

    def _step(self, key, inner, action, params):
        return inner + 1.0, inner, jnp.bool_(False)

    def _observe(self, inner, params):
        return inner[None]


class StoppingClock(Clock):
    """Terminates (absorbing, reward 10 a step) after the step at k = 2."""

    absorbing_reward = 10.0

    def _step(self, key, inner, action, params):
        return inner + 1.0, inner, inner >= 2.0


def run_rollout(env, n_steps, gamma):
    trainer = Trainer(paper_config("bandit", "ppo"))
    pi = trainer.policy.init(jax.random.PRNGKey(0), 2)
    vf = constant_critic(0.0, obs_size=2)
    carry = reset_envs(env, jax.random.PRNGKey(1), 2)
    trans, _, _ = rollout(env, trainer.policy, pi, vf, carry, jax.random.PRNGKey(2), n_steps, gamma)
    return trans


def test_episode_return_is_discounted_by_hand():
    trans = run_rollout(Clock(), 12, 0.7)
    by_hand = 0.7 * 1 + 0.49 * 2 + 0.343 * 3 + 0.2401 * 4 + 0.16807 * 5  # sum_k 0.7^k k
    ends = np.asarray(trans.episode_return[:, 0])
    np.testing.assert_allclose(ends[[5, 11]], by_hand, rtol=1e-6)
    assert np.all(ends[[0, 1, 2, 3, 4, 6, 7, 8, 9, 10]] == 0.0)
    np.testing.assert_array_equal(np.asarray(trans.time[:, 0]), [0, 1, 2, 3, 4, 5] * 2)
    np.testing.assert_array_equal(np.asarray(trans.truncated[:, 0]), [False] * 5 + [True] + [False] * 5 + [True])


def test_episode_return_counts_the_absorbing_tail():
    """Rewards 0, 1, 2 then termination at k = 2; the tail pays 10 at k = 3, 4, 5."""
    trans = run_rollout(StoppingClock(), 3, 0.5)
    by_hand = 0.5 * 1 + 0.25 * 2 + 10 * (0.125 + 0.0625 + 0.03125)
    np.testing.assert_allclose(float(trans.episode_return[2, 0]), by_hand, rtol=1e-6)
    assert bool(trans.terminated[2, 0]) and float(trans.tail_reward[2, 0]) == 10.0


class ParamStart(Clock):
    """Starts at k-independent `params`, terminates every step, and its tail pays 10 x params."""

    default_params = 0.0

    def _reset(self, key, params):
        return jnp.asarray(params, jnp.float32)

    def _step(self, key, inner, action, params):
        return inner + 1.0, inner, jnp.bool_(True)

    def tail_reward(self, state, params=None):
        return 10.0 * jnp.asarray(self.default_params if params is None else params, jnp.float32)


def test_the_rollout_passes_env_params_to_the_resets_after_an_end_and_to_the_tail_reward():
    from rewardrisk.rl.networks import GaussianPolicy

    env, policy = ParamStart(), GaussianPolicy(1)
    pi, vf = policy.init(jax.random.PRNGKey(0), 2), constant_critic(0.0, obs_size=2)
    carry = reset_envs(env, jax.random.PRNGKey(1), 2, 3.0)
    trans, *_ = rollout(env, policy, pi, vf, carry, jax.random.PRNGKey(2), 2, 0.5, 3.0)
    np.testing.assert_array_equal(np.asarray(trans.tail_reward), 30.0)  # the given params', not the default's 0
    np.testing.assert_array_equal(np.asarray(trans.obs[1, :, 0]), 3.0)  # reset with them after the first end
    np.testing.assert_array_equal(np.asarray(trans.reward), 3.0)


# --- the absorbing tail in training, on a bundled env ------------------------------------


def bridge_trainer(algo="rmad-ppo"):
    return Trainer(paper_config("bridge", algo, batch_size=14, n_envs=2, env_kwargs={"absorbing_termination": True}))


def bridge_transitions(trainer):
    """Two envs, 7 steps. Env 0 falls into the ravine at k = 0 (reward -1), then walks 6 steps
    of an episode cut by the rollout; env 1 runs one whole episode of 0.7 a step to the horizon."""
    n_steps, n_envs = 7, 2
    reward = np.zeros((n_steps, n_envs))
    reward[:, 0] = [-1.0, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]
    reward[:, 1] = 0.7
    time = np.zeros((n_steps, n_envs), np.int32)
    time[:, 0] = [0, 0, 1, 2, 3, 4, 5]
    time[:, 1] = np.arange(7)
    terminated = np.zeros((n_steps, n_envs), bool)
    terminated[0, 0] = True
    truncated = np.zeros((n_steps, n_envs), bool)
    truncated[6, 1] = True
    tail_reward = np.zeros((n_steps, n_envs))
    tail_reward[0, 0] = -1.0
    obs = jnp.zeros((n_steps, n_envs, trainer.env.observation_size))
    from rewardrisk.rl.rollout import Transition

    return Transition(
        obs=obs,
        action=jnp.zeros((n_steps, n_envs), jnp.int32),
        log_prob=jnp.zeros((n_steps, n_envs)),
        reward=jnp.asarray(reward),
        time=jnp.asarray(time),
        terminated=jnp.asarray(terminated),
        truncated=jnp.asarray(truncated),
        value=jnp.zeros((n_steps, n_envs, 1)),
        episode_return=jnp.zeros((n_steps, n_envs)),
        tail_reward=jnp.asarray(tail_reward),
    )


def test_absorbing_tail_length_and_weights_in_training_by_hand():
    """Bridge with absorbing termination, gamma 0.86, horizon 7: the fall at k = 0 is followed by
    T - k - 1 = 6 tail steps paying -1, one pseudo-sample of weight sum_{j=1}^{6} 0.86^j."""
    trainer = bridge_trainer()
    assert trainer.env.absorbing_termination and trainer.gamma == 0.86
    r, w, tail_length = trainer.weighted_sample(bridge_transitions(trainer))
    np.testing.assert_array_equal(np.asarray(tail_length[:, 0]), [6, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(tail_length[:, 1]), 0)
    g = 0.86
    steps = np.array([[1, 1], [1, g], [g, g**2], [g**2, g**3], [g**3, g**4], [g**4, g**5], [g**5, g**6]])
    tail = sum(g**j for j in range(1, 7))
    total = steps.sum() + tail
    np.testing.assert_allclose(np.asarray(w[:14]), steps.reshape(-1) / total, rtol=1e-6)
    np.testing.assert_allclose(float(w[14]), tail / total, rtol=1e-6)  # env 0's fall at step 0
    np.testing.assert_allclose(np.asarray(w[15:]), 0.0)
    np.testing.assert_allclose(float(r[14]), -1.0)
    expected_j = (np.sum(steps * np.asarray(bridge_transitions(trainer).reward)) - tail) / total
    np.testing.assert_allclose(float(jnp.sum(r * w)), expected_j, rtol=1e-6)


def test_absorbing_tail_value_bootstraps_the_terminating_step():
    """Risk-neutral, zero critic, lambda 1: the falling step's advantage is its reward plus
    gamma times the tail's value -1 (1 - 0.86^6) / (1 - 0.86); the horizon bootstraps nothing."""
    trainer = bridge_trainer("ppo")
    trainer = Trainer(trainer.config.replace(gae_lambda=1.0))
    trans = bridge_transitions(trainer)
    r, w, tail_length = trainer.weighted_sample(trans)
    objective = trainer.objective(0.0, 0)
    adv, targets, _ = trainer.advantages(objective, trans, jnp.zeros((2, 1)), r, w, tail_length)
    g = 0.86
    tail_value = -1.0 * (1 - g**6) / (1 - g)
    np.testing.assert_allclose(float(adv[0, 0, 0]), -1.0 + g * tail_value, rtol=1e-6)
    returns_env1 = [sum(0.7 * g**j for j in range(7 - t)) for t in range(7)]
    np.testing.assert_allclose(np.asarray(adv[:, 1, 0]), returns_env1, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(targets), np.asarray(adv))  # zero critic


def test_training_batches_of_the_terminating_bridge_match_the_exact_occupancy():
    """A training batch's weighted sample (simulated steps plus analytic tails) of the terminating
    Bridge has the J and RMAD that dynamic programming gives the same policy on the ordinary
    Bridge (the one that holds the agent in the ravine). The fourth rollout of long-running envs
    is taken, as in training: the first one, all episodes started together, is not yet stationary."""
    from rewardrisk.evaluation.tabular import occupancy_distribution, policy_table
    from rewardrisk.risk import measures as m

    config = paper_config("bridge", "ppo", batch_size=28_000, env_kwargs={"absorbing_termination": True})
    trainer = Trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    carry = state.env
    for i in range(4):
        trans, carry, _ = rollout(
            trainer.env,
            trainer.policy,
            state.policy_params,
            state.critic_params,
            carry,
            jax.random.PRNGKey(1 + i),
            trainer.n_steps,
            trainer.gamma,
        )
    assert float(trans.terminated.mean()) > 0.02  # the untrained policy falls often
    r, w, _ = trainer.weighted_sample(trans)
    held = envs.make("bridge")
    table = policy_table(held.tabular_model(), trainer.policy, state.policy_params, deterministic=False)
    r_exact, w_exact = occupancy_distribution(held.P, held.R, held.start, table, held.gamma, held.horizon)
    np.testing.assert_allclose(float(m.expected_reward(r, w)), float(m.expected_reward(r_exact, w_exact)), atol=0.015)
    np.testing.assert_allclose(float(m.rmad(r, w)), float(m.rmad(r_exact, w_exact)), atol=0.015)


def test_channel_rewards_use_the_batch_statistics_in_training():
    """rmad-ppo on the same hand batch: the falling step's advantage is its R~ plus gamma times the
    tail's value of R~(-1); R~(r) = r - lam |r - J| + lam psi r at the batch's J and psi."""
    from rewardrisk.risk import measures as m

    trainer = Trainer(bridge_trainer("rmad-ppo").config.replace(gae_lambda=1.0))
    trans = bridge_transitions(trainer)
    r, w, tail_length = trainer.weighted_sample(trans)
    lam = 0.4
    adv, _, stats = trainer.advantages(trainer.objective(lam, 0), trans, jnp.zeros((2, 1)), r, w, tail_length)
    J, psi = float(m.expected_reward(r, w)), float(m.mean_sign_deviation(r, w))
    np.testing.assert_allclose([float(stats["J"]), float(stats["psi"])], [J, psi], rtol=1e-6)
    r_tilde = lambda x: x - lam * abs(x - J) + lam * psi * x  # noqa: E731
    g = 0.86
    expected = r_tilde(-1.0) + g * r_tilde(-1.0) * (1 - g**6) / (1 - g)
    np.testing.assert_allclose(float(adv[0, 0, 0]), expected, rtol=1e-5)


def test_advantages_without_absorbing_termination_bootstrap_nothing_at_the_horizon():
    """The ordinary Bridge: no tail pseudo-samples, the horizon step's advantage is its reward."""
    trainer = Trainer(paper_config("bridge", "ppo", batch_size=14, n_envs=2, gae_lambda=1.0))
    assert not trainer.env.absorbing_termination
    trans = bridge_transitions(trainer)._replace(terminated=jnp.zeros((7, 2), bool))
    r, w, tail_length = trainer.weighted_sample(trans)
    assert tail_length is None and r.shape == (14,) and w.shape == (14,)
    adv, targets, _ = trainer.advantages(trainer.objective(0.0, 0), trans, jnp.full((2, 1), 5.0), r, w, None)
    np.testing.assert_allclose(float(adv[6, 1, 0]), 0.7, rtol=1e-6)  # truncated: no bootstrap
    np.testing.assert_allclose(float(adv[6, 0, 0]), 0.2 + 0.86 * 5.0, rtol=1e-6)  # cut by the rollout: the critic's 5


# --- what a rollout records, and the networks' initialisation -------------------------------


def test_rollout_records_what_the_policy_and_critic_saw_and_passes_env_params():
    from rewardrisk.envs.bandit import BanditParams
    from rewardrisk.rl.networks import GaussianPolicy, critic, init_critic

    env = envs.make("bandit")
    policy = GaussianPolicy(1, log_std_init=-0.5)
    pi, vf = policy.init(jax.random.PRNGKey(0), 2), init_critic(jax.random.PRNGKey(1), 2, 2)
    carry = reset_envs(env, jax.random.PRNGKey(2), 64)
    trans, carry, last = rollout(env, policy, pi, vf, carry, jax.random.PRNGKey(3), 3, 0.9)
    assert np.array_equal(np.asarray(trans.obs[0]), np.asarray(reset_envs(env, jax.random.PRNGKey(2), 64).obs))
    dist = policy.distribution(pi, trans.obs)
    np.testing.assert_allclose(trans.log_prob, policy.log_prob(dist, trans.action), rtol=1e-6)
    np.testing.assert_allclose(trans.value, critic(vf, trans.obs), rtol=1e-6)
    np.testing.assert_allclose(last, critic(vf, carry.obs), rtol=1e-6)
    assert trans.value.shape == (3, 64, 2) and float(jnp.std(trans.action)) > 0.3  # sampled, not the mean
    # env params reach every reset and step: at |a| = 1 the reward's std is sqrt(2) x the noise floor
    saturated = GaussianPolicy(1, log_std_init=-20.0, mean_bias=5.0)
    pi_sat = saturated.init(jax.random.PRNGKey(0), 2)
    params = BanditParams(noise_floor=1.0)
    carry = reset_envs(env, jax.random.PRNGKey(2), 256, params)
    noisy, *_ = rollout(env, saturated, pi_sat, vf, carry, jax.random.PRNGKey(4), 2, 0.9, params)
    quiet, *_ = rollout(
        env, saturated, pi_sat, vf, reset_envs(env, jax.random.PRNGKey(2), 256), jax.random.PRNGKey(4), 2, 0.9
    )
    assert float(jnp.std(noisy.reward)) == pytest.approx(math.sqrt(2.0), rel=0.15)  # 512 draws, fixed seed
    assert float(jnp.std(quiet.reward)) < 1e-3


def test_network_initialisation_layers_gains_and_biases():
    from rewardrisk.rl.networks import HIDDEN, CategoricalPolicy, GaussianPolicy, init_critic, mlp

    def gain(w):  # an orthogonal matrix times g has every singular value g
        s = np.linalg.svd(np.asarray(w), compute_uv=False)
        np.testing.assert_allclose(s, s[0], rtol=1e-4)
        return float(s[0])

    pi = GaussianPolicy(3, log_std_init=-1.5, mean_bias=0.25).init(jax.random.PRNGKey(0), 7)
    layers = pi["mlp"]
    assert [lay["w"].shape for lay in layers] == [(7, HIDDEN[0]), HIDDEN, (HIDDEN[1], 3)]
    assert [gain(lay["w"]) for lay in layers] == pytest.approx([math.sqrt(2), math.sqrt(2), 0.01], rel=1e-4)
    assert all(lay["b"].dtype == jnp.float32 and lay["w"].dtype == jnp.float32 for lay in layers)
    assert np.all(np.asarray(layers[0]["b"]) == 0) and np.all(np.asarray(layers[1]["b"]) == 0)
    np.testing.assert_array_equal(layers[2]["b"], [0.25] * 3)
    assert pi["log_std"].dtype == jnp.float32 and np.all(np.asarray(pi["log_std"]) == -1.5)
    cat = CategoricalPolicy(4).init(jax.random.PRNGKey(1), 5)["mlp"]
    assert gain(cat[-1]["w"]) == pytest.approx(0.01, rel=1e-4) and cat[-1]["w"].shape == (HIDDEN[1], 4)
    vf = init_critic(jax.random.PRNGKey(2), 5, 2)
    assert gain(vf[-1]["w"]) == pytest.approx(1.0, rel=1e-4) and len(vf) == 3
    # the forward pass: tanh hidden layers, a linear head (biases made non-zero, so their sign shows)
    vf = [{"w": lay["w"], "b": lay["b"] + 0.1 * (i + 1)} for i, lay in enumerate(vf)]
    x = jnp.ones((2, 5))
    h = jnp.tanh(jnp.tanh(x @ vf[0]["w"] + vf[0]["b"]) @ vf[1]["w"] + vf[1]["b"])
    np.testing.assert_allclose(mlp(vf, x), h @ vf[2]["w"] + vf[2]["b"], rtol=1e-5)
    # each layer draws from its own one of the key's splits, one per layer
    from rewardrisk.rl.networks import init_mlp, orthogonal

    key, sizes = jax.random.PRNGKey(3), (5, 4, 3, 2)
    drawn = init_mlp(key, sizes, 0.5)
    for i, k in enumerate(jax.random.split(key, 3)):
        expected = orthogonal(k, sizes[i : i + 2], 0.5 if i == 2 else math.sqrt(2))
        np.testing.assert_array_equal(np.asarray(drawn[i]["w"]), np.asarray(expected))


# --- TRPO's cheaper paths: Fisher-vector products on a subsample, one candidate at a time -----------


@dataclasses.dataclass(frozen=True)
class LinearMeanPolicy:
    """pi(a|x) = Normal(w x, 1) with one parameter w: KL(w0 || w1) at x is (w1 - w0)^2 x^2 / 2, so
    the Fisher matrix is mean(x^2) over the states it is averaged on."""

    def distribution(self, params, obs):
        return params["w"] * obs[:, 0]

    def log_prob(self, mean, a):
        return -0.5 * (a - mean) ** 2 - 0.5 * LOG_2PI

    def entropy(self, mean):
        return jnp.full(mean.shape, 0.5 * (LOG_2PI + 1.0))

    def kl(self, m0, m1):
        return 0.5 * (m1 - m0) ** 2


@pytest.mark.parametrize("every, fisher", [(1, 2.0), (2, 4.0), (4, 4.0), (3, 8.0 / 3.0)])
def test_fisher_vector_products_on_every_kth_sample_by_hand(every, fisher):
    """States alternate x = 2, 0: mean(x^2) is 2 on all of them, 4 on every 2nd or 4th (all x = 2),
    (4 + 0 + 4) / 3 on every 3rd of 8 (indices 0, 3, 6). In one dimension CG is exact, so the full
    step is sqrt(2 max_kl / (F + damping)); the line search's KL, on every state, is step^2 (F = 2)."""
    x = np.array([2.0, 0.0] * 4)
    adv = np.where(x > 0, 1.0, -1.0)
    batch = Batch(
        obs=jnp.asarray(x)[:, None],
        action=jnp.asarray(x),
        log_prob=jnp.asarray(-0.5 * x**2 - 0.5 * LOG_2PI),
        advantage=jnp.asarray(adv),
        advantages=jnp.asarray(adv)[:, None],
        targets=jnp.zeros((8, 1)),
    )
    cfg = TRPOConfig(max_kl=0.01, cg_iters=3, cg_damping=0.1, fvp_subsample=every)
    new, info = trpo_policy_step(
        LinearMeanPolicy(), {"w": jnp.zeros(())}, batch, cfg, lambda ratio, advs: jnp.mean(ratio * advs[..., 0])
    )
    step = math.sqrt(2 * cfg.max_kl / (fisher + cfg.cg_damping))
    np.testing.assert_allclose(float(new["w"]), step, rtol=1e-6)
    np.testing.assert_allclose(float(info["kl"]), step**2, rtol=1e-6)  # mean over all 8 states of 2 step^2 x^2/4


def test_fisher_states_are_drawn_at_random_not_by_a_stride_that_meets_the_env_layout():
    """With 5 envs a batch laid out t * 5 + e and every 5th state would always be env 0's; the drawn
    states are distinct, a fifth of the batch, differ between keys, and cover every env; and the
    step uses F on exactly those states (mean x^2 over them, x = e + 1 for env e)."""
    n_envs, n = 5, 200
    x = np.tile(np.arange(1.0, n_envs + 1), n // n_envs)  # state t * 5 + e observes e + 1
    assert np.unique(x[np.asarray(fisher_indices(None, n, 5))]).tolist() == [1.0]  # the stride: env 0 only
    a, b = fisher_indices(jax.random.PRNGKey(0), n, 5), fisher_indices(jax.random.PRNGKey(1), n, 5)
    assert len(set(np.asarray(a).tolist())) == 40 and not np.array_equal(np.asarray(a), np.asarray(b))
    assert set((np.asarray(a) % n_envs).tolist()) == set(range(n_envs))
    adv = x - x.mean()  # correlated with x^2: the step goes to w > 0
    batch = Batch(
        obs=jnp.asarray(x)[:, None],
        action=jnp.asarray(x),
        log_prob=jnp.asarray(-0.5 * x**2 - 0.5 * LOG_2PI),
        advantage=jnp.asarray(adv),
        advantages=jnp.asarray(adv)[:, None],
        targets=jnp.zeros((n, 1)),
    )
    cfg = TRPOConfig(max_kl=0.01, cg_iters=3, cg_damping=0.1, fvp_subsample=5)
    new, _ = trpo_policy_step(
        LinearMeanPolicy(),
        {"w": jnp.zeros(())},
        batch,
        cfg,
        lambda ratio, advs: jnp.mean(ratio * advs[..., 0]),
        jax.random.PRNGKey(0),
    )
    fisher = float(np.mean(x[np.asarray(a)] ** 2))
    step = math.sqrt(2 * cfg.max_kl / (fisher + cfg.cg_damping))
    # the line search's KL is on every state, 0.5 w^2 mean(x^2): the first fraction 0.8^i within max_kl
    fraction = next(0.8**i for i in range(10) if 0.5 * (0.8**i * step) ** 2 * np.mean(x**2) <= cfg.max_kl)
    np.testing.assert_allclose(float(new["w"]), fraction * step, rtol=1e-5)


def test_the_line_search_of_vmapped_runs_stops_each_run_at_its_own_first_accepted_step():
    """Runs searched together (vmap) stop where each would alone: one backs off once, one rejects
    every candidate, one takes the full step, with the settings of the three tests above."""
    _, _, batch = log_std_case()
    runs = [(0.5, 0.1, 1.0), (0.5, 0.1, -1.0), (0.01, 0.5, 1.0)]  # (max_kl, damping, sign of the objective)
    alone = []
    for max_kl, damping, sign in runs:
        cfg = TRPOConfig(max_kl=max_kl, cg_iters=3, cg_damping=damping)
        alone.append(
            trpo_policy_step(
                LogStdPolicy(),
                {"s": jnp.zeros(())},
                batch,
                cfg,
                lambda ratio, advs, sign=sign: sign * jnp.mean(ratio * advs[..., 0]),
            )
        )
    assert [float(info["step_fraction"]) for _, info in alone] == pytest.approx([0.8, 0.0, 1.0])
    # the same three in one vmapped call: the objective's sign and the batch differ per run, the config not
    cfg = TRPOConfig(max_kl=0.5, cg_iters=3, cg_damping=0.1)
    signs = jnp.asarray([1.0, -1.0, 1.0, 1.0])
    together = jax.vmap(
        lambda sign: trpo_policy_step(
            LogStdPolicy(), {"s": jnp.zeros(())}, batch, cfg, lambda ratio, advs: sign * jnp.mean(ratio * advs[..., 0])
        )
    )(signs)
    new, info = together
    np.testing.assert_array_equal(np.asarray(info["step_fraction"]), [0.8, 0.0, 0.8, 0.8])
    np.testing.assert_allclose(np.asarray(new["s"])[[0, 2, 3]], float(alone[0][0]["s"]), rtol=1e-12)
    assert float(new["s"][1]) == 0.0


# --- the minibatches' shuffle ---------------------------------------------------------------------------


def test_packed_shuffle_rounds_bound_the_chance_of_a_tie():
    """n items leave 32 - ceil(log2 n) random bits; a tie in a round has chance <= n(n-1)/2 / 2^bits,
    and every round must tie to bias the result: 1 round below 1e-4, 2 below 1e-2, else no packing."""
    from rewardrisk.rl.minibatches import packed_rounds

    assert [packed_rounds(n) for n in (1, 2, 64, 80, 90, 400, 500, 2000)] == [1, 1, 1, 1, 2, 2, 0, 0]
    tie = lambda n, bits=32: n * (n - 1) / 2 / 2.0 ** (bits - (n - 1).bit_length())  # noqa: E731
    assert tie(80) < 1e-4 < tie(90) and tie(400) ** 2 < 1e-4 < tie(500) ** 2
    # 64-bit keys: the robots' batches of 4,000 and 8,000 leave 52 and 51 random bits, one round
    sizes = (500, 4000, 8000, 10**5, 2 * 10**5, 10**6)
    assert [packed_rounds(n, 64) for n in sizes] == [1, 1, 1, 1, 2, 0]
    assert tie(10**5, 64) < 1e-4 < tie(2 * 10**5, 64) and tie(2 * 10**5, 64) ** 2 < 1e-4 < tie(10**6, 64) ** 2
    assert 1 <= tie(3 * 10**6, 64) < 2 and packed_rounds(3 * 10**6, 64) == 0  # a bound in [1, 2) packs nothing


@pytest.mark.parametrize("n", [6, 400, 500, 2000])
def test_shuffled_indices_are_uniform_permutations(n):
    """Each is a permutation; over 3,000 seeded draws the position of item 0 and the item at
    position 0 are uniform (chi-square at p > 0.001; the draws are fixed, so this cannot flake),
    and whether item 0 precedes item 1 is a fair coin (within 4 standard errors)."""
    from scipy import stats

    from rewardrisk.rl.minibatches import shuffled_indices

    draws = np.asarray(jax.vmap(lambda k: shuffled_indices(k, n))(jax.random.split(jax.random.PRNGKey(3), 3000)))
    assert (np.sort(draws, axis=1) == np.arange(n)).all()
    bins = min(n, 6)
    for values in (np.argmax(draws == 0, axis=1), draws[:, 0]):
        counts = np.bincount(values * bins // n, minlength=bins)
        assert stats.chisquare(counts).pvalue > 1e-3
    first = np.mean(np.argmax(draws == 0, axis=1) < np.argmax(draws == 1, axis=1))
    assert abs(first - 0.5) < 4 * 0.5 / math.sqrt(3000)


# --- the trainer's construction -----------------------------------------------------------------


def test_default_n_envs_makes_whole_episodes_per_batch_where_the_horizon_divides_it():
    from rewardrisk.training.trainer import default_n_envs

    assert default_n_envs(64, 8) == 8 and default_n_envs(64, 64) == 1 and default_n_envs(64, 1) == 64
    # otherwise the batch's largest power-of-two divisor up to 16
    assert [default_n_envs(b, h) for b, h in ((64, 5), (10, 20), (12, 5), (7, 7), (9, 2), (48, 100))] == [
        16,
        2,
        4,
        1,
        1,
        16,
    ]


def test_the_policy_follows_the_action_space_and_the_configs_gaussian_settings():
    from rewardrisk.rl.networks import CategoricalPolicy, GaussianPolicy
    from rewardrisk.training import TrainConfig
    from rewardrisk.training.trainer import make_policy

    config = TrainConfig(env="bandit", algo="ppo", log_std_init=-0.5, trainable_std=False, mean_bias=0.25)
    assert make_policy(envs.make("bandit").action_space, config) == GaussianPolicy(1, -0.5, False, 0.25)
    assert make_policy(
        envs.make("point-reacher").action_space, TrainConfig(env="point-reacher", algo="ppo")
    ) == GaussianPolicy(1)
    assert make_policy(envs.make("bridge").action_space, TrainConfig(env="bridge", algo="ppo")) == CategoricalPolicy(4)


def test_trainer_sizes_its_batch_gamma_and_iterations_from_the_config():
    from rewardrisk.training import TrainConfig

    bandit = Trainer(TrainConfig(env="bandit", algo="ppo", batch_size=10, n_envs=3, total_steps=95))
    assert (bandit.n_envs, bandit.n_steps, bandit.batch_size, bandit.n_iterations) == (3, 3, 9, 10)
    assert bandit.gamma == envs.make("bandit").gamma and bandit.rollout.n_envs == 3
    few = Trainer(TrainConfig(env="bandit", algo="ppo", batch_size=64, total_steps=10, gamma=0.5))
    assert (few.n_envs, few.n_steps, few.n_iterations, few.gamma) == (64, 1, 1, 0.5)  # horizon 1: 64 episodes
    reacher = Trainer(TrainConfig(env="point-reacher", algo="trpo", batch_size=1000, total_steps=5000))
    horizon = reacher.env.horizon
    assert reacher.n_envs == (1000 // horizon if 1000 % horizon == 0 else 8) and reacher.n_iterations == 5
    assert isinstance(reacher.policy_update.config, TRPOConfig) and isinstance(bandit.policy_update.config, PPOConfig)
    # PPO's learning rate reaches 0 after exactly n_iterations updates of its minibatches (one here)
    assert bandit.policy_update.n_updates == 10 and bandit.policy_update.batch_size == 9
    from rewardrisk.rl import get_algorithm

    given = TrainConfig(env="bandit", algo="trpo", update=TRPOConfig())  # valid for its own algo
    with pytest.raises(RewardRiskError, match="^update: ppo takes PPOConfig settings, got TRPOConfig"):
        Trainer(given, algorithm=get_algorithm("ppo"))


def test_a_single_runs_ppo_update_sums_its_bias_gradients_as_products():
    """The layout of a program that trains one run (`flat`) traces PPO's update inside
    `bias_gradients_as_products`: each hidden layer's bias gradient a product with a column of ones,
    where the vmapped programs' layout keeps the reduce over the minibatch (docs/benchmarks.md §6)."""
    n = 400
    f32 = functools.partial(jnp.ones, dtype=jnp.float32)  # the rollout's dtype, under this module's x64 too
    batch = Batch(f32((n, 2)), f32((n, 1)), f32(n) - 1, f32(n), f32((n, 2)), f32((n, 2)))
    bias_sums = re.compile(r"across dimensions = \[0\] : \(tensor<64x64xf32>")  # minibatches of 64
    ones_products = re.compile(r"dot_general[^\n]*tensor<64x1xf32>\) -> tensor<64x1xf32>")
    found = {}
    for flat in (False, True):
        trainer = Trainer(paper_config("bandit", "rmad-ppo", total_steps=4000), one_run=flat)
        state = trainer.init(jax.random.PRNGKey(0))
        update = functools.partial(
            trainer.policy_update.update, state.opt_state, state.policy_params, state.critic_params
        )
        text = jax.jit(update).lower(batch, jax.random.PRNGKey(1)).as_text()
        found[flat] = len(bias_sums.findall(text)), len(ones_products.findall(text))
    # two hidden layers in each network; both heads' weight gradients are [64, 1] products in either
    assert found == {False: (4, 2), True: (0, 2 + 4)}


def test_trainer_keeps_its_programs_on_disk_and_its_adam_per_array_unless_told():
    from rewardrisk.rl import get_algorithm
    from rewardrisk.training import TrainConfig

    config = TrainConfig(env="bandit", algo="ppo", batch_size=8, total_steps=8)
    trainer = Trainer(config)
    assert trainer.policy_update.one_run is False and program_key(trainer) is not None
    assert Trainer(config, one_run=True).policy_update.one_run is True
    assert program_key(Trainer(config, algorithm=get_algorithm("ppo"))) is None  # code given as an object


def test_trainer_init_draws_each_network_from_its_own_key():
    from rewardrisk.rl.networks import init_critic
    from rewardrisk.training import TrainConfig

    trainer = Trainer(TrainConfig(env="bandit", algo="rcvar-ppo", batch_size=8, total_steps=8))
    key = jax.random.PRNGKey(5)
    state = trainer.init(key)
    k_pi, k_v, _, k_next = jax.random.split(key, 4)
    expected_pi = trainer.policy.init(k_pi, trainer.env.observation_size)
    expected_vf = init_critic(k_v, trainer.env.observation_size, trainer.algorithm.n_channels)
    jax.tree.map(np.testing.assert_array_equal, state.policy_params, expected_pi)
    jax.tree.map(np.testing.assert_array_equal, state.critic_params, expected_vf)
    assert state.critic_params[-1]["w"].shape[-1] == trainer.algorithm.n_channels
    np.testing.assert_array_equal(np.asarray(state.key), np.asarray(k_next))
    assert int(state.iteration) == 0 and state.iteration.dtype == jnp.int32 and state.iteration.shape == ()
    jax.tree.map(
        np.testing.assert_array_equal,
        jax.tree.leaves(state.opt_state),
        jax.tree.leaves(trainer.policy_update.init(expected_pi, expected_vf)),
    )


def test_ppo_optimizer_clips_the_global_norm_then_steps_adam_on_its_schedule():
    """make_optimizer by hand on given gradients: clip to max_grad_norm, Adam (b1 0.9, b2 0.999,
    eps 1e-5) at a rate falling linearly to 0 over n_updates * n_epochs * minibatches steps."""
    cfg = PPOConfig(learning_rate=0.1, n_epochs=2, minibatch_size=3, max_grad_norm=0.5)
    optimizer = make_optimizer(cfg, n_updates=2, batch_size=7)  # 2 minibatches: 8 steps in all
    grads = [np.array([30.0, -40.0]), np.array([0.03, 0.04]), np.array([-1e-6, 2e-6])]
    params = jnp.zeros(2)
    state = optimizer.init(params)
    m, v, x = np.zeros(2), np.zeros(2), np.zeros(2)
    for t, g in enumerate(grads, start=1):
        updates, state = optimizer.update(jnp.asarray(g), state, params)
        params = params + updates
        g = g * min(1.0, 0.5 / np.linalg.norm(g))
        m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g**2
        rate = 0.1 * (1 - (t - 1) / 8)
        x = x - rate * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-5)
        np.testing.assert_allclose(np.asarray(params), x, rtol=1e-6, atol=1e-12)  # the rate in float32
    single = make_optimizer(PPOConfig(learning_rate=0.1, minibatch_size=64), n_updates=1, batch_size=10)
    state = single.init(jnp.zeros(1))
    for _ in range(10):  # one minibatch (10 < 64) a step, 10 epochs: the rate is 0 after 10 steps
        _, state = single.update(jnp.ones(1), state, jnp.zeros(1))
    assert float(single.update(jnp.ones(1), state, jnp.zeros(1))[0][0]) == 0.0


def test_clipped_adam_is_optaxs_clip_then_adam_with_its_state():
    """Against optax.chain(clip_by_global_norm, adam) over a pytree of float32 arrays: the same state
    (checkpoints load in either), the same moments and updates to float32 rounding, on steps that are
    clipped (norm 10 and 1e3 against 0.5) and steps that are not; with a schedule and a constant rate;
    float32 updates under x64, whatever the rate's type."""
    import optax

    from rewardrisk.rl.updates import clipped_adam

    params = {"w": jnp.zeros((3, 2), jnp.float32), "b": [jnp.zeros(4, jnp.float32), jnp.zeros(1, jnp.float32)]}
    schedule = optax.linear_schedule(0.1, 0.0, 10)
    for rate in (schedule, 3e-4, jnp.float64(3e-4)):  # a float64 array as the rate too
        ours = clipped_adam(rate, 0.5, eps=1e-5)
        theirs = optax.chain(optax.clip_by_global_norm(0.5), optax.adam(rate, eps=1e-5))
        state, reference = ours.init(params), theirs.init(params)
        assert jax.tree.structure(state) == jax.tree.structure(reference)
        for t, size in enumerate((10.0, 0.01, 1e3, 0.3)):
            grads = jax.tree.map(lambda a, t=t: jnp.sin(jnp.arange(a.size, dtype=a.dtype) + t).reshape(a.shape), params)
            norm = float(optax.tree.norm(grads))
            grads = jax.tree.map(lambda g, size=size: g * (size / norm), grads)
            updates, state = ours.update(grads, state, params)
            expected, reference = theirs.update(grads, reference, params)
            close = lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-6, atol=1e-12)  # noqa: E731
            jax.tree.map(close, (updates, state), (expected, reference))
            assert {u.dtype for u in jax.tree.leaves(updates)} == {jnp.dtype(jnp.float32)}


# --- one iteration of the trainer, composed by hand ------------------------------------------------


@pytest.fixture
def x32():
    """A trainer's programs as users run them: float32 (inside the module's x64)."""
    with jax.enable_x64(False):
        yield


def _tiny_trainer(algo, **extra):
    from rewardrisk.training import TrainConfig

    settings = (
        PPOConfig(n_epochs=1, minibatch_size=8)
        if "ppo" in algo
        else TRPOConfig(vf_iters=1, minibatch_size=8, fvp_subsample=2)  # the Fisher products on 4 drawn states
    )
    return Trainer(TrainConfig(env="bandit", algo=algo, batch_size=8, total_steps=16, update=settings, **extra))


@pytest.mark.parametrize("algo, level", [("rmad-ppo", 0.3), ("rcvar-trpo", 0.4)])
def test_trainer_update_steps_the_policy_update_on_the_batch_its_statistics_make(x32, algo, level):
    """update = occupancy weights -> the objective's statistics -> GAE -> the policy update's step on the
    flattened batch, with the iteration's metrics the measures of that weighted sample."""
    from rewardrisk.risk import measures as m
    from rewardrisk.rl.ppo import ppo_update as ppo_step
    from rewardrisk.rl.trpo import fit_critic

    trainer = _tiny_trainer(algo)
    state = trainer.init(jax.random.PRNGKey(0))
    segment, _ = trainer.rollout.collect(
        state.env, state.policy_params, state.critic_params, jax.random.PRNGKey(1), trainer.n_steps
    )
    key = jax.random.PRNGKey(2)
    new, metrics = jax.jit(trainer.update)(state, segment, level, key)

    t = segment.transitions
    objective = trainer.objective(level, 0)
    r, w = t.reward.reshape(-1), jnp.full(8, 1 / 8)  # the bandit: one-step episodes, k = 0 throughout
    adv, targets, stats = trainer.advantages(objective, t, segment.last_value, r, w, None)
    batch = Batch(
        obs=t.obs.reshape(8, -1),
        action=t.action.reshape(8, -1),
        log_prob=t.log_prob.reshape(8),
        advantage=objective.direction_advantage(adv, stats).reshape(8),
        advantages=adv.reshape(8, -1),
        targets=targets.reshape(8, -1),
    )
    cfg = trainer.policy_update.config
    if algo == "rmad-ppo":
        params = {"policy": state.policy_params, "critic": state.critic_params}
        params, opt_state, info = ppo_step(
            params, state.opt_state, trainer.policy_update._adam(), trainer.policy, batch, key, cfg
        )
        pi, vf = params["policy"], params["critic"]
    else:
        k_critic, k_fisher = jax.random.split(key)
        line_search = lambda ratio, advantages: objective.surrogate(ratio, advantages, stats)  # noqa: E731
        pi, info = trpo_policy_step(trainer.policy, state.policy_params, batch, cfg, line_search, k_fisher)
        vf, opt_state, info["value_loss"] = fit_critic(
            state.critic_params, state.opt_state, trainer.policy_update._adam(), batch.obs, batch.targets, k_critic, cfg
        )
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)  # noqa: E731
    jax.tree.map(close, (new.policy_params, new.critic_params, new.opt_state), (pi, vf, opt_state))
    assert not np.allclose(
        np.asarray(new.policy_params["mlp"][-1]["w"]), np.asarray(state.policy_params["mlp"][-1]["w"])
    )
    assert int(new.iteration) == 1
    jax.tree.map(np.testing.assert_array_equal, new.env, state.env)  # the rollout's state is the iteration's
    np.testing.assert_array_equal(np.asarray(new.key), np.asarray(state.key))

    rn, alpha = np.asarray(r, np.float64), level if algo == "rcvar-trpo" else trainer.config.metric_alpha
    assert int(metrics["env_steps"]) == 8 and float(metrics["alpha"]) == pytest.approx(alpha)
    assert float(metrics["J"]) == pytest.approx(rn.mean(), rel=1e-5)
    assert float(metrics["rmad"]) == pytest.approx(np.abs(rn - rn.mean()).mean(), rel=1e-4)
    assert float(metrics["volatility"]) == pytest.approx(float(m.volatility(r, w)), rel=1e-5)
    assert float(metrics["rcvar"]) == pytest.approx(float(m.rcvar(r, w, alpha)), rel=1e-5)
    assert float(metrics["objective"]) == pytest.approx(float(objective.value(r, w)), rel=1e-5)
    assert float(metrics["target_objective"]) == float(metrics["objective"])  # no curriculum here
    assert float(metrics["episode_return"]) == pytest.approx(rn.mean(), rel=1e-5)  # 8 episodes of one step
    for name in ("kl", "policy_loss", "value_loss", "entropy"):
        assert float(metrics[name]) == pytest.approx(float(info[name]), rel=1e-5, abs=1e-9), name
    from rewardrisk.training.faults import FAULT_CODE, FAULT_KEYS

    assert set(metrics) == {
        *("env_steps", "J", "rmad", "volatility", "rcvar", "alpha", "objective", "target_objective"),
        "episode_return",
        *("kl", "policy_loss", "value_loss", "entropy", *FAULT_KEYS),
    }
    assert int(metrics[FAULT_CODE]) == 0  # nothing non-finite
    _, later = jax.jit(trainer.update)(new, segment, level, key)
    assert int(later["env_steps"]) == 16


def _segment_with_a_fall_a_cut_and_the_horizon(trainer, seed=0):
    """Bridge (absorbing, horizon 7, gamma 0.86), 7 steps of 2 envs, drawn observations, actions and
    critic values. Env 0 falls at k = 0 (6 tail steps of -1), walks, is cut by its own time limit at
    step 4 (k = 3: bootstrapped from `cut_value`), starts again. Env 1 reaches the horizon at step 2
    and falls at step 6 (k = 3, 3 tail steps of -1)."""
    from rewardrisk.rl.rollout import Segment, Transition

    rng = np.random.default_rng(seed)
    n_steps, n_envs, n_channels = 7, 2, trainer.algorithm.n_channels
    reward = np.array([[-1.0, 0.7], [0.2, 0.7], [0.2, 0.7], [0.2, 0.7], [0.2, 0.7], [0.2, 0.7], [0.2, -1.0]])
    time = np.array([[0, 4], [0, 5], [1, 6], [2, 0], [3, 1], [0, 2], [1, 3]], np.int32)
    terminated = np.zeros((n_steps, n_envs), bool)
    terminated[0, 0] = terminated[6, 1] = True
    truncated = np.zeros((n_steps, n_envs), bool)
    truncated[2, 1] = True
    cut = np.zeros((n_steps, n_envs), bool)
    cut[4, 0] = True
    episode_return = np.zeros((n_steps, n_envs))
    episode_return[0, 0], episode_return[2, 1], episode_return[6, 1] = -5.0, 2.0, -1.5
    obs = rng.normal(size=(n_steps, n_envs, trainer.env.observation_size))
    action = rng.integers(0, 4, size=(n_steps, n_envs))
    return Segment(
        Transition(
            obs=jnp.asarray(obs, jnp.float32),
            action=jnp.asarray(action, jnp.int32),
            log_prob=jnp.asarray(np.log(rng.uniform(0.15, 0.35, size=(n_steps, n_envs))), jnp.float32),
            reward=jnp.asarray(reward, jnp.float32),
            time=jnp.asarray(time),
            terminated=jnp.asarray(terminated),
            truncated=jnp.asarray(truncated),
            value=jnp.asarray(rng.normal(size=(n_steps, n_envs, n_channels)), jnp.float32),
            episode_return=jnp.asarray(episode_return, jnp.float32),
            tail_reward=jnp.asarray(np.where(terminated, -1.0, 0.0), jnp.float32),
        ),
        last_value=jnp.asarray(rng.normal(size=(n_envs, n_channels)), jnp.float32),
        cut=jnp.asarray(cut),
        cut_value=jnp.asarray(np.where(cut[..., None], 2.5, 0.0) * np.ones(n_channels), jnp.float32),
    )


@pytest.mark.parametrize("algo, level", [("rmad-trpo", 0.3), ("rcvar-ppo", 0.4)])
def test_trainer_update_weights_tails_cuts_and_occupancy_into_the_policy_updates_step(x32, algo, level):
    """The update on a host-like segment, each part composed by hand: the tail lengths T - k - 1 of
    the falls, the occupancy weights with their tail pseudo-samples, the channel rewards and tail
    values at the batch's statistics, GAE cut where the env cut itself, the gamma^k surrogate weights
    at mean 1, and the line search at those statistics. A segment where one or no episode ends
    reports the one episode's return, or NaN."""
    from rewardrisk.rl.advantages import gae, tail_value

    settings = (
        PPOConfig(n_epochs=1, minibatch_size=7)
        if "ppo" in algo
        else TRPOConfig(vf_iters=1, minibatch_size=7, fvp_subsample=2)
    )
    config = paper_config(
        "bridge",
        algo,
        batch_size=14,
        n_envs=2,
        total_steps=28,
        env_kwargs={"absorbing_termination": True},
        surrogate_weights="occupancy",
        rmad_line_search="first-order",
        update=settings,
    )
    trainer = Trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    segment = _segment_with_a_fall_a_cut_and_the_horizon(trainer)
    key = jax.random.PRNGKey(3)
    new, metrics = jax.jit(trainer.update)(state, segment, level, key)

    t, g = segment.transitions, 0.86
    tail_length = np.zeros((7, 2), np.int32)
    tail_length[0, 0], tail_length[6, 1] = 6, 3
    r = jnp.concatenate([t.reward.reshape(-1), t.tail_reward.reshape(-1)])
    w = occupancy_weights(t.time.reshape(-1), g, absorbing_tail=jnp.asarray(tail_length.reshape(-1)))
    objective = trainer.objective(level, 0)
    stats = objective.stats(r, w)
    tails = tail_value(objective.channel_rewards(t.tail_reward, stats), g, jnp.asarray(tail_length)[..., None])
    channels = objective.channel_rewards(t.reward, stats)
    lam_gae = trainer.config.gae_lambda
    adv, targets = gae(
        channels,
        t.value,
        segment.last_value,
        t.terminated,
        t.truncated,
        tails,
        g,
        lam_gae,
        segment.cut,
        segment.cut_value,
    )
    steps = np.asarray(w[:14], np.float64)
    batch = Batch(
        obs=t.obs.reshape(14, -1),
        action=t.action.reshape(14),
        log_prob=t.log_prob.reshape(14),
        advantage=objective.direction_advantage(adv, stats).reshape(14),
        advantages=adv.reshape(14, -1),
        targets=targets.reshape(14, -1),
        weight=jnp.asarray(steps / steps.mean(), jnp.float32),
    )
    pi, vf, opt_state, info = trainer.policy_update.update(
        state.opt_state,
        state.policy_params,
        state.critic_params,
        batch,
        key,
        line_search=lambda ratio, advantages: objective.surrogate(ratio, advantages, stats),
    )
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-6)  # noqa: E731
    jax.tree.map(close, (new.policy_params, new.critic_params, new.opt_state), (pi, vf, opt_state))
    assert not np.allclose(
        np.asarray(new.policy_params["mlp"][-1]["w"]), np.asarray(state.policy_params["mlp"][-1]["w"])
    )
    for name in ("kl", "policy_loss", "value_loss", "entropy"):
        assert float(metrics[name]) == pytest.approx(float(info[name]), rel=1e-4, abs=1e-7), name
    from rewardrisk.risk import measures as m

    assert float(metrics["J"]) == pytest.approx(float(m.expected_reward(r, w)), rel=1e-5)
    assert float(metrics["rmad"]) == pytest.approx(float(m.rmad(r, w)), rel=1e-5)
    assert float(metrics["objective"]) == pytest.approx(float(objective.value(r, w)), rel=1e-5)
    assert float(metrics["episode_return"]) == pytest.approx(-4.5 / 3, rel=1e-6)  # three ends: two falls, a horizon

    one_end = t._replace(  # env 1's fall alone ends an episode
        terminated=t.terminated.at[0, 0].set(False),
        truncated=t.truncated.at[2, 1].set(False),
        episode_return=t.episode_return.at[0, 0].set(0.0).at[2, 1].set(0.0),
    )
    _, once = jax.jit(trainer.update)(state, segment._replace(transitions=one_end), level, key)
    assert float(once["episode_return"]) == pytest.approx(-1.5, rel=1e-6)
    no_end = one_end._replace(terminated=jnp.zeros((7, 2), bool))
    _, never = jax.jit(trainer.update)(state, segment._replace(transitions=no_end), level, key)
    assert math.isnan(float(never["episode_return"]))


def test_trpo_update_draws_its_fisher_states_and_critic_minibatches_from_split_keys(x32):
    """TRPO.update = trpo_policy_step on the second half of split(key) (its Fisher states) and
    fit_critic on the first; on distinct observations the drawn states change the step."""
    from rewardrisk.rl.networks import CategoricalPolicy, init_critic
    from rewardrisk.rl.updates import make_policy_update

    rng = np.random.default_rng(4)
    policy, cfg = CategoricalPolicy(3), TRPOConfig(vf_iters=1, minibatch_size=4, fvp_subsample=2)
    trpo = make_policy_update(cfg, policy, n_updates=1, batch_size=8)
    pi, vf = policy.init(jax.random.PRNGKey(0), 5), init_critic(jax.random.PRNGKey(1), 5, 1)
    adv = jnp.asarray(rng.normal(size=(8, 1)), jnp.float32)
    batch = Batch(
        obs=jnp.asarray(rng.normal(size=(8, 5)), jnp.float32),
        action=jnp.asarray(rng.integers(0, 3, size=8), jnp.int32),
        log_prob=jnp.full(8, np.log(1 / 3), jnp.float32),
        advantage=adv[:, 0],
        advantages=adv,
        targets=jnp.asarray(rng.normal(size=(8, 1)), jnp.float32),
    )
    line_search = lambda ratio, a: jnp.mean(ratio * a[..., 0])  # noqa: E731
    key = jax.random.PRNGKey(7)
    new_pi, new_vf, state, info = trpo.update(trpo.init(pi, vf), pi, vf, batch, key, line_search=line_search)
    k_critic, k_fisher = jax.random.split(key)
    hand_pi, hand_info = trpo_policy_step(policy, pi, batch, cfg, line_search, k_fisher)
    hand_vf, hand_state, value_loss = fit_critic(
        vf, trpo.init(pi, vf), trpo._adam(), batch.obs, batch.targets, k_critic, cfg
    )
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-8)  # noqa: E731
    jax.tree.map(close, (new_pi, new_vf, state), (hand_pi, hand_vf, hand_state))
    jax.tree.map(close, info, {**hand_info, "value_loss": value_loss})
    strided, _ = trpo_policy_step(policy, pi, batch, cfg, line_search, None)
    other, _ = trpo_policy_step(policy, pi, batch, cfg, line_search, k_critic)
    for changed in (strided, other):
        assert not np.allclose(np.asarray(changed["mlp"][-1]["w"]), np.asarray(new_pi["mlp"][-1]["w"]), rtol=1e-4)
    with pytest.raises(TypeError, match="TRPO.update needs the batch's line-search objective"):
        trpo.update(trpo.init(pi, vf), pi, vf, batch, key)


def test_an_iteration_is_the_rollout_then_the_update_on_split_keys_and_run_scans_it(x32):
    trainer = _tiny_trainer("rmad-ppo")
    state = trainer.init(jax.random.PRNGKey(0))
    one, metrics = jax.jit(trainer.iteration)(state, 0.2)
    key, k_roll, k_update = jax.random.split(state.key, 3)
    segment, env_state = trainer.rollout.collect(
        state.env, state.policy_params, state.critic_params, k_roll, trainer.n_steps
    )
    by_hand, hand_metrics = jax.jit(trainer.update)(state._replace(env=env_state, key=key), segment, 0.2, k_update)
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)  # noqa: E731
    jax.tree.map(close, one, by_hand._replace(env=env_state))
    jax.tree.map(close, metrics, hand_metrics)
    np.testing.assert_array_equal(np.asarray(one.key), np.asarray(key))
    two, _ = jax.jit(trainer.iteration)(one, 0.2)
    scanned, stacked = jax.jit(trainer.run, static_argnums=2)(state, 0.2, 2)
    jax.tree.map(close, scanned, two)
    assert stacked["J"].shape == (2,) and stacked["env_steps"].tolist() == [8, 16]
    assert float(stacked["J"][0]) == pytest.approx(float(metrics["J"]), rel=1e-6)


def test_warm_start_replaces_the_networks_and_broadcasts_them_to_the_runs():
    from rewardrisk.training.trainer import warm_start

    trainer = _tiny_trainer("rmad-ppo")
    state = trainer.init(jax.random.PRNGKey(0))
    given = trainer.init(jax.random.PRNGKey(1))
    init = (given.policy_params, given.critic_params, None)
    same = warm_start(state, init)
    jax.tree.map(np.testing.assert_array_equal, (same.policy_params, same.critic_params), init[:2])
    assert same.env is state.env and same.opt_state is state.opt_state and same.key is state.key
    runs = warm_start(jax.tree.map(lambda x: jnp.stack([x] * 3), state), init, n_runs=3)
    assert len(jax.tree.leaves(runs.policy_params)) == len(jax.tree.leaves(given.policy_params)) > 0
    for leaf, one in zip(jax.tree.leaves(runs.policy_params), jax.tree.leaves(given.policy_params)):
        assert leaf.shape == (3,) + one.shape
        np.testing.assert_array_equal(np.asarray(leaf), np.broadcast_to(np.asarray(one), leaf.shape))
    obs_norm = {"mean": jnp.ones(2)}
    assert warm_start(state, (*init[:2], obs_norm)).env is obs_norm


def test_fit_critic_takes_each_step_on_its_minibatch_not_the_batch():
    """One minibatch of 3 of the 4 samples (the 4th is left over): the loss is that minibatch's,
    0 or 16/3 with targets [0, 0, 0, 4] at 0, never the whole batch's 4."""
    cfg = TRPOConfig(vf_iters=1, vf_lr=0.0, minibatch_size=3)
    optimizer = make_critic_optimizer(cfg)
    params = constant_critic(0.0)
    obs, targets = jnp.arange(4.0)[:, None], jnp.array([[0.0], [0.0], [0.0], [4.0]])
    for seed in range(4):
        _, _, loss = fit_critic(params, optimizer.init(params), optimizer, obs, targets, jax.random.PRNGKey(seed), cfg)
        assert float(loss) in (0.0, pytest.approx(16 / 3))


def test_ppo_loss_of_a_gaussian_policy_by_hand():
    """The clipped surrogate, value loss and entropy of a real policy on a batch whose advantages have
    a non-zero mean: each term recomputed in numpy from the policy's log-density."""
    from rewardrisk.rl.networks import GaussianPolicy, critic, init_critic

    policy = GaussianPolicy(2, log_std_init=-0.5)
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    params = {"policy": policy.init(k1, 3), "critic": init_critic(k2, 3, 2)}
    rng = np.random.default_rng(0)
    obs, action = rng.normal(size=(5, 3)), rng.normal(size=(5, 2))
    old_log_prob, adv, targets = rng.normal(-2.0, 0.3, 5), rng.normal(3.0, 2.0, 5), rng.normal(size=(5, 2))
    batch = Batch(
        obs=jnp.asarray(obs),
        action=jnp.asarray(action),
        log_prob=jnp.asarray(old_log_prob),
        advantage=jnp.asarray(adv),
        advantages=jnp.asarray(adv)[:, None],
        targets=jnp.asarray(targets),
    )
    cfg = PPOConfig(clip=0.2, vf_coef=0.5, ent_coef=0.01)
    loss, info = ppo_loss(params, policy, batch, cfg)
    mean = np.asarray(policy.distribution(params["policy"], jnp.asarray(obs))[0])
    log_std = -0.5
    log_prob = np.sum(-0.5 * ((action - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * LOG_2PI, axis=-1)
    ratio = np.exp(log_prob - old_log_prob)
    a = (adv - adv.mean()) / (adv.std() + 1e-8)
    policy_loss = -np.mean(np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    values = critic(params["critic"], obs, np)
    value_loss = np.mean(np.sum((values - targets) ** 2, axis=-1))
    entropy = 2 * (log_std + 0.5 * math.log(2 * math.pi * math.e))
    # the networks are float32
    np.testing.assert_allclose(float(info["policy_loss"]), policy_loss, rtol=1e-6)
    np.testing.assert_allclose(float(info["value_loss"]), value_loss, rtol=1e-6)
    np.testing.assert_allclose(float(info["entropy"]), entropy, rtol=1e-6)
    np.testing.assert_allclose(float(loss), policy_loss + 0.5 * value_loss - 0.01 * entropy, rtol=1e-6)
    np.testing.assert_allclose(float(info["kl"]), np.mean((ratio - 1) - np.log(ratio)), rtol=1e-6)


def _packed_order_by_hand(bits, n):
    """Each round sorts (random bits with the index's bits cleared) | index and keeps the order of the
    indices; `bits` [rounds, n]."""
    mask = (1 << (n - 1).bit_length()) - 1
    order = np.arange(n)
    for round_bits in np.asarray(bits).astype(np.int64):
        order = order[np.sort((round_bits & ~mask & 0xFFFFFFFF) | np.arange(n)) & mask]
    return order.tolist()


def test_the_packed_shuffle_is_the_sort_of_its_keys_random_bits_round_by_round():
    """Recomputed from the same bits, one draw of [rounds, n], for one round (n = 6) and two (n = 90)."""
    from rewardrisk.rl.minibatches import packed_rounds, shuffled_indices

    for n, rounds in ((6, 1), (90, 2)):
        assert packed_rounds(n) == rounds
        key = jax.random.PRNGKey(11)
        drawn = shuffled_indices(key, n)
        bits = jax.random.bits(key, (rounds, n), jnp.uint32)
        assert drawn.dtype == jnp.int32 and np.asarray(drawn).tolist() == _packed_order_by_hand(bits, n)


def test_the_trainers_objective_carries_the_configs_line_search_and_offset():
    assert Trainer(paper_config("bandit", "rmad-trpo")).objective(0.3, 0).line_search == "first-order"
    bound = Trainer(paper_config("bandit", "rmad-trpo", rmad_line_search="bound")).objective(0.3, 0)
    assert bound.line_search == "bound" and float(bound.lam) == pytest.approx(0.3)
    assert Trainer(paper_config("bandit", "rcvar-trpo", offset=False)).objective(0.2, 0).offset is False


def test_a_large_batchs_shuffle_sorts_64_bit_keys_of_its_draws_two_words_whatever_jaxs_setting():
    """n = 8,000: the high word then the low word of each key, the index in its 13 low bits, one round,
    recomputed in numpy's uint64; the same order with JAX's 64-bit mode on. Beyond what 64-bit keys
    pack, `jax.random.permutation` itself."""
    from rewardrisk.rl.minibatches import packed_rounds, shuffled_indices

    n, key = 8000, jax.random.PRNGKey(5)
    assert packed_rounds(n) == 0 and packed_rounds(n, 64) == 1
    words = np.asarray(jax.random.bits(key, (1, 2, n), jnp.uint32)).astype(np.uint64)
    keys = (words[0, 0] << np.uint64(32)) | words[0, 1]
    mask = np.uint64((1 << 13) - 1)
    by_hand = (np.sort((keys & ~mask) | np.arange(n, dtype=np.uint64)) & mask).astype(np.int64)
    drawn = jax.jit(shuffled_indices, static_argnums=1)(key, n)
    assert drawn.dtype == jnp.int32 and np.asarray(drawn).tolist() == by_hand.tolist()
    with jax.enable_x64(True):
        drawn = shuffled_indices(key, n)
        assert drawn.dtype == jnp.int32 and np.asarray(drawn).tolist() == by_hand.tolist()
    assert packed_rounds(10**6, 64) == 0
    np.testing.assert_array_equal(shuffled_indices(key, 10**6), jax.random.permutation(key, 10**6))
    # a batch that 32-bit keys pack sorts 32-bit keys: its program holds no 64-bit type
    program = lambda n: str(jax.make_jaxpr(lambda k: shuffled_indices(k, n))(key))  # noqa: E731
    assert "u64" not in program(90) and "u64" in program(n)


def test_packed_rounds_switch_at_their_tie_bounds_and_index_bits_fit_the_largest_index():
    from rewardrisk.rl.minibatches import _index_bits, packed_rounds

    assert [_index_bits(n) for n in (1, 2, 3, 8, 9, 1024, 1025)] == [1, 1, 2, 3, 4, 10, 11]
    # 1 round while a tie in it is below 1e-4, 2 while two are, else none (a tie bound of 1 or more included)
    assert [packed_rounds(n) for n in (82, 83, 410, 411, 2048, 2049, 5000)] == [1, 2, 2, 0, 0, 0, 0]


def test_the_update_follows_the_curriculum_at_the_states_iteration_and_trpo_needs_its_line_search(x32):
    from rewardrisk.risk.objectives import alpha_curriculum

    trainer = _tiny_trainer("rcvar-ppo", curriculum_tau=2.0)
    state = trainer.init(jax.random.PRNGKey(0))._replace(iteration=jnp.int32(3))
    segment, _ = trainer.rollout.collect(state.env, state.policy_params, state.critic_params, jax.random.PRNGKey(1), 1)
    _, metrics = jax.jit(trainer.update)(state, segment, 0.4, jax.random.PRNGKey(2))
    assert float(metrics["alpha"]) == pytest.approx(float(alpha_curriculum(3, 0.4, 2.0)), rel=1e-6)
    assert int(metrics["env_steps"]) == 4 * 8
    trpo = _tiny_trainer("rcvar-trpo")
    with pytest.raises(TypeError, match="^TRPO.update needs the batch's line-search objective$"):
        trpo.policy_update.update(None, None, None, None, None)


def _rcvar_of_equal_weights(r, alpha):
    """RCVaR_alpha of n equally weighted rewards, by hand: the mean of the lowest alpha n of them."""
    r = np.sort(np.asarray(r, np.float64))
    whole = int(np.floor(alpha * len(r)))
    return (r[:whole].sum() + (alpha * len(r) - whole) * r[whole]) / (alpha * len(r))


def test_a_curriculum_logs_the_objective_at_alpha_k_and_at_the_target_level(x32):
    """The bandit's 8 one-step episodes weigh alike (k = 0): RCVaR at the curriculum's alpha_3 and at
    the target 0.4, by hand. Without a curriculum the two columns are one number."""
    from rewardrisk.risk.objectives import alpha_curriculum

    trainer = _tiny_trainer("rcvar-ppo", curriculum_tau=2.0)
    state = trainer.init(jax.random.PRNGKey(0))._replace(iteration=jnp.int32(3))
    segment, _ = trainer.rollout.collect(state.env, state.policy_params, state.critic_params, jax.random.PRNGKey(1), 1)
    _, metrics = jax.jit(trainer.update)(state, segment, 0.4, jax.random.PRNGKey(2))
    rewards = np.asarray(segment.transitions.reward).reshape(-1)
    alpha_k = float(alpha_curriculum(3, 0.4, 2.0))
    assert alpha_k == pytest.approx(0.4 + 0.6 * 0.5**1.5, rel=1e-6)  # 0.612
    assert float(metrics["objective"]) == pytest.approx(_rcvar_of_equal_weights(rewards, alpha_k), abs=2e-6)
    assert float(metrics["target_objective"]) == pytest.approx(_rcvar_of_equal_weights(rewards, 0.4), abs=2e-6)
    assert float(metrics["target_objective"]) < float(metrics["objective"]) - 0.01
    plain = _tiny_trainer("rcvar-ppo")
    _, metrics = jax.jit(plain.update)(state, segment, 0.4, jax.random.PRNGKey(2))
    assert float(metrics["target_objective"]) == float(metrics["objective"])
    assert float(metrics["objective"]) == pytest.approx(_rcvar_of_equal_weights(rewards, 0.4), abs=2e-6)


def test_an_update_that_makes_non_finite_parameters_is_not_taken_and_says_so(x32):
    """A NaN in the policy's parameters makes the policy loss and the new parameters non-finite:
    the fault code has both bits (loss and parameters, no reward or observation), no step is
    named, and the update keeps the state's networks and policy update state."""
    from rewardrisk.training.faults import FAULT_CODE, FAULT_ENV, FAULT_STEP, KINDS

    trainer = _tiny_trainer("rmad-ppo")
    state = trainer.init(jax.random.PRNGKey(0))
    leaves, tree = jax.tree.flatten(state.policy_params)
    leaves[0] = leaves[0].reshape(-1).at[0].set(jnp.nan).reshape(leaves[0].shape)
    poisoned = state._replace(policy_params=jax.tree.unflatten(tree, leaves))
    segment, _ = trainer.rollout.collect(
        state.env, state.policy_params, state.critic_params, jax.random.PRNGKey(1), trainer.n_steps
    )
    new, metrics = jax.jit(trainer.update)(poisoned, segment, 0.3, jax.random.PRNGKey(2))
    assert int(metrics[FAULT_CODE]) == (1 << KINDS.index("loss")) | (1 << KINDS.index("parameters"))
    assert int(metrics[FAULT_STEP]) == int(metrics[FAULT_ENV]) == -1
    same = lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # noqa: E731
    jax.tree.map(same, (new.policy_params, new.critic_params, new.opt_state), poisoned[:3])


def test_ppo_steps_adam_over_one_flat_vector_when_asked():
    """`flat`: optax.flatten's Adam, one moment vector for all parameters, not one per array."""
    from rewardrisk.rl.networks import CategoricalPolicy, init_critic
    from rewardrisk.rl.updates import make_policy_update

    policy = CategoricalPolicy(3)
    pi, vf = policy.init(jax.random.PRNGKey(0), 4), init_critic(jax.random.PRNGKey(1), 4, 1)
    n_params = sum(x.size for x in jax.tree.leaves((pi, vf)))
    for flat, sizes in ((True, [n_params]), (False, sorted(x.size for x in jax.tree.leaves((pi, vf))))):
        ppo = make_policy_update(PPOConfig(), policy, n_updates=2, batch_size=8, one_run=flat)
        moments = [s for s in jax.tree.leaves(ppo.init(pi, vf), is_leaf=lambda x: hasattr(x, "mu")) if hasattr(s, "mu")]
        assert len(moments) == 1
        assert sorted(x.size for x in jax.tree.leaves(moments[0].mu)) == sizes


def _trpo_case(seed=5, n=8):
    from rewardrisk.rl.networks import CategoricalPolicy

    rng = np.random.default_rng(seed)
    policy = CategoricalPolicy(3)
    params = policy.init(jax.random.PRNGKey(seed), 5)
    last = params["mlp"][-1]
    params = {
        "mlp": [*params["mlp"][:-1], {"w": 100.0 * last["w"], "b": jnp.array([0.5, 0.0, -0.5])}]
    }  # far from uniform
    obs = jnp.asarray(rng.normal(size=(n, 5)), jnp.float32)
    action = jnp.asarray(rng.integers(0, 3, size=n), jnp.int32)
    log_prob = policy.log_prob(policy.distribution(params, obs), action)
    adv = jnp.asarray(rng.normal(size=n), jnp.float32)
    batch = Batch(obs, action, log_prob, adv, adv[:, None], jnp.zeros((n, 1)))
    line_search = lambda ratio, a: jnp.mean(ratio * a[..., 0])  # noqa: E731
    return policy, params, batch, line_search


def test_trpo_step_is_invariant_to_an_affine_change_of_the_direction_advantage_with_an_entropy_bonus(x32):
    """The direction's advantages are normalised (mean 0, std 1) before the entropy bonus is added,
    so 3 A + 5 gives the step A gives; the bonus makes the scale visible (without it TRPO's step is
    scale-free anyway)."""
    policy, params, batch, line_search = _trpo_case()
    cfg = TRPOConfig(ent_coef=0.05, fvp_subsample=1)
    step, info = trpo_policy_step(policy, params, batch, cfg, line_search)
    moved = batch._replace(advantage=3.0 * batch.advantage + 5.0)
    same, _ = trpo_policy_step(policy, params, moved, cfg, line_search)
    assert float(info["step_accepted"]) == 1.0
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6), step, same
    )
    without, _ = trpo_policy_step(policy, params, batch, TRPOConfig(fvp_subsample=1), line_search)
    assert not np.allclose(np.asarray(without["mlp"][-1]["w"]), np.asarray(step["mlp"][-1]["w"]), atol=1e-5)


def test_trpo_step_with_zero_advantages_follows_the_entropy_bonus(x32):
    """With every advantage 0 the surrogate is the entropy bonus alone: the accepted step raises the
    policy's mean entropy, within max_kl."""
    policy, params, batch, line_search = _trpo_case()
    zero = batch._replace(advantage=jnp.zeros(8), advantages=jnp.zeros((8, 1)))
    cfg = TRPOConfig(ent_coef=0.1, fvp_subsample=1)
    step, info = trpo_policy_step(policy, params, zero, cfg, line_search)
    entropy = lambda p: float(jnp.mean(policy.entropy(policy.distribution(p, batch.obs))))  # noqa: E731
    assert float(info["step_accepted"]) == 1.0 and float(info["kl"]) <= cfg.max_kl
    assert entropy(step) > entropy(params) + 1e-4


def test_trpo_rejects_every_candidate_that_only_ties_the_old_objective(x32):
    """A line-search objective that no step changes (every candidate ties L(theta_old)): no
    candidate improves on it, so no step is taken, though the shorter candidates are within max_kl."""
    policy, params, batch, _ = _trpo_case()
    flat_objective = lambda ratio, a: jnp.zeros(())  # noqa: E731
    step, info = trpo_policy_step(policy, params, batch, TRPOConfig(fvp_subsample=1), flat_objective)
    assert float(info["step_accepted"]) == 0.0 and float(info["step_fraction"]) == 0.0
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), step, params)


def test_trpo_surrogate_weights_count_each_state_as_often_as_its_weight(x32):
    """Weights 2 on four states and 0 on copies of them, whose advantages mirror theirs about the same
    mean (so the batch's mean and std are theirs): the step is the one the four states make alone."""
    policy, params, half, line_search = _trpo_case(n=4)
    mirrored = 2.0 * half.advantage.mean() - half.advantage
    twice = lambda x, y=None: jnp.concatenate([x, x if y is None else y])  # noqa: E731
    batch = Batch(
        twice(half.obs),
        twice(half.action),
        twice(half.log_prob),
        twice(half.advantage, mirrored),
        twice(half.advantages, mirrored[:, None]),
        twice(half.targets),
        weight=jnp.array([2.0] * 4 + [0.0] * 4),
    )
    cfg = TRPOConfig(fvp_subsample=1)
    weighted, info = trpo_policy_step(policy, params, batch, cfg, line_search)
    alone, alone_info = trpo_policy_step(policy, params, half, cfg, line_search)
    assert float(info["step_accepted"]) == 1.0
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)  # noqa: E731
    jax.tree.map(close, weighted, alone)
    close(info["kl"], alone_info["kl"])
