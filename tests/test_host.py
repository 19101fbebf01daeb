"""Host (gymnasium) environments: the wrappers by hand, the host rollout's transitions,
the absorbing tail of a fall in statistics and advantages, the same update as the
JAX path, training end to end (CLI and `Agent`), the robots, and bad input."""

import json
import sys

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium import spaces

import rewardrisk
from rewardrisk import envs
from rewardrisk.cli import main
from rewardrisk.envs.host import HostEnv, noisy_robot
from rewardrisk.envs.wrappers import (
    AbsorbingTermination,
    ActionNoise,
    HopperReward,
    MujocoHopperReward,
    RewardNoise,
    TimeRemaining,
)
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation.episodes import occupancy_samples
from rewardrisk.evaluation.host import host_episodes
from rewardrisk.rl.host_rollout import HostRollout, init_obs_norm, normalise_obs, update_obs_norm
from rewardrisk.rl.rollout import Segment, rollout
from rewardrisk.training import TrainConfig, Trainer, train


class Recorder(gymnasium.Env):
    """Observation = [k, last action]; reward = 1 + k; terminates after `fall_at` steps
    (if given); records the actions it received."""

    def __init__(self, fall_at=None, action_dim=2):
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.fall_at, self.received, self.k = fall_at, [], 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.array([0.0, 0.0], np.float32), {}

    def step(self, action):
        self.received.append(np.array(action, np.float64))
        reward = 1.0 + self.k
        self.k += 1
        terminated = self.fall_at is not None and self.k >= self.fall_at
        return np.array([self.k, float(np.mean(action))], np.float32), reward, terminated, False, {}


# --- wrappers by hand ----------------------------------------------------------------------


def test_time_remaining_appends_the_feature_and_truncates_at_the_horizon():
    env = TimeRemaining(Recorder(), horizon=3)
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [0.0, 0.0, 1.0] and env.observation_space.shape == (3,)
    seen = [env.step(np.zeros(2)) for _ in range(3)]
    assert [o[-1] for o, *_ in seen] == pytest.approx([2 / 3, 1 / 3, 0.0])
    assert [s[3] for s in seen] == [False, False, True] and not any(s[2] for s in seen)
    # a termination at the horizon stays a termination, not a truncation
    env = TimeRemaining(Recorder(fall_at=2), horizon=2)
    env.reset(seed=0)
    env.step(np.zeros(2))
    _, _, terminated, truncated, _ = env.step(np.zeros(2))
    assert terminated and not truncated


def test_action_noise_has_variance_a_to_the_sixth():
    inner = Recorder()
    env = ActionNoise(inner)
    env.reset(seed=3)
    a = np.array([0.5, -0.9])
    env.step(a)
    z = np.random.default_rng([3, 1]).standard_normal(2)  # the wrapper's documented stream
    assert inner.received[0] == pytest.approx(np.clip(a + np.abs(a) ** 3 * z, -1, 1))
    env.step(np.zeros(2))
    assert inner.received[1].tolist() == [0.0, 0.0]  # no action, no noise
    draws = []
    for _ in range(4000):
        env.step(np.array([0.6, 0.6]))
        draws.append(inner.received[-1][0] - 0.6)
    assert np.std(draws) == pytest.approx(0.6**3, rel=0.05)  # fixed seed; tolerance 5 %


def test_reward_noise_is_plus_or_minus_x_with_x_capped_at_one_half():
    env = RewardNoise(Recorder())
    env.reset(seed=0)
    signs = []
    for k in range(400):
        a = np.array([0.8, -0.4])
        _, reward, *_ = env.step(a)
        x = min(0.5, 0.5 * np.mean(a**6))
        assert abs(reward - (1.0 + k)) == pytest.approx(x)
        signs.append(np.sign(reward - (1.0 + k)))
    assert abs(np.mean(signs)) < 0.15  # +-x with probability 1/2 (fixed seed)
    _, reward, *_ = env.step(np.array([3.0, 3.0]))  # beyond the bounds: the clipped action, x = 0.5
    assert abs(reward - 401.0) == pytest.approx(0.5)


def test_absorbing_termination_declares_its_reward():
    env = AbsorbingTermination(Recorder(fall_at=1), reward=-2.0)
    env.reset(seed=0)
    *_, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["absorbing_reward"] == -2.0
    assert TimeRemaining(env, 5).get_wrapper_attr("absorbing_reward") == -2.0


def test_hopper_reward_is_reweighted_from_its_own_components():
    envs.make("hopper")  # registers PyBullet's ids
    raw = gymnasium.make("HopperBulletEnv-v0")
    env = HopperReward(raw)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.uniform(-1, 1, 3)
        _, reward, terminated, *_ = env.step(a)
        alive, progress, electricity, at_limit, feet = raw.unwrapped.rewards
        speeds = raw.unwrapped.robot.joint_speeds
        work, stall = np.mean(np.abs(a * speeds)), np.mean(a**2)
        assert electricity == pytest.approx(-2.0 * work - 0.1 * stall)  # PyBullet's own term
        expected = 2 * alive + 1.5 * progress - 1.5 * work - 0.05 * stall + at_limit + feet
        assert reward == pytest.approx(max(0.5, expected))
        if terminated:
            break
    env.close()


