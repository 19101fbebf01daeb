"""The noisy robots in JAX (docs/math.md §5): the paper's modifications checked by hand at fixed keys
and statistically, Brax's Hopper stepped with them, its re-weighted reward >= 0 on random rollouts,
a fall's absorbing tail in the statistics and the advantages, a vmapped train of 2 levels x 2 seeds
resumed bitwise, and the bundled configs. Brax programs compile in seconds each: the env, one random
rollout and one trained sweep are shared by the tests of this module."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewardrisk import envs
from rewardrisk.compute import programs
from rewardrisk.envs import brax_robots as br
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation.episodes import rollout_episodes
from rewardrisk.rl.rollout import rollout
from rewardrisk.training import Trainer, checkpoint, paper_config, train

T, GAMMA = 500, 0.999


@pytest.fixture(scope="module")
def hopper():
    return envs.make("hopper-brax")


def random_actor(key, obs):
    return jax.random.uniform(key, (3,), minval=-1.0, maxval=1.0)


@pytest.fixture(scope="module")
def random_episodes(hopper):
    """64 complete episodes of the noisy Hopper under uniformly random actions."""
    return jax.device_get(jax.jit(lambda k: rollout_episodes(hopper, random_actor, k, 64))(jax.random.PRNGKey(0)))


# --- the paper's modifications, by hand ----------------------------------------------------------


def test_action_noise_by_hand_at_a_fixed_key():
    key = jax.random.PRNGKey(3)
    a = jnp.array([0.9, -0.5, 0.0, 1.0, -0.2, -1.0, -1.0, -1.0, -1.0])
    z = np.asarray(jax.random.normal(key, (9,)), np.float64)
    expected = np.clip(np.asarray(a, np.float64) + np.abs(np.asarray(a, np.float64)) ** 3 * z, -1.0, 1.0)
    np.testing.assert_allclose(np.asarray(br.noisy_action(key, a)), expected, rtol=1e-6, atol=1e-7)
    assert float(br.noisy_action(key, a)[2]) == 0.0  # no action, no noise
    assert np.any(z[5:] < 0) and np.any(z[3:] > 0)  # both bounds clip here: -1 - |z| and 1 + |z|


def test_the_robots_terms_keep_float32_under_x64(x64):
    """Brax's state is float32 and a rollout's scan carries the reward: under x64 the noisy action and
    the costs stay float32 whatever the inputs' precision."""
    a = jnp.array([0.5, -0.9, 0.2], jnp.float32)
    assert br.noisy_action(jax.random.PRNGKey(0), a).dtype == jnp.float32
    position, velocity = np.zeros(3, np.float32), np.ones(3, np.float32)
    costs = br.pybullet_costs(np.asarray(a, np.float64), position, velocity, -np.ones(3, np.float32), np.ones(3))
    assert [c.dtype for c in costs] == [jnp.float32] * 3


def test_action_noise_has_variance_a_to_the_sixth():
    """Normal(0, a^6) per component: sample variance within 5% at 40,000 draws (its relative sd is 0.7%);
    a <= 0.5 so that clipping at 1 never bites."""
    a = jnp.array([0.2, -0.35, 0.5])
    received = jax.vmap(lambda k: br.noisy_action(k, a))(jax.random.split(jax.random.PRNGKey(1), 40_000))
    eps = np.asarray(received, np.float64) - np.asarray(a, np.float64)
    assert np.all(np.abs(eps.mean(0)) < 4 * np.abs(np.asarray(a, np.float64)) ** 3 / 200)  # 4 sd of the mean
    np.testing.assert_allclose(eps.var(0), np.asarray(a, np.float64) ** 6, rtol=0.05)


def test_reward_noise_is_plus_or_minus_x_with_probability_one_half():
    a = jnp.array([0.8, -0.6, 0.3])
    x = min(0.5, 0.5 * float(np.mean(np.asarray(a, np.float64) ** 6)))
    draws = np.asarray(jax.vmap(lambda k: br.reward_noise(k, a))(jax.random.split(jax.random.PRNGKey(2), 20_000)))
    np.testing.assert_allclose(np.abs(draws), x, rtol=1e-6)
    assert abs(np.mean(draws > 0) - 0.5) < 0.011  # 3 sd of a fair coin's share at 20,000 draws
    assert float(br.reward_noise(jax.random.PRNGKey(0), jnp.ones(3))) in (0.5, -0.5)  # the cap


