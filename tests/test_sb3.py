"""rewardrisk.sb3: SB3's PPO and sb3-contrib's TRPO on the transformed reward, with the real SB3.

The buffer's rewards are checked against R~ computed here by hand (numpy, docs/math.md §1 and §3)
from what the buffer itself recorded; the bandit run checks that the objective moves the policy.
"""

import types

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from rewardrisk.errors import RewardRiskError
from rewardrisk.risk.objectives import MeanRMAD, MeanVolatility, RCVaR
from rewardrisk.sb3 import RiskPPO, RiskTRPO

GAMMA = 0.9


@pytest.fixture(autouse=True)
def sb3_log_dir(tmp_path, monkeypatch):
    """SB3's logger makes a folder for every `learn` (SB3-<date> in the system's temp dir unless told)."""
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3-logs"))


torch.set_num_threads(1)  # tiny networks: threads only contend with the other test worker


class TimedEnv(gym.Env):
    """Observation: the time index k within the episode. Reward (a - 1)(k + 1) + k / 10 for the
    action a in {0, 1, 2}, and action 0 ends the episode, so a test can recompute every reward and
    termination from the buffer: episodes of random length, cut anywhere by a rollout's end."""

    observation_space = gym.spaces.Box(0.0, 50.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        reward = (int(action) - 1) * (self.k + 1) + self.k / 10
        self.k += 1
        return np.array([self.k], np.float32), float(reward), int(action) == 0, False, {}


class Recorder(BaseCallback):
    """At each rollout's end (advantages computed, the policy still the one that acted): copies of
    the buffer and the critic's value of the observation a truncated episode ends in."""

    def __init__(self, final_obs):
        super().__init__()
        self.final_obs, self.rollouts = final_obs, []

    def _on_step(self):
        return True

    def _on_rollout_end(self):
        buffer = self.model.rollout_buffer
        final_value = None
        if self.final_obs is not None:
            with torch.no_grad():
                final_value = float(self.model.policy.predict_values(torch.tensor([[self.final_obs]]))[0, 0])
        self.rollouts.append(
            {
                "obs": buffer.observations[..., 0].copy(),
                "actions": buffer.actions[..., 0].copy(),
                "rewards": buffer.rewards.copy(),
                "starts": buffer.episode_starts.copy(),
                "final_value": final_value,
            }
        )


def by_hand_mean_rmad(k, r, lam, tail_mass=()):
    """R~ = r - lam |r - J| + lam psi r, with J and psi = E[sign(r - J)] under w = gamma^k / sum gamma^k;
    each terminated episode adds a tail sample of reward 0 and mass `tail_mass` (docs/math.md §1.2).
    Returns R~ of r and R~(0)."""
    tail_mass = np.asarray(tail_mass, float)
    r_all = np.concatenate([r, np.zeros(tail_mass.size)])
    mass = np.concatenate([GAMMA**k, tail_mass])
    w = mass / mass.sum()
    J = np.sum(w * r_all)
    psi = np.sum(w * np.sign(r_all - J))
    transform = lambda x: x - lam * np.abs(x - J) + lam * psi * x  # noqa: E731
    return transform(r), transform(0.0)


def expected_buffer_rewards(rollout, horizon, limit):
    """By hand: R~ at the rollout's statistics (its tails included), plus gamma times the tail's value
    R~(0) (1 - gamma^L) / (1 - gamma), L = T - k - 1 (T infinite: 1 / (1 - gamma)) at a termination, plus
    SB3's gamma V(s_limit) where a time limit that is not the horizon truncated the episode."""
    k, a = rollout["obs"].astype(int), rollout["actions"].astype(int)
    raw = (a - 1) * (k + 1) + k / 10
    terminated = a == 0
    T = np.inf if horizon is None else horizon
    tail_length = np.where(terminated, T - k - 1, 0)
    tail_sum = (1 - GAMMA**tail_length) / (1 - GAMMA)  # sum_{j<L} gamma^j
    r_tilde, r_tilde_0 = by_hand_mean_rmad(
        k.reshape(-1), raw.reshape(-1), 0.4, (GAMMA ** (k + 1) * tail_sum)[terminated]
    )
    expected = r_tilde.reshape(raw.shape) + np.where(terminated, GAMMA * r_tilde_0 * tail_sum, 0.0)
    truncated = (k == (limit or 0) - 1) & ~terminated
    if limit is not None and horizon is None:  # a truncation that is not the horizon: SB3's bootstrap stays
        expected = expected + np.where(truncated, GAMMA * rollout["final_value"], 0.0)
    return expected, terminated, truncated


@pytest.mark.parametrize("algorithm", [RiskPPO, RiskTRPO])
def test_buffer_rewards_are_the_transform_of_the_rollout_with_occupancy_weights(algorithm):
    """3 envs x 7 steps, 3 rollouts (so episodes run across rollout boundaries): each reward in the
    buffer is R~ of the raw reward at the rollout's own statistics, the time index being the env's
    own count, and a termination (action 0) adds its absorbing tail of reward 0 to the statistics
    and its value to the step. Without a time limit the task is infinite-horizon; a time limit of
    4 is the horizon (nothing bootstrapped there) unless horizon='infinite' is given, when SB3's
    gamma V(s_4) stays."""
    for limit, horizon in ((None, "time-limit"), (4, "time-limit"), (4, "infinite")):
        env = make_vec_env(
            TimedEnv,
            n_envs=3,
            seed=5,
            wrapper_class=gym.wrappers.TimeLimit if limit else None,
            wrapper_kwargs={"max_episode_steps": limit} if limit else None,
        )
        kwargs = {"n_steps": 7, "gamma": GAMMA, "seed": 0, "device": "cpu", "horizon": horizon}
        kwargs |= (
            {"batch_size": 21, "n_epochs": 1} if algorithm is RiskPPO else {"batch_size": 21, "n_critic_updates": 1}
        )
        model = algorithm("MlpPolicy", env, objective=MeanRMAD(lam=0.4), **kwargs)
        T = limit if limit and horizon == "time-limit" else None
        assert model.task_horizon() == (T or np.inf)
        recorder = Recorder(final_obs=float(limit or 0))
        model.learn(3 * 21, callback=recorder)
        assert len(recorder.rollouts) == 3
        for rollout in recorder.rollouts:
            k = rollout["obs"].astype(int)
            assert (k[rollout["starts"] == 1] == 0).all()  # the clock restarts with every episode
            expected, terminated, truncated = expected_buffer_rewards(rollout, T, limit)
            assert terminated.any() and (not limit or ((k <= limit - 1).all() and truncated.any()))
            np.testing.assert_allclose(rollout["rewards"], expected, rtol=1e-5, atol=1e-5)
        assert k.max() >= 2 and len(np.unique(k)) >= 3  # episodes of several lengths were in the batch


def test_the_buffer_carries_the_jax_paths_statistics_and_tails():
    """The same rollout through the JAX path's own functions (Trainer.weighted_sample, the
    objective's statistics and transform, `tail_value`; docs/math.md §1.2): the buffer's rewards."""
    import jax.numpy as jnp

    from rewardrisk.rl.advantages import tail_value
    from rewardrisk.rl.rollout import Transition
    from rewardrisk.training import TrainConfig, Trainer

    env = make_vec_env(
        TimedEnv, n_envs=2, seed=3, wrapper_class=gym.wrappers.TimeLimit, wrapper_kwargs={"max_episode_steps": 5}
    )
    objective = MeanRMAD(lam=0.3)
    model = RiskPPO(
        "MlpPolicy", env, objective=objective, n_steps=12, batch_size=24, n_epochs=1, gamma=GAMMA, seed=1, device="cpu"
    )
    recorder = Recorder(final_obs=None)
    model.learn(24, callback=recorder)
    buffer = model.rollout_buffer
    assert buffer.terminated.any() and buffer.truncated.any()
    trainer = Trainer(TrainConfig(env="bandit", algo="rmad-ppo", gamma=GAMMA))
    trainer.env = types.SimpleNamespace(horizon=5, absorbing_termination=True)  # TimedEnv's task, T = 5
    zeros = jnp.zeros(buffer.times.shape)
    trans = Transition(
        obs=zeros,
        action=zeros,
        log_prob=zeros,
        reward=jnp.asarray(buffer.raw_rewards, jnp.float32),
        time=jnp.asarray(buffer.times),
        terminated=jnp.asarray(buffer.terminated),
        truncated=jnp.asarray(buffer.truncated),
        value=zeros[..., None],
        episode_return=zeros,
        tail_reward=zeros,
    )
    r, w, tail_length = trainer.weighted_sample(trans)
    stats = objective.stats(r, w)
    tails = tail_value(objective.channel_rewards(trans.tail_reward, stats), GAMMA, tail_length[..., None])
    expected = objective.channel_rewards(trans.reward, stats) + GAMMA * jnp.where(
        trans.terminated[..., None], tails, 0.0
    )
    np.testing.assert_allclose(recorder.rollouts[0]["rewards"], np.asarray(expected[..., 0]), rtol=1e-5, atol=1e-5)


def test_on_the_noisy_hopper_a_fall_carries_its_tail():
    """The paper's noisy PyBullet Hopper (horizon 500, a fall absorbing with reward 0): at each fall in
    the buffer the reward is R~(r) + gamma R~(0) (1 - gamma^L) / (1 - gamma), L = 500 - k - 1, with
    RCVaR's rho computed here from the occupancy sample, tails included. The env is what an SB3 user
    makes with one id: `rewardrisk train --env hopper`'s, wrappers and all."""
    from rewardrisk.envs.host import ROBOT_GAMMA

    env = make_vec_env("rewardrisk/NoisyHopperBullet-v0", n_envs=2, seed=0)
    gamma, alpha = ROBOT_GAMMA, 0.2
    model = RiskPPO(
        "MlpPolicy",
        env,
        objective=RCVaR(alpha=alpha),
        n_steps=128,
        batch_size=64,
        n_epochs=1,
        gamma=gamma,
        seed=0,
        device="cpu",
    )
    assert model.task_horizon() == 500 and model.absorbing_rewards().tolist() == [0.0, 0.0]
    recorder = Recorder(final_obs=None)
    model.learn(256, callback=recorder)
    buffer = model.rollout_buffer
    k, term, raw = buffer.times, buffer.terminated, buffer.raw_rewards
    assert term.any() and (raw >= 0).all()  # random actions fall within 128 steps; rewards are never negative
    tail_sum = np.where(term, (1 - gamma ** (500 - k - 1)) / (1 - gamma), 0.0)
    r_all = np.concatenate([raw.reshape(-1), np.zeros(int(term.sum()))])
    mass = np.concatenate([gamma ** k.reshape(-1), (gamma ** (k + 1) * tail_sum)[term]])
    order = np.argsort(r_all, kind="stable")
    cdf = np.cumsum(mass[order]) / mass.sum()
    rho = r_all[order][np.searchsorted(cdf, alpha * (1 - 1e-6))]  # the smallest r with P(R <= r) >= alpha
    transform = lambda x: rho - np.maximum(rho - x, 0.0) / alpha  # noqa: E731
    expected = transform(raw) + np.where(term, gamma * transform(0.0) * tail_sum, 0.0)
    np.testing.assert_allclose(recorder.rollouts[0]["rewards"], expected, rtol=1e-4, atol=1e-4)
    assert transform(0.0) == pytest.approx(rho * (1 - 1 / alpha))  # R~(0) = rho (1 - 1/alpha): -4 rho a step


BANDIT_STD = float(np.exp(-2.0))


def stochastic_optimum(objective, n=200_000):
    """The best mean mu of Normal(mu, e^-4) actions on the bandit, by Monte Carlo on a grid of 0.01
    with common random numbers (the optimum the JAX path reaches with the same std)."""
    import jax
    import jax.numpy as jnp

    from rewardrisk.envs.bandit import reward_moments

    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    za, zr = jax.random.normal(k1, (n,)), jax.random.normal(k2, (n,))
    mus = jnp.linspace(0.0, 1.0, 101)

    def value(mu):
        mean, std = reward_moments(jnp.clip(mu + BANDIT_STD * za, -1.0, 1.0))
        return objective.value(mean + std * zr, jnp.ones(n) / n)

    return float(mus[int(jnp.argmax(jax.lax.map(value, mus)))])


def bandit_model(algorithm, **kwargs):
    """PPO at the paper's bandit settings: batch 400, 10 epochs of 64, fixed std e^-2, mean bias 0.8."""
    env = gym.make("rewardrisk/Bandit-v0")
    model = algorithm(
        "MlpPolicy",
        env,
        n_steps=400,
        batch_size=64,
        n_epochs=10,
        gamma=0.99,
        seed=0,
        device="cpu",
        policy_kwargs={
            "log_std_init": -2.0,
            "net_arch": {"pi": [64, 64], "vf": [64, 64]},
            "activation_fn": torch.nn.Tanh,
        },
        **kwargs,
    )
    model.policy.log_std.requires_grad_(False)  # fixed, as docs/math.md §6
    with torch.no_grad():
        model.policy.action_net.bias.fill_(0.8)
    return model, env


def mean_action(model, env):
    obs, _ = env.reset(seed=0)
    return float(model.predict(obs, deterministic=True)[0][0])


@pytest.mark.slow  # a learning check of SB3 training, most of a minute
def test_risk_ppo_reaches_the_bandits_risk_averse_optimum_where_plain_ppo_does_not(tmp_path):
    """The bandit's mean reward 1 - |a| is best at a = 0, its spread grows with 1 - |a|. From a mean
    action of 0.8, Mean-RMAD lam 1.2 ends within 0.1 of its optimum mu* = 0.58 (for the fixed std
    e^-2) after 24k steps, where the same PPO on the raw reward heads for a = 0. Saved and loaded,
    the model keeps its objective and goes on training on R~."""
    from stable_baselines3 import PPO

    import rewardrisk.envs  # noqa: F401  (registers rewardrisk/Bandit-v0)

    objective = MeanRMAD(lam=1.2)
    target = stochastic_optimum(objective)
    assert target == pytest.approx(0.58, abs=0.011)  # docs/acceptance.md's 400k-sample figure
    risk, env = bandit_model(RiskPPO, objective=objective)
    risk.learn(12_000)
    assert abs(mean_action(risk, env) - target) < 0.1
    plain, env = bandit_model(PPO)
    plain.learn(12_000)
    assert abs(mean_action(plain, env)) < 0.2  # 0.15 at 12k steps, on its way to 0

    risk.save(tmp_path / "risk.zip")
    loaded = RiskPPO.load(tmp_path / "risk.zip", env=env, device="cpu")
    assert isinstance(loaded.objective, MeanRMAD) and float(loaded.objective.lam) == 1.2
    assert mean_action(loaded, env) == mean_action(risk, env)
    recorder = Recorder(final_obs=None)
    loaded.learn(400, callback=recorder, reset_num_timesteps=False)
    (rollout,) = recorder.rollouts
    assert not np.allclose(rollout["rewards"], loaded.rollout_buffer.raw_rewards)  # still R~, not r
    np.testing.assert_allclose(
        rollout["rewards"][:, 0],
        by_hand_mean_rmad(np.zeros(400), loaded.rollout_buffer.raw_rewards[:, 0], 1.2)[0],
        rtol=1e-5,
        atol=1e-5,
    )


def test_logger_records_the_measures_and_the_curriculum_moves_alpha():
    env = make_vec_env(TimedEnv, n_envs=2, seed=1)
    model = RiskTRPO(
        "MlpPolicy",
        env,
        objective=RCVaR(alpha=0.2),
        curriculum_tau=1.0,
        n_steps=16,
        batch_size=32,
        n_critic_updates=1,
        gamma=GAMMA,
        seed=0,
        device="cpu",
    )
    seen = []

    class Peek(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            seen.append(dict(self.model.logger.name_to_value))

    model.learn(3 * 32, callback=Peek())
    assert [round(s["risk/alpha"], 6) for s in seen] == [1.0, round(0.5 * 0.8 + 0.2, 6), round(0.25 * 0.8 + 0.2, 6)]
    assert all({"risk/J", "risk/rmad", "risk/rcvar", "risk/objective", "risk/target_objective"} <= set(s) for s in seen)
    assert all(s["risk/rcvar"] <= s["risk/J"] + 1e-6 for s in seen)  # RCVaR of a sample never exceeds its mean
    # the objective at the curriculum's alpha (RCVaR at alpha_k = rcvar), and at the target 0.2: lower
    assert all(s["risk/objective"] == pytest.approx(s["risk/rcvar"], abs=1e-6) for s in seen)
    assert seen[0]["risk/target_objective"] < seen[0]["risk/objective"] - 1e-3


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({}, r"^objective is required: a rewardrisk objective, e\.g\. MeanRMAD\(lam=0\.5\) or RCVaR\(alpha=0\.2\)$"),
        ({"objective": "rmad"}, "^objective must be a rewardrisk.risk.objectives objective, got str$"),
        (
            {"objective": MeanRMAD(lam=0.5, two_channels=True)},
            r"^SB3's algorithms learn one value; this objective has 2 advantage channels \(two_channels=False",
        ),
        (
            {"objective": MeanVolatility(beta=1.0), "curriculum_tau": 5.0},
            "^curriculum_tau applies to RCVaR, not MeanVolatility$",
        ),
        ({"objective": RCVaR(alpha=0.5), "curriculum_tau": 0.0}, "^curriculum_tau must be > 0, got 0.0$"),
        ({"objective": MeanRMAD(lam=0.5), "metric_alpha": 0.0}, r"metric_alpha must lie in \(0, 1\]"),
    ],
)
def test_bad_arguments_are_refused_by_name(kwargs, message):
    with pytest.raises(RewardRiskError, match=message):
        RiskPPO("MlpPolicy", make_vec_env(TimedEnv, n_envs=1), device="cpu", **kwargs)