def test_noisy_hopper_rewards_are_never_negative_and_a_fall_is_absorbing():
    hopper = envs.make("hopper")
    assert (hopper.horizon, hopper.gamma, hopper.absorbing_reward) == (500, 0.999, 0.0)
    assert hopper.observation_size == 15 + 1
    vec = hopper.vector_env(2)
    vec.reset(seed=0)
    rewards, falls = [], 0
    for _ in range(600):
        _, reward, terminated, _, _ = vec.step(np.random.default_rng(len(rewards)).uniform(-1, 1, (2, 3)))
        rewards.extend(reward)
        falls += int(terminated.sum())
    vec.close()
    assert min(rewards) >= 0.0 and falls > 0  # random actions fall


def test_mujoco_hopper_reweighting_and_walkers_build():
    raw = gymnasium.make("Hopper-v5")
    env = MujocoHopperReward(raw)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.array([0.3, -0.2, 0.1]))
    expected = 2 * info["reward_survive"] + 1.5 * info["reward_forward"] + 0.5 * info["reward_ctrl"]
    assert reward == pytest.approx(max(0.5, expected))
    for name, obs_size in (("walker", 22 + 1), ("walker-mujoco", 17 + 1), ("hopper-mujoco", 11 + 1)):
        env = envs.make(name)
        assert env.observation_size == obs_size and env.absorbing_termination and env.horizon == 500
    assert isinstance(noisy_robot(gymnasium.make("Hopper-v5")).unwrapped, type(raw.unwrapped))


# --- the host rollout ----------------------------------------------------------------------


def recorder_env(fall_at=None, horizon=4, absorbing=None):
    def make():
        env = Recorder(fall_at)
        return AbsorbingTermination(env, absorbing) if absorbing is not None else env

    return HostEnv(make, name="user:recorder", gamma=0.9, horizon=horizon)


def host_segment(env, trainer, state, n_envs, gamma, key, n_steps):
    """One segment of a fresh host rollout whose envs were reset with seed 0."""
    rollout = HostRollout(env, trainer.policy, n_envs, gamma)
    norm = rollout.open(0, rollout.init_state(None))
    try:
        return rollout.collect(norm, state.policy_params, state.critic_params, key, n_steps)[0]
    finally:
        rollout.close()