def test_hoppers_reweighted_reward_and_its_floor():
    # 2 healthy + 1.5 forward - 1.5 work - 0.05 stall - 0.1 at_limit
    assert float(br.hopper_reward(1.0, 0.4, 0.2, 0.5, 1.0)) == pytest.approx(2.0 + 0.6 - 0.3 - 0.025 - 0.1)
    assert float(br.hopper_reward(1.0, -2.0, 0.1, 0.3, 0.0)) == 0.5  # 2 - 3 - 0.15 - 0.015 < 0.5: the floor
    assert float(br.hopper_reward(1.0, -0.6, 0.0, 0.0, 2.0)) == pytest.approx(0.9)
    assert float(br.hopper_reward(1.0, -0.6, 0.0, 0.0, 0.0, floor=-9.0)) == pytest.approx(1.1)
    assert float(br.hopper_reward(0.5, 0.0, 0.0, 0.0, 0.0, floor=-9.0)) == pytest.approx(1.0)  # 2 x healthy
    # PyBullet's own weights on Walker2d, no floor: 1 + 0.3 - 2 (0.4) - 0.1 (0.6) - 0.1 (3)
    assert float(br.walker_reward(1.0, 0.3, 0.4, 0.6, 3.0)) == pytest.approx(1.3 - 0.8 - 0.06 - 0.3)


def test_pybullet_costs_by_hand():
    """Three joints with ranges [-2.618, 0], [-2.618, 0], [-0.785, 0.785] (the Hopper's thigh, leg,
    foot): the first at 0.995 of its range from the middle (at its limit), the others inside."""
    low = np.array([-2.61799, -2.61799, -0.785398], np.float32)
    high = np.array([0.0, 0.0, 0.785398], np.float32)
    position = np.array([-0.0065, -1.3, 0.5], np.float32)  # scaled: 0.995, 0.0069, 0.637
    velocity = np.array([3.0, -10.0, 0.5], np.float32)
    a = np.array([0.5, -1.0, 0.2], np.float32)
    work, stall, at_limit = br.pybullet_costs(a, position, velocity, low, high)
    assert float(work) == pytest.approx(np.mean(np.abs(a * 0.1 * velocity)), rel=1e-6)  # (0.15 + 1 + 0.01) / 3
    assert float(stall) == pytest.approx(np.mean(a.astype(np.float64) ** 2), rel=1e-6)
    assert float(at_limit) == 1.0
    _, _, both = br.pybullet_costs(a, np.array([-0.0065, -2.612, 0.0], np.float32), velocity, low, high)
    assert float(both) == 2.0  # the leg's -2.612 is at its lower limit too (scaled -0.995)
    _, _, none = br.pybullet_costs(a, (low + high) / 2, velocity, low, high)
    assert float(none) == 0.0  # every joint at the middle of its range


# --- the env -------------------------------------------------------------------------------------