def test_importing_the_adapter_registers_the_bundled_ids():
    """SB3's habit: import the algorithm, then `gym.make` the env by its id (a fresh interpreter)."""
    from test_envs import in_fresh_interpreter

    code = (
        "from rewardrisk.sb3 import RiskPPO; import gymnasium; "
        "env = gymnasium.make('rewardrisk/Bandit-v0'); print(env.spec.max_episode_steps)"
    )
    assert in_fresh_interpreter(code) == "1"  # the bandit's horizon


# --- the adapter's parts by hand -------------------------------------------------------------------


@pytest.mark.parametrize("horizon", [0, -3, 2.5, True, "500", None])
def test_a_horizon_is_an_integer_or_one_of_the_two_words(horizon):
    message = (
        rf"^horizon must be an integer >= 1, 'time-limit' \(the env's time limit\) or 'infinite', got {horizon!r}$"
    )
    with pytest.raises(RewardRiskError, match=message):
        RiskPPO("MlpPolicy", make_vec_env(TimedEnv, n_envs=1), objective=MeanRMAD(lam=0.1), horizon=horizon)


def test_a_horizon_of_one_step_is_taken_and_a_model_saves_and_loads_with_its_objective(tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    from rewardrisk.sb3 import StepClock, _clock_of

    model = RiskPPO("MlpPolicy", make_vec_env(TimedEnv, n_envs=1), objective=RCVaR(alpha=0.3), horizon=1, device="cpu")
    assert model.task_horizon() == 1.0
    model.save(tmp_path / "m.zip")
    loaded = RiskPPO.load(tmp_path / "m.zip", env=make_vec_env(TimedEnv, n_envs=1), device="cpu")
    assert isinstance(loaded.objective, RCVaR) and float(loaded.objective.alpha) == pytest.approx(0.3)
    assert loaded.horizon == 1 and loaded.rollout_buffer.clock is _clock_of(loaded.env)
    inner = StepClock(make_vec_env(TimedEnv, n_envs=1))
    assert _clock_of(VecNormalize(inner)) is inner and _clock_of(make_vec_env(TimedEnv, n_envs=1)) is None


def test_the_task_horizon_absorbing_rewards_and_the_buffer_class_come_from_the_envs():
    from rewardrisk.envs.wrappers import AbsorbingTermination

    def model(env, **kwargs):
        return RiskPPO("MlpPolicy", env, objective=MeanRMAD(lam=0.1), n_steps=8, batch_size=8, device="cpu", **kwargs)

    limited = lambda n: gym.wrappers.TimeLimit(TimedEnv(), max_episode_steps=n)  # noqa: E731
    assert model(make_vec_env(TimedEnv, n_envs=1), horizon=7).task_horizon() == 7.0
    assert model(make_vec_env(TimedEnv, n_envs=1), horizon=np.int64(3)).task_horizon() == 3.0
    assert model(make_vec_env(lambda: limited(6), n_envs=2), horizon="infinite").task_horizon() == np.inf
    assert model(make_vec_env(lambda: limited(6), n_envs=2)).task_horizon() == 6.0
    assert model(make_vec_env(lambda: limited(5), n_envs=1)).task_horizon() == 5.0
    from stable_baselines3.common.vec_env import DummyVecEnv

    two = model(DummyVecEnv([lambda: limited(6), lambda: limited(9)]))
    with pytest.raises(RewardRiskError, match=r"^the envs have different time limits \[6, 9\]; give horizon=T$"):
        two.task_horizon()
    assert model(make_vec_env(TimedEnv, n_envs=2)).absorbing_rewards().tolist() == [0.0, 0.0]
    paying = model(make_vec_env(lambda: AbsorbingTermination(TimedEnv(), reward=-0.5), n_envs=2))
    assert paying.absorbing_rewards().tolist() == [-0.5, -0.5]
    with pytest.raises(
        RewardRiskError, match="^rollout_buffer_class is RiskRolloutBuffer here; it carries the transformed reward$"
    ):
        model(make_vec_env(TimedEnv, n_envs=1), rollout_buffer_class=object)
    from rewardrisk.sb3 import RiskRolloutBuffer, StepClock

    plain = model(make_vec_env(TimedEnv, n_envs=1), rollout_buffer_class=RiskRolloutBuffer)
    assert isinstance(plain.rollout_buffer, RiskRolloutBuffer) and isinstance(plain.env, StepClock)
    assert plain.rollout_buffer.clock is plain.env
    other = make_vec_env(TimedEnv, n_envs=1)
    plain._last_obs = np.zeros((1, 1), np.float32)
    plain.set_env(other)  # a new env: the buffer's clock is the new env's, and the next learn resets it
    assert plain._last_obs is None
    assert plain.rollout_buffer.clock is plain.env and plain.env.venv is not None and plain.env is not other


def test_the_step_clock_counts_each_envs_time_and_keeps_the_last_step():
    from rewardrisk.sb3 import StepClock

    venv = make_vec_env(lambda: gym.wrappers.TimeLimit(TimedEnv(), max_episode_steps=3), n_envs=2)
    clock = StepClock(venv)
    for name, dtype in (
        ("time", np.int64),
        ("last_time", np.int64),
        ("last_rewards", np.float64),
        ("last_terminated", bool),
        ("last_truncated", bool),
    ):
        assert getattr(clock, name).dtype == dtype and getattr(clock, name).tolist() == [0, 0], name
    clock.reset()
    seen = []
    for actions in ([1, 1], [2, 0], [1, 2], [1, 1]):  # env 1 terminates at its 2nd step; env 0 is cut at 3
        _, rewards, dones, _ = clock.step(np.array(actions))
        last = (clock.last_time, np.round(clock.last_rewards, 5), clock.last_terminated, clock.last_truncated)
        seen.append(tuple(x.tolist() for x in (*last, clock.time)))
        assert np.asarray(rewards).tolist() == clock.last_rewards.tolist()
    assert clock.last_rewards.dtype == np.float64 and clock.last_time.dtype == np.int64
    assert seen == [
        ([0, 0], [0.0, 0.0], [False, False], [False, False], [1, 1]),
        ([1, 1], [2.1, -1.9], [False, True], [False, False], [2, 0]),
        ([2, 0], [0.2, 1.0], [False, False], [True, False], [0, 1]),
        ([0, 1], [0.0, 0.1], [False, False], [False, False], [1, 2]),
    ]
    clock.reset()
    assert clock.time.tolist() == [0, 0]


def test_an_episode_past_the_horizon_is_refused_by_name():
    env = make_vec_env(TimedEnv, n_envs=1, seed=0)
    model = RiskPPO(
        "MlpPolicy", env, objective=MeanRMAD(lam=0.1), n_steps=16, batch_size=16, device="cpu", horizon=2, seed=0
    )
    with pytest.raises(
        RewardRiskError,
        match=r"^an episode ran past the horizon 2: end it there \(gymnasium's TimeLimit\), or give horizon='infinite'",
    ):
        for _ in range(20):  # until a rollout has an episode of 3 or more steps
            model.learn(16, reset_num_timesteps=False)


def test_the_buffer_keeps_integer_times_and_the_horizon_check_starts_at_t():
    env = make_vec_env(TimedEnv, n_envs=1, seed=0)
    model = RiskPPO("MlpPolicy", env, objective=MeanRMAD(lam=0.1), n_steps=4, batch_size=4, device="cpu", horizon=3)
    buffer = model.rollout_buffer
    assert buffer.times.dtype == np.int64 and buffer.raw_rewards.dtype == np.float64
    assert buffer.terminated.dtype == bool and buffer.truncated.dtype == bool
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    buffer.times[:, 0] = [0, 1, 2, 0]  # the last step of a 3-step task: fine
    model._transform_rewards(buffer)
    assert buffer.rewards.dtype == np.float32  # SB3's own dtype kept
    buffer.times[:, 0] = [0, 1, 2, 3]  # k = T: one step past it
    with pytest.raises(RewardRiskError, match="ran past the horizon 3"):
        model._transform_rewards(buffer)


GAMMA_SB3 = 0.99  # SB3's default gamma


def test_the_transform_adds_sb3s_bootstrap_before_the_horizon_and_the_absorbing_rewards_tail():
    from stable_baselines3.common.logger import Logger

    from rewardrisk.envs.wrappers import AbsorbingTermination

    def transformed(absorbing, truncate_at=None, bootstrap=0.0):
        env = make_vec_env(lambda: AbsorbingTermination(TimedEnv(), reward=absorbing), n_envs=1)
        model = RiskPPO("MlpPolicy", env, objective=MeanRMAD(lam=0.2), n_steps=4, batch_size=4, device="cpu", horizon=3)
        model.set_logger(Logger(folder=None, output_formats=[]))
        buffer = model.rollout_buffer
        buffer.times[:, 0] = [0, 1, 0, 1]
        buffer.raw_rewards[:, 0] = [1.0, -1.0, 0.5, 2.0]
        buffer.terminated[:, 0] = [False, True, False, False]  # the first episode falls at k = 1
        buffer.rewards[:] = buffer.raw_rewards
        if truncate_at is not None:  # an env's own cut at k = truncate_at, below T - 1: SB3 bootstrapped it
            buffer.truncated[truncate_at, 0] = True
            buffer.rewards[truncate_at, 0] += bootstrap
        model._transform_rewards(buffer)
        return buffer.rewards[:, 0].astype(np.float64), dict(model.logger.name_to_value)

    (plain, _), (paying, logged) = transformed(0.0), transformed(-0.5)
    assert paying[1] != pytest.approx(plain[1], abs=1e-3)  # the fall's tail pays the absorbing reward
    # what the logger got for the paying env: the tail is a sample at -0.5
    mass = np.array([1.0, GAMMA_SB3, 1.0, GAMMA_SB3, GAMMA_SB3**2])  # k = 0, 1, 0, 1 and the tail (1 step)
    r = np.array([1.0, -1.0, 0.5, 2.0, -0.5])
    w = mass / mass.sum()
    j = np.sum(w * r)
    rmad = np.sum(w * np.abs(r - j))
    assert logged["risk/J"] == pytest.approx(j, rel=1e-5) and logged["risk/rmad"] == pytest.approx(rmad, rel=1e-5)
    assert logged["risk/objective"] == pytest.approx(j - 0.2 * rmad, rel=1e-5)
    assert logged["risk/target_objective"] == logged["risk/objective"]  # no curriculum
    cut, _ = transformed(0.0, truncate_at=3, bootstrap=0.7)  # k + 1 = 2 < T = 3: bootstrapped
    assert cut[3] - plain[3] == pytest.approx(0.7, abs=1e-5)


def test_a_gymnasium_env_is_wrapped_in_a_monitor_then_the_clock():
    from stable_baselines3.common.monitor import Monitor

    from rewardrisk.sb3 import StepClock

    model = RiskPPO("MlpPolicy", TimedEnv(), objective=MeanRMAD(lam=0.1), n_steps=8, batch_size=8, device="cpu")
    assert isinstance(model.env, StepClock) and isinstance(model.env.venv.envs[0], Monitor)
    clocked = StepClock(make_vec_env(TimedEnv, n_envs=1))
    again = RiskPPO("MlpPolicy", clocked, objective=MeanRMAD(lam=0.1), n_steps=8, batch_size=8, device="cpu")
    assert again.env is clocked  # an env that has its clock keeps it