def test_host_rollout_records_time_returns_and_the_horizon_by_hand():
    env = recorder_env(horizon=3)
    trainer = Trainer(TrainConfig(env=env.name, algo="ppo", batch_size=14, n_envs=2), env=env)
    state = trainer.init(jax.random.PRNGKey(0))
    seg = host_segment(env, trainer, state, 2, 0.9, jax.random.PRNGKey(1), 7)
    t = seg.transitions
    assert np.asarray(t.time)[:, 0].tolist() == [0, 1, 2, 0, 1, 2, 0]
    assert np.asarray(t.reward)[:, 0].tolist() == [1, 2, 3, 1, 2, 3, 1]
    assert np.asarray(t.truncated)[:, 0].tolist() == [0, 0, 1, 0, 0, 1, 0] and not np.asarray(t.terminated).any()
    g = 1 + 0.9 * 2 + 0.81 * 3
    assert np.asarray(t.episode_return)[:, 1] == pytest.approx([0, 0, g, 0, 0, g, 0])
    assert np.asarray(t.obs)[:, 0, -1] == pytest.approx([1, 2 / 3, 1 / 3] * 2 + [1])  # time remaining
    assert not np.asarray(seg.cut).any()
    # the same policy values as the critic on the stored observations
    from rewardrisk.rl.networks import critic

    assert np.asarray(t.value) == pytest.approx(np.asarray(critic(state.critic_params, t.obs)), abs=1e-6)
    # actions and log-probabilities: the policy's sample under the keys `rollout` splits for each step
    step_keys = jax.random.split(jax.random.PRNGKey(1), 7)
    for i in range(7):
        dist = trainer.policy.distribution(state.policy_params, t.obs[i])
        action = trainer.policy.sample(jax.random.split(step_keys[i])[0], dist)
        np.testing.assert_allclose(np.asarray(t.action[i]), np.asarray(action), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(
            np.asarray(t.log_prob[i]), np.asarray(trainer.policy.log_prob(dist, action)), rtol=1e-5, atol=1e-6
        )


def test_a_fall_yields_the_analytic_tail_in_statistics_and_advantages():
    gamma, T, r_abs = 0.9, 6, 0.25
    env = recorder_env(fall_at=2, horizon=T, absorbing=r_abs)
    assert env.absorbing_termination and env.absorbing_reward == r_abs
    config = TrainConfig(env=env.name, algo="ppo", batch_size=4, n_envs=1, gae_lambda=1.0)
    trainer = Trainer(config, env=env)
    state = trainer.init(jax.random.PRNGKey(0))
    seg = host_segment(env, trainer, state, 1, gamma, jax.random.PRNGKey(1), 4)
    t = seg.transitions
    assert np.asarray(t.terminated)[:, 0].tolist() == [False, True, False, True]
    tail_steps = T - 1 - 1  # k_e = 1: steps 2..T-1 of the tail
    tail_mass = sum(gamma**j for j in range(2, T))
    r, w, tail_length = trainer.weighted_sample(t)
    assert np.asarray(tail_length)[:, 0].tolist() == [0, tail_steps, 0, tail_steps]
    # numpy reference: the occupancy distribution of two episodes (rewards 1, 2 then the tail)
    mass = np.array([1.0, gamma, 1.0, gamma, 0.0, tail_mass, 0.0, tail_mass])
    assert np.asarray(w) == pytest.approx(mass / mass.sum(), rel=1e-5)
    assert np.asarray(r)[[5, 7]] == pytest.approx([r_abs, r_abs])
    objective = trainer.objective(0.0, 0)
    adv, _, _ = trainer.advantages(objective, t, seg.last_value, r, w, tail_length)
    v = np.asarray(t.value)[:, 0, 0]
    v_tail = r_abs * (1 - gamma**tail_steps) / (1 - gamma)
    # lambda = 1: the terminating step's advantage is r + gamma V_tail - V; the step before adds its own delta
    assert float(adv[1, 0, 0]) == pytest.approx(2.0 + gamma * v_tail - v[1], rel=1e-5)
    assert float(adv[0, 0, 0]) == pytest.approx(1.0 + gamma * (2.0 + gamma * v_tail) - v[0], rel=1e-5)
    assert np.asarray(t.episode_return)[1, 0] == pytest.approx(1 + gamma * 2 + r_abs * tail_mass, rel=1e-6)


class ShortCut(Recorder):
    """Truncates on its own after 2 steps, before the horizon: a cut, not the horizon."""

    def step(self, action):
        obs, reward, terminated, _, info = super().step(action)
        return obs, reward, terminated, self.k >= 2, info


def test_an_envs_own_truncation_bootstraps_from_the_final_observation():
    env = HostEnv(ShortCut, name="user:cut", gamma=0.9, horizon=5)
    trainer = Trainer(TrainConfig(env=env.name, algo="ppo", batch_size=3, n_envs=1, gae_lambda=1.0), env=env)
    state = trainer.init(jax.random.PRNGKey(0))
    seg = host_segment(env, trainer, state, 1, 0.9, jax.random.PRNGKey(1), 3)
    t = seg.transitions
    assert np.asarray(seg.cut)[:, 0].tolist() == [False, True, False]
    assert not np.asarray(t.truncated).any()
    from rewardrisk.rl.networks import critic

    final_obs = np.array([[2.0, 0.0, 3 / 5]], np.float32)  # k = 2, time remaining (5 - 2) / 5
    final_obs[0, 1] = np.asarray(t.action)[1, 0].clip(-1, 1).mean()
    expected = np.asarray(critic(state.critic_params, final_obs))[0]
    assert np.asarray(seg.cut_value)[1, 0] == pytest.approx(expected, abs=1e-5)
    r, w, tail_length = trainer.weighted_sample(t)
    adv, _, _ = trainer.advantages(
        trainer.objective(0.0, 0), t, seg.last_value, r, w, tail_length, seg.cut, seg.cut_value
    )
    v = np.asarray(t.value)[:, 0, 0]
    assert float(adv[1, 0, 0]) == pytest.approx(2.0 + 0.9 * expected[0] - v[1], rel=1e-5)  # no carry past the cut


def test_observation_normalisation_statistics_by_hand():
    rng = np.random.default_rng(0)
    a, b = rng.normal(3.0, 2.0, (50, 2)), rng.normal(-1.0, 0.5, (30, 2))
    norm = update_obs_norm(update_obs_norm(init_obs_norm(2), a), b)
    both = np.concatenate([a, b])
    assert norm.mean == pytest.approx(both.mean(0), rel=1e-4)
    assert norm.var == pytest.approx(both.var(0), rel=1e-4)
    x = np.array([[100.0, 0.0]])
    assert normalise_obs(norm, x)[0, 0] == 10.0  # clipped
    assert normalise_obs(norm, x)[0, 1] == pytest.approx((0 - both.mean(0)[1]) / np.sqrt(both.var(0)[1]), rel=1e-4)


# --- the same update as the JAX path -------------------------------------------------------


class BanditTwin(gymnasium.Env):
    """The bandit's spaces on the host (one-step episodes, constant observation)."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 0.0, False, False, {}


@pytest.mark.parametrize("algo", ["rmad-ppo", "rcvar-trpo"])
def test_the_host_path_makes_the_same_update_on_the_same_batch(algo):
    level = {"rmad-ppo": 0.4, "rcvar-trpo": 0.5}[algo]
    base = dict(algo=algo, batch_size=64, n_envs=64, total_steps=640, gamma=0.9)
    jax_trainer = Trainer(TrainConfig(env="bandit", **base))
    twin = HostEnv(BanditTwin, name="user:bandit-twin", gamma=0.9, horizon=1)
    host_trainer = Trainer(TrainConfig(env=twin.name, **base), env=twin)
    assert jax_trainer.rollout.compiled and not host_trainer.rollout.compiled
    state = jax_trainer.init(jax.random.PRNGKey(0))
    trans, _, last_value = rollout(
        jax_trainer.env,
        jax_trainer.policy,
        state.policy_params,
        state.critic_params,
        state.env,
        jax.random.PRNGKey(1),
        1,
        0.9,
    )
    key = jax.random.PRNGKey(2)
    a, metrics_a = jax_trainer.update(state, Segment(trans, last_value), jnp.float32(level), key)
    host_state = host_trainer.init(jax.random.PRNGKey(0))
    b, metrics_b = host_trainer.update(host_state, Segment(trans, last_value), jnp.float32(level), key)
    for x, y in zip(
        jax.tree.leaves((a.policy_params, a.critic_params)), jax.tree.leaves((b.policy_params, b.critic_params))
    ):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    assert float(metrics_a["objective"]) == float(metrics_b["objective"])
    assert not np.array_equal(
        np.asarray(jax.tree.leaves(a.policy_params)[0]), np.asarray(jax.tree.leaves(state.policy_params)[0])
    )  # it did update


# --- training end to end -------------------------------------------------------------------


def run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    "env_id, algo, level",
    [
        ("gym:CartPole-v1", "rmad-ppo", "0.3"),
        pytest.param(
            "gym:Pendulum-v1", "rcvar-trpo", "0.5", marks=pytest.mark.slow
        ),  # TRPO's host update: by hand below
    ],
)
def test_cli_trains_gymnasium_ids_end_to_end(capsys, tmp_path, env_id, algo, level):
    flag = "--lam" if algo.startswith("rmad") else "--alpha"
    code, out, err = run(
        capsys,
        "train",
        "--env",
        env_id,
        "--algo",
        algo,
        flag,
        level,
        "--steps",
        "2000",
        "--batch-size",
        "1000",
        "--n-envs",
        "4",
        "--normalize-obs",
        "--eval-episodes",
        "3",
        "--out",
        str(tmp_path),
        "--json",
        "--no-progress",
    )
    assert code == 0, err
    (row,) = json.loads(out)
    assert row["level"] == float(level) and np.isfinite(row["objective"])
    assert 0.0 <= row["termination_rate"] <= 1.0
    if env_id == "gym:CartPole-v1":  # reward 1 a step until the pole falls, then the absorbing tail's 0
        J = row["J"]  # the mass of the 1s: a two-point distribution, whose RMAD is 2 J (1 - J)
        assert 0.0 < J < 1.0 and row["rmad"] == pytest.approx(2 * J * (1 - J), rel=1e-5)
        assert row["termination_rate"] == 1.0
    else:  # Pendulum's reward lies in [-16.3, 0] and its episodes run to the horizon
        assert -16.3 <= row["J"] <= 0.0 and row["termination_rate"] == 0.0 and row["episode_length"] == 200.0
    assert {p.name for p in (tmp_path / "policies").iterdir()} == {f"{algo}_level{float(level):g}_seed0.npz"}
    from rewardrisk.training import checkpoint

    *_, trained = checkpoint.load_policy(next((tmp_path / "policies").iterdir()))
    norm = trained.obs_norm
    assert norm is not None and norm.n_seen > 2000  # the statistics saw every observation


USER_MODULE = """
import gymnasium as gym
import numpy as np


class Coin(gym.Env):
    \"\"\"One step: action 0 pays 0.5 surely, action 1 pays 1 or 0 with probability 1/2.\"\"\"

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        reward = 0.5 if action == 0 else float(self.np_random.integers(0, 2))
        return np.zeros(1, np.float32), reward, True, False, {}


gym.register("RRUserCoin-v0", entry_point=Coin, max_episode_steps=1)
"""


def test_a_users_module_id_trains_from_the_cli(capsys, tmp_path, monkeypatch):
    """gymnasium's `MODULE:ID` form: the module, found in the working directory as with `python -m`,
    is imported first and registers ID; a module that is missing or fails is one line, exit 2."""
    (tmp_path / "rr_user_coin.py").write_text(USER_MODULE)
    (tmp_path / "rr_user_broken.py").write_text("raise ValueError('a bug of mine')\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    for name in ("rr_user_coin", "rr_user_broken"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    args = ["--algo", "rmad-ppo", "--lam", "0.3", "--steps", "400", "--eval-episodes", "20", "--json", "--no-progress"]
    code, out, err = run(capsys, "train", "--env", "gym:rr_user_coin:RRUserCoin-v0", *args, "--out", "o")
    assert code == 0, err
    (row,) = json.loads(out)
    assert row["level"] == 0.3 and (row["J"], row["rmad"]) == (0.5, 0.0)  # the sure 0.5: at lam 0.3 the coin is 0.35
    assert row["termination_rate"] == 1.0 and row["episode_length"] == 1.0
    assert json.loads((tmp_path / "o" / "evaluation.json").read_text())["config"]["env"] == (
        "gym:rr_user_coin:RRUserCoin-v0"
    )
    for env_id, message in (
        ("gym:rr_user_missing:X-v0", "error: gym:rr_user_missing:X-v0: cannot import 'rr_user_missing': No module"),
        ("gym:rr_user_broken:X-v0", "error: gym:rr_user_broken:X-v0: importing 'rr_user_broken' failed: ValueError"),
    ):
        code, out, err = run(capsys, "train", "--env", env_id, *args, "--out", "bad")
        assert code == 2 and err.startswith(message) and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "bad").exists()


def test_agent_learns_saves_and_loads_with_identical_actions(tmp_path):
    agent = rewardrisk.Agent(
        "rmad-ppo", "gym:Pendulum-v1", lam=0.5, seed=0, batch_size=400, n_envs=2, normalize_obs=True, learning_rate=1e-3
    )
    assert agent.config.update.learning_rate == 1e-3 and agent.config.normalize_obs
    agent.learn(800, progress=False)
    assert agent.num_timesteps == 800 and agent.obs_norm.n_seen > 800
    obs = np.random.default_rng(0).normal(size=(16, agent.env.observation_size))
    path = agent.save(tmp_path / "agent.npz")
    loaded = rewardrisk.Agent.load(path)
    assert loaded.config == agent.config  # the policy update's settings too
    assert np.array_equal(agent.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert np.array_equal(agent.predict(obs[0], deterministic=True)[0], loaded.predict(obs[0], deterministic=True)[0])
    assert np.all(np.abs(agent.predict(obs)[0]) <= 2.0)  # samples too, clipped to Pendulum's bounds
    evaluation = loaded.evaluate(episodes=3)
    assert {"J", "rmad", "rcvar", "objective", "objective_ci", "return_mean", "measures"} <= set(evaluation)
    assert evaluation["episodes"] == 3 and evaluation["termination_rate"] == 0.0  # Pendulum runs to its limit
    lam = 0.5
    assert evaluation["objective"] == pytest.approx(evaluation["J"] - lam * evaluation["rmad"], rel=1e-5)
    loaded.learn(400, progress=False)  # continues
    assert loaded.num_timesteps == 1200 and len(loaded.metrics["J"]) == 1


def test_agent_on_a_bundled_env_uses_the_compiled_path_and_a_users_env_needs_passing_back(tmp_path):
    agent = rewardrisk.Agent("ppo", "bandit", seed=0)
    assert agent.trainer.rollout.compiled and agent.config.batch_size == 400  # the paper's preset
    agent.learn(800, progress=False)
    action, state = agent.predict(np.ones(agent.env.observation_size))
    assert state is None and action.shape == (1,)
    user = rewardrisk.Agent("ppo", BanditTwin, horizon=1, batch_size=32, n_envs=4)
    user.learn(64, progress=False)
    user.save(tmp_path / "user.npz")
    alone = rewardrisk.Agent.load(tmp_path / "user.npz")  # a constructor has no spec: it predicts without it
    for obs in (np.zeros(1), np.zeros(2), np.zeros((3, 1))):  # the env's own, the policy's, a batch
        expected = user.predict(obs, deterministic=True)[0]
        np.testing.assert_array_equal(alone.predict(obs, deterministic=True)[0], expected)
    assert alone.env is None and alone.predict(np.zeros(1))[1] == 1  # the step count, as with its env
    for needs_env in (lambda: alone.learn(64, progress=False), lambda: alone.evaluate(episodes=2)):
        with pytest.raises(RewardRiskError, match=r"pass it to learn or evaluate: Agent.load\(path, env=...\)"):
            needs_env()
    back = rewardrisk.Agent.load(tmp_path / "user.npz", env=BanditTwin)
    assert np.array_equal(
        back.predict(np.zeros(2), deterministic=True)[0], user.predict(np.zeros(2), deterministic=True)[0]
    )


def test_what_an_env_prints_on_file_descriptor_1_while_it_resets_goes_to_stderr(capfd):
    """PyBullet's C code prints `argv[0]=` on fd 1 at its first reset: every env a HostEnv builds
    resets with fd 1 sent to stderr, so that `--json` stdout stays one document."""
    import os

    class Chatty(BanditTwin):
        def reset(self, *, seed=None, options=None):
            os.write(1, b"argv[0]=\n")  # as C code would, below Python's sys.stdout
            return super().reset(seed=seed, options=options)

    env = HostEnv(Chatty, name="chatty", horizon=1).make_env()
    capfd.readouterr()
    env.reset(seed=0)
    out, err = capfd.readouterr()
    assert out == "" and err == "argv[0]=\n"


@pytest.mark.slow  # PyBullet's Hopper, in two processes: half a minute
@pytest.mark.parametrize("vectorization", [[], ["--async-envs"]], ids=["sync", "async"])
def test_train_json_on_pybullet_is_one_document_on_stdout(tmp_path, vectorization):
    import subprocess

    args = ["train", "--env", "hopper", "--algo", "rmad-ppo", "--lam", "0.3", "--steps", "1000", "--batch-size", "500"]
    args += ["--n-envs", "2", "--eval-episodes", "1", "--json", "--no-progress", "--out", str(tmp_path), *vectorization]
    proc = subprocess.run([sys.executable, "-m", "rewardrisk", *args], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (row,) = json.loads(proc.stdout)
    assert row["level"] == 0.3 and "argv[0]=" in proc.stderr


def test_an_env_instance_is_taken_as_sb3_takes_it():
    """An instance that its spec rebuilds trains through copies (any n_envs, the instance untouched);
    one that cannot be copied is the run's one env, by default."""
    instance = gymnasium.make("CartPole-v1")
    agent = rewardrisk.Agent("rmad-ppo", instance, lam=0.3)
    by_id = rewardrisk.Agent("rmad-ppo", "gym:CartPole-v1", lam=0.3)
    assert not agent.env.single_instance and agent.trainer.n_envs == by_id.trainer.n_envs == 2
    copy = agent.env.make_env()
    assert copy.unwrapped is not instance.unwrapped and str(copy.env.env) == str(instance)  # inside our wrappers
    assert instance.reset(seed=0)[0].shape == (4,)  # still the user's, open

    class NoSpec(gymnasium.Env):  # gymnasium.make cannot rebuild it
        observation_space = spaces.Box(-1.0, 1.0, (2,))
        action_space = spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            return np.zeros(2, np.float32), {}

        def step(self, action):
            return np.zeros(2, np.float32), 1.0, True, False, {}

    one = rewardrisk.Agent("ppo", NoSpec(), horizon=5, batch_size=40)
    assert one.env.single_instance and one.trainer.n_envs == 1
    with pytest.raises(RewardRiskError, match="one instance: n_envs must be 1"):
        rewardrisk.Agent("ppo", NoSpec(), horizon=5, batch_size=40, n_envs=2).learn(40, progress=False)


def test_predict_takes_the_envs_own_observations_and_counts_their_steps():
    """SB3's predict(observation, state, episode_start, deterministic): the env's own observation,
    the time remaining appended from `state` (each env's step count) exactly as the TimeRemaining
    wrapper does over whole episodes, resets included; batches; the policy's own observation too."""
    agent = rewardrisk.Agent("ppo", "gym:CartPole-v1", seed=0)
    env, wrapped = gymnasium.make("CartPole-v1"), agent.env.make_env()
    obs, _ = env.reset(seed=1)
    seen, _ = wrapped.reset(seed=1)
    state, start, starts = None, True, 0
    for _ in range(120):  # episodes of a fresh policy end in 10 to 40 steps
        action, state = agent.predict(obs, state, episode_start=start, deterministic=True)
        assert action == agent.predict(seen, deterministic=True)[0] and state == wrapped.get_wrapper_attr("_time") + 1
        obs, _, terminated, truncated, _ = env.step(action)
        seen, *_ = wrapped.step(action)
        start = terminated or truncated
        if start:
            obs, _ = env.reset()
            seen, _ = wrapped.reset()
            starts += 1
    assert starts >= 2
    batch = np.random.default_rng(0).normal(size=(3, 4)).astype(np.float32)
    steps = np.array([0, 7, 499])
    actions, after = agent.predict(batch, steps, episode_start=[False, True, False], deterministic=True)
    assert after.tolist() == [1, 1, 500]
    remaining = np.float32([1.0, 1.0, 1 / 500])[:, None]
    assert np.array_equal(actions, agent.predict(np.hstack([batch, remaining]), deterministic=True)[0])
    with pytest.raises(RewardRiskError, match="observation has size 3; this env's has size 4 .the env's own. or 5"):
        agent.predict(np.zeros(3))

    frozen = rewardrisk.Agent("ppo", "gym:FrozenLake-v1", seed=0)  # Discrete(16) observations: one-hot
    one_hot = np.eye(16, dtype=np.float32)[5]
    action, state = frozen.predict(5, deterministic=True)
    assert state == 1 and action == frozen.predict(np.append(one_hot, 1.0), deterministic=True)[0]


def test_learn_calls_back_each_iteration_stops_when_told_and_logs_to_tensorboard(tmp_path):
    """A callback sees every iteration's numbers and stops training by returning False; TensorBoard
    gets each metric at each iteration's step count, in SB3's layout (<dir>/<algo>_<n>)."""
    agent = rewardrisk.Agent("ppo", "bandit", seed=0, tensorboard_log=tmp_path / "tb")
    seen = []
    agent.learn(total_timesteps=4000, callback=lambda m: seen.append(m) or len(seen) < 3, progress=False)
    assert [m["iteration"] for m in seen] == [1, 2, 3] and [m["num_timesteps"] for m in seen] == [400, 800, 1200]
    assert agent.num_timesteps == 1200 and len(agent.metrics["J"]) == 3
    assert [m["J"] for m in seen] == agent.metrics["J"].tolist()
    (run,) = (tmp_path / "tb").iterdir()
    assert run.name == "ppo_1"
    logged = {}
    for event in tensorboard_events(run):
        for value in event.summary.value:
            logged.setdefault(value.tag, []).append((event.step, value.simple_value))
    assert logged["train/J"] == [(400 * i, float(np.float32(j))) for i, j in enumerate(agent.metrics["J"], 1)]
    assert {"train/objective", "train/kl", "train/entropy", "train/value_loss"} <= set(logged)
    agent.learn(400, progress=False)  # a second call continues the same run's log
    assert len(list((tmp_path / "tb").iterdir())) == 1 and agent.num_timesteps == 1600
    with pytest.raises(RewardRiskError, match="not both"):
        agent.learn(400, total_timesteps=400)
    with pytest.raises(RewardRiskError, match="callback must be callable"):
        agent.learn(400, callback=3)


def tensorboard_events(directory):
    """Every event of the run's event files (TFRecord framing: length, its CRC, the data, its CRC)."""
    import struct

    from tensorboardX.proto import event_pb2

    for path in sorted(directory.iterdir()):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            event = event_pb2.Event()
            event.ParseFromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            yield event


def test_agent_bad_input():
    with pytest.raises(RewardRiskError, match="needs its risk level: lam"):
        rewardrisk.Agent("rmad-ppo", "bandit")
    with pytest.raises(RewardRiskError, match="takes alpha=, not lam="):
        rewardrisk.Agent("rcvar-ppo", "bandit", lam=0.5)
    with pytest.raises(RewardRiskError, match="unknown hyper-parameter 'lr'.*learning_rate"):
        rewardrisk.Agent("ppo", "bandit", lr=0.1)


def test_a_users_env_without_a_time_limit_is_an_infinite_horizon_task(tmp_path):
    """No TimeLimit and no horizon=: one warning says so; no time feature; the episode is cut at the
    first T with gamma^T < 1e-7 (its weights gamma^k, normalised, are (1 - gamma) gamma^k to float32),
    there and only there not bootstrapped; the agent saves, loads and acts on the env's own observations."""
    from rewardrisk.envs.host import InfiniteHorizonWarning, effective_horizon

    with pytest.warns(InfiniteHorizonWarning, match="no time limit: trained as an infinite-horizon task"):
        agent = rewardrisk.Agent("ppo", BanditTwin, batch_size=320, n_envs=2, gamma=0.9)
    env = agent.env
    T = env.horizon
    assert env.infinite_horizon and T == effective_horizon(0.9) == 153 and 0.9**T < 1e-7 <= 0.9 ** (T - 1)
    assert env.observation_size == 1 and not env.appends_time_remaining  # the env's own observation
    segment = host_segment(
        env, agent.trainer, agent.trainer.init(jax.random.PRNGKey(0)), 2, 0.9, jax.random.PRNGKey(1), 160
    )
    t = segment.transitions  # [steps, envs]
    time, truncated = np.asarray(t.time), np.asarray(t.truncated)
    assert time[0].tolist() == [0, 0] and time[T - 1].tolist() == [T - 1] * 2 and time[T].tolist() == [0, 0]
    assert np.argwhere(truncated).tolist() == [[T - 1, 0], [T - 1, 1]] and not np.asarray(segment.cut).any()
    agent.learn(640, progress=False)
    assert np.isfinite(agent.metrics["J"]).all()
    action, state = agent.predict(np.zeros(1), deterministic=True)
    assert state is None and action.shape == (1,)
    agent.save(tmp_path / "agent.npz")
    with pytest.warns(InfiniteHorizonWarning):
        back = rewardrisk.Agent.load(tmp_path / "agent.npz", env=BanditTwin)
    assert back.env.infinite_horizon and back.predict(np.zeros(1), deterministic=True)[0] == action
    with pytest.warns(InfiniteHorizonWarning):
        twin = HostEnv(BanditTwin, name="user:twin")  # gamma 0.99: cut at 1604 steps
    with pytest.raises(RewardRiskError, match="has no time limit and was built for gamma=0.99"):
        Trainer(TrainConfig(env="user:twin", algo="ppo", gamma=0.5), env=twin)
    finite = rewardrisk.Agent("ppo", BanditTwin, horizon=5)  # the finite-horizon convention, when asked
    assert not finite.env.infinite_horizon and finite.env.observation_size == 2


def test_host_evaluation_episodes_and_occupancy_samples():
    env = recorder_env(fall_at=2, horizon=5, absorbing=0.25)
    eps = host_episodes(env, lambda key, obs: np.zeros((obs.shape[0], 2)), 7, seed=0, n_envs=3)
    assert eps.rewards.shape == (7, 5) and eps.lengths.tolist() == [2] * 7 and eps.terminated.all()
    assert eps.rewards[0].tolist() == [1, 2, 0, 0, 0] and eps.tail_reward.tolist() == [0.25] * 7
    samples = occupancy_samples(env, eps, 0.9, 30_000, seed=0)
    # the occupancy distribution of one episode: rewards 1, 2, then three tail steps of 0.25
    mass = 0.9 ** np.arange(5)
    expected = {1.0: mass[0], 2.0: mass[1], 0.25: mass[2:].sum()}
    assert set(np.unique(samples)) == set(expected)
    for value, p in expected.items():  # 4 sd of a share of 30,000 independent draws: 0.011 at most
        assert np.mean(samples == value) == pytest.approx(p / mass.sum(), abs=0.011)


class MultiBinaryActions(BanditTwin):
    action_space = spaces.MultiBinary(3)


gymnasium.register("rewardrisk-test/MultiBinary-v0", entry_point=MultiBinaryActions, max_episode_steps=5)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "gym:NoSuchEnv-v0"], "unknown gymnasium id 'NoSuchEnv-v0'"),
        (["--env", "gym:rewardrisk-test/MultiBinary-v0"], "unsupported action space MultiBinary"),
        (["--env", "gym:Pendulum-v1", "--env-kwargs", "{bad"], "--env-kwargs must be a JSON object"),
        (["--env", "gym:Pendulum-v1", "--env-kwargs", "[1]"], "--env-kwargs must be a JSON object, got list"),
        (["--env", "gym:Pendulum-v1", "--env-kwargs", '{"nope": 1}'], "does not take these arguments"),
        (["--env", "gym:"], "needs an id"),
        (["--env", "bandit", "--normalize-obs"], "normalize_obs applies to gymnasium envs"),
    ],
)
def test_cli_bad_host_input_is_one_line_and_exit_2(capsys, tmp_path, args, message):
    code, out, err = run(capsys, "train", *args, "--algo", "ppo", "--steps", "100", "--out", str(tmp_path / "o"))
    assert code == 2 and message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_env_kwargs_reach_the_env():
    env = envs.make("gym:Pendulum-v1", max_episode_steps=50, g=5.0)
    assert env.horizon == 50
    assert env.make_env().unwrapped.g == 5.0
    with pytest.raises(RewardRiskError, match="exceeds its time limit"):
        HostEnv.from_id("CartPole-v1", horizon=600)