def test_a_step_is_brax_with_the_papers_noise_by_hand(hopper):
    """One step at a fixed key against Brax stepped directly: the action the robot received, the
    re-weighted reward from Brax's alive and progress and PyBullet's costs computed by hand from the
    joints' positions and velocities after the step (the Hopper's thigh, leg and foot are its
    generalised coordinates 3-5, with the ranges of its model), the reward noise, the observation."""
    key = jax.random.PRNGKey(7)
    _, state = jax.jit(hopper.reset)(jax.random.PRNGKey(0))  # op by op, Brax's reset is 160 compiles
    a = jnp.array([0.9, -0.7, 0.4], jnp.float32)
    k_action, k_reward = jax.random.split(key)
    a64 = np.asarray(a, np.float64)
    received = np.clip(a64 + np.abs(a64) ** 3 * np.asarray(jax.random.normal(k_action, (3,)), np.float64), -1, 1)

    @jax.jit  # one program for both: a Brax step compiles for 7 s
    def steps(key, state, a, received):
        return hopper.step(key, state, a), hopper.brax.step(state.inner, received)

    (obs, new, reward, terminated, truncated, info), brax_next = steps(
        key, state, a, jnp.asarray(received, jnp.float32)
    )
    m = {k: float(v) for k, v in brax_next.metrics.items()}
    q = np.asarray(brax_next.pipeline_state.q, np.float64)[3:]
    qd = np.asarray(brax_next.pipeline_state.qd, np.float64)[3:]
    low, high = np.radians([-150.0, -150.0, -45.0]), np.radians([0.0, 0.0, 45.0])
    work = np.mean(np.abs(received * 0.1 * qd))
    at_limit = np.sum(np.abs(2 * (q - low) / (high - low) - 1) > 0.99)
    assert work > 0.01  # the joints moved
    x = min(0.5, 0.5 * np.mean(a64**6))
    noise = x if bool(jax.random.bernoulli(k_reward)) else -x
    alive, progress = m["reward_healthy"], m["reward_forward"]
    reweighted = 2 * alive + 1.5 * progress - 1.5 * work - 0.05 * np.mean(received**2) - 0.1 * at_limit
    expected = max(0.5, reweighted) + noise
    assert float(reward) == pytest.approx(expected, rel=1e-5)
    np.testing.assert_allclose(np.asarray(obs), np.append(np.asarray(brax_next.obs), (T - 1) / T), rtol=1e-5, atol=1e-6)
    assert bool(terminated) == bool(brax_next.done) and not bool(truncated)
    assert float(info["forward_velocity"]) == pytest.approx(m["x_velocity"])
    assert (hopper.horizon, hopper.gamma, hopper.absorbing_reward, hopper.observation_size) == (T, GAMMA, 0.0, 12)


@pytest.mark.slow  # 64 Brax episodes compile and run for most of a minute
def test_random_rollouts_fall_and_every_hopper_reward_is_non_negative(random_episodes):
    eps = random_episodes
    alive = np.arange(T)[None, :] < eps.lengths[:, None]
    assert np.all(eps.rewards[alive] >= 0.0)  # floor 0.5, noise at most 0.5
    assert np.all(eps.rewards[~alive] == 0.0)
    assert eps.terminated.mean() > 0.9  # random torques topple the hopper...
    assert np.all(eps.tail_reward == 0.0)  # ...into the absorbing 0,
    # before the horizon: a fall may also come at the very last step (its tail then empty), as 2 of
    # these 64 do on some machines (float rounding, and with it the trajectories, differs by CPU)
    assert (eps.lengths[eps.terminated] < T).mean() > 0.9
    assert np.isfinite(eps.step_sums["forward_velocity"]).all()