def test_host_training_resumes_from_its_checkpoint(tmp_path):
    config = TrainConfig(env="gym:CartPole-v1", algo="ppo", total_steps=1200, batch_size=200, n_envs=2)
    full = train(config, None, [0], progress=False, chunks=3)
    first = train(config.replace(total_steps=400), None, [0], progress=False, chunks=1, checkpoint_dir=tmp_path)
    assert first.metrics["J"].shape == (1, 2)
    # a checkpoint of another training is refused; the same one resumes and keeps its history
    with pytest.raises(RewardRiskError, match="another training"):
        train(config, None, [0], progress=False, chunks=3, checkpoint_dir=tmp_path)
    again = train(config.replace(total_steps=400), None, [0], progress=False, chunks=1, checkpoint_dir=tmp_path)
    assert np.array_equal(again.metrics["J"], first.metrics["J"])  # read back, not retrained
    assert full.metrics["J"].shape == (1, 6)


@pytest.mark.slow  # four processes that each start JAX and gymnasium
def test_a_host_env_sweep_runs_each_run_in_its_own_process_and_resumes(tmp_path):
    from rewardrisk.experiments.config import parse_config
    from rewardrisk.experiments.store import ResultsStore
    from rewardrisk.experiments.sweep import sweep, work_units

    raw = {
        "name": "cart",
        "env": "gym:CartPole-v1",
        "seeds": 2,
        "total_steps": 400,
        "train": {"batch_size": 200, "n_envs": 2},
        "evaluation": {"episodes": 2, "histogram_samples": 200, "bootstrap": 10},
        "algorithms": {"ppo": {}, "rmad-ppo": {"lam": [0.4]}},
    }
    config = parse_config(raw)
    store = ResultsStore(tmp_path)
    assert work_units(config, store) == [("ppo", 0), ("ppo", 1), ("rmad-ppo", 0), ("rmad-ppo", 1)]
    index = sweep(config, tmp_path, jobs=2, progress=False, echo=lambda line: None)
    assert (index.status == "done").all() and len(index) == 4
    # CartPole pays 1 a step until it falls, then its absorbing tail pays 0 (docs/math.md §1.2): J < 1
    assert ((index.J > 0) & (index.J < 1)).all() and (index.termination_rate == 1.0).all()
    assert work_units(config, store) == []  # nothing left: a rerun trains nothing
    policy = tmp_path / "runs" / "rmad-ppo" / "lam=0.4" / "seed=1" / "policy.npz"
    before = policy.stat().st_mtime_ns
    lines = []
    sweep(config, tmp_path, jobs=2, progress=False, echo=lines.append)
    assert policy.stat().st_mtime_ns == before and "4 of 4 runs finished" in lines[0]
    # the fall-rates figure: one bar per algorithm and level, the mean of its seeds' rates and lengths
    from rewardrisk.experiments import figures
    from rewardrisk.experiments.figures import families, grids, render, robots, training  # noqa: F401
    from rewardrisk.experiments.figures import policies as _policies  # noqa: F401

    assert "fall-rates" in figures.figures_for(store.env)
    fig = render.figure("fall-rates", store)[1]
    rates, lengths = (sorted(p.get_height() for p in ax.patches) for ax in fig.axes)
    assert rates == [1.0, 1.0] and "forward_velocity" not in index  # CartPole reports no velocity
    assert lengths == sorted(index.groupby("algo").episode_length.mean().tolist())


def test_bundled_robot_configs_carry_the_papers_settings():
    from rewardrisk.experiments.config import load_config

    hopper = {g.algo: g for g in load_config("hopper").algorithms}
    h = hopper["rcvar-trpo"]
    assert h.levels == (0.9999, 0.8, 0.6, 0.4, 0.2) and hopper["rmad-ppo"].levels == (0.0, 0.37, 0.5)
    assert (h.config.total_steps, h.config.batch_size, h.config.log_std_init, h.config.trainable_std) == (
        12_000_000,
        8000,
        0.0,
        True,
    )
    assert h.config.update.max_kl == 0.005 and h.config.update.vf_iters == 10 and h.config.curriculum_scale == 200.0
    walker = {g.algo: g for g in load_config("walker").algorithms}
    w = walker["rmad-trpo"]
    assert (w.config.total_steps, w.config.batch_size, w.config.log_std_init, w.config.trainable_std) == (
        48_000_000,
        4000,
        -1.0,
        False,
    )  # fixed std, variance e^-2
    assert w.config.update.max_kl == 0.01 and walker["rcvar-ppo"].levels == (0.6,) and walker["trvo"].levels == (0.5,)
    quick = {g.algo: g for g in load_config("hopper", "quick").algorithms}
    assert quick["rcvar-ppo"].levels == (0.2,) and quick["rmad-ppo"].levels == (0.5,)
    assert quick["ppo"].config.total_steps == 200_000
    assert Trainer(quick["rcvar-ppo"].config).curriculum_tau(0.2) == pytest.approx(200 * 0.8)
    for name in ("hopper-mujoco", "walker-mujoco"):
        assert load_config(name).env == name