@pytest.mark.slow  # Brax compiles for half a minute; absorbing tails: test_fidelity, test_rl_by_hand (Bridge)
def test_a_fall_is_absorbing_with_reward_zero_in_statistics_and_advantages(hopper):
    """A rollout of a fresh RMAD-PPO policy (std 1: it falls): each fall at step k adds a pseudo-sample
    of reward 0 whose weight is gamma (1 - gamma^(T-k-1)) / (1 - gamma) times the step's (the tail's
    steps k+1 .. T-1 weigh gamma^j each), and its lambda-return target
    is R~(r_k) + gamma R~(0) (1 - gamma^(T-k-1)) / (1 - gamma), nothing bootstrapped."""
    trainer = Trainer(paper_config("hopper-brax", "rmad-ppo", batch_size=1000, total_steps=1000))
    state = trainer.init(jax.random.PRNGKey(0))
    trans, _, last_value = jax.jit(
        lambda s: rollout(
            trainer.env, trainer.policy, s.policy_params, s.critic_params, s.env, s.key, trainer.n_steps, trainer.gamma
        )
    )(state)
    r, w, tail_length = trainer.weighted_sample(trans)
    n = trainer.batch_size
    fell = np.asarray(trans.terminated).reshape(-1)
    k = np.asarray(trans.time).reshape(-1)
    assert fell.sum() >= 2
    step_w, tail_w = np.asarray(w, np.float64)[:n], np.asarray(w, np.float64)[n:]
    assert np.all(tail_w[~fell] == 0.0)
    np.testing.assert_allclose(
        tail_w[fell] / step_w[fell], GAMMA * (1 - GAMMA ** (T - k[fell] - 1)) / (1 - GAMMA), rtol=1e-4
    )
    assert np.all(np.asarray(r)[n:][fell] == 0.0)
    objective = trainer.objective(0.5, 0)
    adv, targets, stats = trainer.advantages(objective, trans, last_value, r, w, tail_length)
    channel = lambda x: np.asarray(objective.channel_rewards(jnp.asarray(x, jnp.float32), stats))[..., 0]  # noqa: E731
    t_idx, e_idx = np.nonzero(np.asarray(trans.terminated))
    L = T - np.asarray(trans.time)[t_idx, e_idx] - 1
    tail = channel(np.zeros_like(L, np.float32)) * (1 - GAMMA**L) / (1 - GAMMA)
    expected_targets = channel(np.asarray(trans.reward)[t_idx, e_idx]) + GAMMA * tail
    np.testing.assert_allclose(np.asarray(targets)[t_idx, e_idx, 0], expected_targets, rtol=1e-4, atol=1e-4)


def test_backends_and_options_are_checked_and_recorded():
    with pytest.raises(RewardRiskError, match="backend must be one of positional, generalized, mjx"):
        envs.make("walker-brax", backend="tiny")
    walker = envs.make("walker-brax", noise=False)
    assert (walker.backend, walker.noise, walker.reward_noise_cap) == ("positional", False, 0.5)
    # the backend is in every run's config, given or not
    assert paper_config("walker-brax", "ppo").env_kwargs == {"backend": "positional"}
    assert paper_config("walker-brax", "ppo", env_kwargs={"noise": False}).env_kwargs == {
        "backend": "positional",
        "noise": False,
    }
    assert (walker.observation_size, walker.action_space.shape) == (18, (6,))
    q_address, qd_address, low, high = walker.joints  # the six leg joints, PyBullet's order
    assert q_address.tolist() == qd_address.tolist() == [3, 4, 5, 6, 7, 8]
    np.testing.assert_allclose(low, np.radians([-150, -150, -45] * 2), rtol=1e-5)  # the model has 6 digits
    np.testing.assert_allclose(high, np.radians([0, 0, 45] * 2), atol=1e-6)


def test_a_robots_programs_are_keyed_by_its_data_and_kept_on_disk():
    """The robots hold Brax's env object, which is not plain data: their identity (name, settings, the
    simulator's versions) keys the training and evaluation programs on disk instead."""
    hopper = programs.key_of(envs.make("hopper-brax"))
    assert hopper is not None and "hopper-brax" in hopper and "brax" in hopper and "mujoco" in hopper
    assert hopper == programs.key_of(envs.make("hopper-brax", backend="positional"))
    others = [
        envs.make("walker-brax"),
        envs.make("hopper-brax", noise=False),
        envs.make("hopper-brax", reward_noise_cap=0.25),
        envs.make("hopper-brax", backend="generalized"),
    ]
    assert len({hopper, *(programs.key_of(env) for env in others)}) == 5
    assert programs.key_of(paper_config("hopper-brax", "rmad-ppo"), False, envs.make("hopper-brax")) is not None


# --- training ------------------------------------------------------------------------------------

SWEEP_CONFIG = dict(batch_size=1000, total_steps=2000)  # 2 envs x 500 steps, 2 iterations


@pytest.mark.slow  # the Brax physics compiles for a minute; a step is checked by hand in the default suite
def test_a_vmapped_sweep_of_two_levels_and_two_seeds_trains_end_to_end():
    """RMAD-PPO at lam 0 and 0.5 x seeds 0, 1 on the Brax Hopper in one compiled program."""
    result = train(
        paper_config("hopper-brax", "rmad-ppo", **SWEEP_CONFIG), [0.0, 0.5], [0, 1], progress=False, chunks=1
    )
    grid = result.grid_metrics()
    assert grid["J"].shape == (2, 2, 2) and np.isfinite(grid["objective"]).all()
    assert np.all(grid["env_steps"][..., -1] == 2000)
    assert not np.allclose(grid["J"][:, 0], grid["J"][:, 1])  # the seeds differ
    lam0, lam5 = grid["objective"][0], grid["objective"][1]
    np.testing.assert_allclose(lam0, grid["J"][0], rtol=1e-6)  # lam 0: the objective is J
    np.testing.assert_allclose(lam5, grid["J"][1] - 0.5 * grid["rmad"][1], rtol=1e-5)


@pytest.mark.slow
def test_a_vmapped_sweep_of_two_levels_and_two_seeds_resumes_bitwise(tmp_path, monkeypatch):
    """Killed after its first checkpoint and resumed, every metric and parameter of the 2 x 2 sweep
    (4 iterations) is bitwise the uninterrupted one."""
    config = paper_config("hopper-brax", "rmad-ppo", batch_size=1000, total_steps=4000)
    full = train(config, [0.0, 0.5], [0, 1], progress=False, chunks=2)
    original, calls = checkpoint.save_training, {"n": 0}

    def save_then_die(*args, **kwargs):
        original(*args, **kwargs)
        calls["n"] += 1
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "save_training", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(config, [0.0, 0.5], [0, 1], progress=False, chunks=2, checkpoint_dir=tmp_path)
    monkeypatch.setattr(checkpoint, "save_training", original)
    resumed = train(config, [0.0, 0.5], [0, 1], progress=False, chunks=2, checkpoint_dir=tmp_path)
    for name in full.metrics:
        np.testing.assert_array_equal(full.metrics[name], resumed.metrics[name])
    for a, b in zip(jax.tree.leaves(full.state.policy_params), jax.tree.leaves(resumed.state.policy_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bundled_brax_configs_carry_the_papers_settings():
    from rewardrisk.experiments.config import load_config

    hopper = {g.algo: g for g in load_config("hopper-brax").algorithms}
    h = hopper["rcvar-trpo"]
    assert h.levels == (0.9999, 0.8, 0.6, 0.4, 0.2) and hopper["rmad-trpo"].levels == (0.0, 0.37, 0.5)
    assert hopper["trvo"].levels == (0.5,) and set(hopper) == {
        "ppo",
        "trpo",
        "rmad-ppo",
        "rmad-trpo",
        "rcvar-ppo",
        "rcvar-trpo",
        "trvo",
    }
    assert (h.config.total_steps, h.config.batch_size, h.config.log_std_init, h.config.trainable_std) == (
        12_000_000,
        8000,
        0.0,
        True,
    )  # variance 1, trainable
    assert (
        h.config.update.max_kl == 0.005
        and h.config.update.vf_iters == 10
        and h.config.env_kwargs == {"backend": "positional"}
    )
    trainer = Trainer(h.config)
    assert trainer.curriculum_tau(0.4) == pytest.approx(200 * 0.6) and trainer.n_envs == 16  # 16 x 500 steps
    walker = {g.algo: g for g in load_config("walker-brax").algorithms}
    w = walker["rmad-trpo"]
    assert (w.config.total_steps, w.config.batch_size, w.config.log_std_init, w.config.trainable_std) == (
        48_000_000,
        4000,
        -1.0,
        False,
    )  # fixed std, variance e^-2
    assert w.config.update.max_kl == 0.01 and walker["rcvar-ppo"].levels == (0.6,) and walker["trvo"].levels == (0.5,)
    quick = load_config("hopper-brax", "quick")
    assert quick.seeds == (0, 1) and {g.algo: g.levels for g in quick.algorithms} == {
        g.algo: g.levels for g in hopper.values()
    }  # every paper level, 2 seeds
    assert load_config("hopper-brax").evaluation.episodes == 50  # the paper's validation episodes
