"""The one trained-runs path: a trained policy every layer plays (`rl.trained`), one evaluation
with one set of defaults (`evaluation.evaluate`), one `Trainer` per group, and `Agent.load`
without its env."""

import dataclasses
import json

import gymnasium
import jax
import numpy as np
import pytest
from gymnasium import spaces

import rewardrisk
from rewardrisk import envs
from rewardrisk.envs.base import Box, Discrete, time_remaining
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation import EVALUATION_ALPHAS, EvaluationSettings
from rewardrisk.experiments.runs import train_and_evaluate
from rewardrisk.rl.host_rollout import ObsNorm
from rewardrisk.rl.networks import CategoricalPolicy, GaussianPolicy
from rewardrisk.rl.trained import TrainedPolicy, actor
from rewardrisk.training import trainer as trainer_module
from rewardrisk.training.engines import run_groups

# --- the trained policy, by hand ---------------------------------------------------------------


def _gaussian(mean_bias: float, bounds=(-1.0, 1.0), horizon=None, obs_norm=None, raw_space=None, size=3):
    network = GaussianPolicy(1, -2.0, False, mean_bias)
    params = network.init(jax.random.PRNGKey(0), size)
    params["mlp"][-1]["w"] = np.zeros_like(params["mlp"][-1]["w"])  # the last layer's weights 0: the mean is the bias
    space = Box(bounds[0], bounds[1], (1,))
    return TrainedPolicy(network, params, space, size, horizon, obs_norm, raw_space)


def test_act_clips_to_the_bounds_and_appends_the_time_remaining():
    trained = _gaussian(mean_bias=5.0, horizon=4)  # the mean lies outside [-1, 1]
    key = jax.random.PRNGKey(1)
    action, steps = trained.act(np.zeros(2), key=key)  # the env's own observation: size 2 of 3
    assert action.dtype == np.float32 and action.tolist() == [1.0] and steps == 1
    actions, steps = trained.act(np.zeros((3, 2)), [0, 2, 3], episode_start=[False, False, True], key=key)
    assert actions.shape == (3, 1) and steps.tolist() == [1, 3, 1]  # the reset env starts again at 0
    obs, counts = trained.with_time_remaining(np.zeros((3, 2), np.float32), [0, 2, 3], [False, True, False])
    np.testing.assert_array_equal(obs[:, -1], np.float32([1.0, 1.0, 0.25]))  # (T - k) / T, k = 0, 0, 3
    assert counts.tolist() == [1, 1, 4]
    full, same = trained.act(np.zeros(3), 7, key=key)  # as the policy sees it: nothing appended, state kept
    assert full.tolist() == [1.0] and same == 7
    with pytest.raises(RewardRiskError, match=r"observation has size 4; this env's has size 2 \(the env's own\)"):
        trained.act(np.zeros(4), key=key)
    with pytest.raises(RewardRiskError, match="state must hold step counts >= 0"):
        trained.act(np.zeros(2), -1, key=key)
    with pytest.raises(RewardRiskError, match=r"one observation or a batch \[N, obs\]"):
        trained.act(np.zeros((1, 1, 2)), key=key)
    assert time_remaining(3, 4) == 0.25


def test_act_normalises_with_the_trained_statistics_and_samples_with_its_key():
    norm = ObsNorm(np.full(3, 2.0), np.full(3, 4.0), np.asarray(10.0))
    network = GaussianPolicy(1, 0.0, False, 0.0)
    params = network.init(jax.random.PRNGKey(3), 3)
    trained = TrainedPolicy(network, params, Box(-10.0, 10.0, (1,)), 3, None, norm)
    obs = np.array([[4.0, 0.0, 2.0]], np.float32)
    scaled = (obs - 2.0) / np.sqrt(4.0 + 1e-8)
    expected = np.asarray(actor(network, params, True)(None, scaled.astype(np.float32)))
    np.testing.assert_allclose(trained.act(obs, key=jax.random.PRNGKey(0))[0], expected, rtol=1e-6)
    a = trained.act(obs, key=jax.random.PRNGKey(4), deterministic=False)[0]
    b = trained.act(obs, key=jax.random.PRNGKey(4), deterministic=False)[0]
    c = trained.act(obs, key=jax.random.PRNGKey(5), deterministic=False)[0]
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    np.testing.assert_allclose(trained.batch_actor(True)(None, obs), expected, rtol=1e-6)  # the host evaluation's


def test_a_discrete_policy_acts_with_integers_on_one_hot_observations():
    network = CategoricalPolicy(3)
    params = network.init(jax.random.PRNGKey(0), 5)
    raw = spaces.Discrete(4)
    trained = TrainedPolicy(network, params, Discrete(3), 5, 10, None, raw)  # one-hot of 4, then the time
    action, steps = trained.act(2, key=jax.random.PRNGKey(0))
    assert isinstance(action, np.integer) and action.dtype == np.int64 and steps == 1
    one_hot = np.array([[0.0, 0.0, 1.0, 0.0, 1.0]], np.float32)
    expected = int(np.asarray(actor(network, params, True)(None, one_hot))[0])
    assert int(action) == expected
    batch, steps = trained.act([2, 0], [0, 5], key=jax.random.PRNGKey(0))  # a batch of the env's own
    assert batch.shape == (2,) and steps.tolist() == [1, 6]
    assert trained.flattened(one_hot[:, :4])[0].shape == (1, 4)  # flat already: kept


def test_what_a_policy_sees_of_its_env_is_kept_as_data():
    trained = _gaussian(0.5, bounds=((-2.0,), (3.0,)), horizon=7)
    described = json.loads(json.dumps(trained.describe()))
    assert described == {
        "actions": {"low": [-2.0], "high": [3.0], "shape": [1]},
        "observation_size": 3,
        "horizon": 7,
        "discrete_observations": None,
        "flattened": False,
    }
    assert TrainedPolicy.interface(described) == {
        "action_space": Box((-2.0,), (3.0,), (1,)),
        "observation_size": 3,
        "horizon": 7,
        "raw_space": None,
    }
    scalar = TrainedPolicy.interface(_gaussian(0.0).describe())
    assert scalar["action_space"] == Box(-1.0, 1.0, (1,)) and scalar["horizon"] is None
    discrete = TrainedPolicy(CategoricalPolicy(2), None, Discrete(2), 5, 10, None, spaces.Discrete(4))
    assert TrainedPolicy.interface(discrete.describe())["raw_space"] == spaces.Discrete(4)
    assert TrainedPolicy.interface(discrete.describe())["action_space"] == Discrete(2)
    boxed = TrainedPolicy(CategoricalPolicy(2), None, Discrete(2), 5, None, None, spaces.Box(0, 1, (2, 2)))
    with pytest.raises(RewardRiskError, match="only its env can flatten"):
        TrainedPolicy.interface(boxed.describe())


def test_stacked_runs_come_apart_run_by_run():
    network = GaussianPolicy(1)
    params = jax.vmap(lambda k: network.init(k, 2))(jax.random.split(jax.random.PRNGKey(0), 3))
    norms = ObsNorm(np.arange(6.0).reshape(3, 2), np.ones((3, 2)), np.array([1.0, 2.0, 3.0]))
    stacked = TrainedPolicy(network, params, Box(-1.0, 1.0, (1,)), 2, None, norms)
    assert stacked.n_runs == 3
    second = stacked.run(1)
    assert isinstance(second.obs_norm, ObsNorm) and second.obs_norm.mean.tolist() == [2.0, 3.0]
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b[1]), second.params, params)
    assert stacked.run(2).obs_norm.n_seen == 3.0


def test_a_trained_policy_of_an_env_sees_what_the_env_shows():
    bandit = envs.make("bandit")
    of_jax = TrainedPolicy.of(bandit, GaussianPolicy(1), None)
    assert of_jax.horizon is None and of_jax.raw_space is None and of_jax.observation_size == bandit.observation_size
    cartpole = envs.make("gym:CartPole-v1")
    of_host = TrainedPolicy.of(cartpole, CategoricalPolicy(2), None)
    assert of_host.horizon == 500 and of_host.raw_space is None and of_host.action_space == Discrete(2)
    frozen = envs.make("gym:FrozenLake-v1")
    assert TrainedPolicy.of(frozen, CategoricalPolicy(4), None).raw_space == spaces.Discrete(16)


# --- one evaluation, one set of defaults ---------------------------------------------------------


def test_evaluation_settings_have_one_set_of_defaults_and_clear_errors():
    settings = EvaluationSettings()
    assert settings.alphas == EVALUATION_ALPHAS and len(EVALUATION_ALPHAS) == 11 and settings.bootstrap == 200
    assert settings.seed == 12345 and settings.deterministic and settings.histogram_samples == 20_000
    assert settings.episodes_for(envs.make("bandit")) == 2000  # the env's, unless given
    assert settings.episodes_for(envs.make("gym:CartPole-v1")) == 20
    assert EvaluationSettings(episodes=7).episodes_for(envs.make("bandit")) == 7
    assert EvaluationSettings(alphas=[0.5, 1]).alphas == (0.5, 1.0)
    for bad, message in (
        (dict(episodes=0), r"evaluation.episodes must be an integer >= 1, got 0"),
        (dict(bootstrap=-1), r"evaluation.bootstrap must be an integer >= 0, got -1"),
        (dict(histogram_samples=True), r"evaluation.histogram_samples must be an integer >= 1, got True"),
        (dict(alphas=(0.0,)), r"evaluation.alphas must be values in \(0, 1\], got \[0.0\]"),
        (dict(alphas=()), r"evaluation.alphas must be values in \(0, 1\]"),
        (dict(seed=1.5), r"evaluation.seed must be an integer, got 1.5"),
        (dict(deterministic=1), r"evaluation.deterministic must be true or false, got 1"),
    ):
        with pytest.raises(RewardRiskError, match=message):
            EvaluationSettings(**bad).validate()
    with pytest.raises(RewardRiskError, match=r"^--eval-episodes must be an integer >= 1, got 0$"):
        EvaluationSettings(episodes=0).validate("--eval-episodes")


def test_which_runs_train_together_is_decided_once():
    assert [g.tolist() for g in run_groups(True, 3)] == [[0, 1, 2]]
    assert [g.tolist() for g in run_groups(False, 3)] == [[0], [1], [2]]


def test_train_builds_one_trainer_and_agent_evaluate_reports_what_train_does(tmp_path, monkeypatch):
    built = []
    original = trainer_module.Trainer.__init__

    def counted(self, *args, **kwargs):
        built.append(self)
        original(self, *args, **kwargs)

    monkeypatch.setattr(trainer_module.Trainer, "__init__", counted)
    rows = train_and_evaluate(
        "bandit", "rmad-ppo", [0.5], [0], tmp_path, overrides={"total_steps": 800}, eval_episodes=50, progress=False
    )
    assert len(built) == 1 and built[0].one_run  # one group, one Trainer, a lone run's layout
    stored = json.loads((tmp_path / "evaluation.json").read_text())
    assert stored["eval_episodes"] == 50 and stored["levels"] == [0.5] and stored["seeds"] == [0]
    built.clear()
    agent = rewardrisk.Agent("rmad-ppo", "bandit", lam=0.5, seed=0).learn(800, progress=False)
    assert len(built) == 2  # the agent's own, then the one of its learn call's budget
    reported = agent.evaluate(episodes=50)
    (row,) = rows
    for name in ("objective", "J", "rmad", "rcvar", "return_mean", "stochastic_objective", "mean_action"):
        assert reported[name] == row[name], name  # the same policy, evaluated by the same code
    assert reported["episodes"] == 50 and sorted(reported["rcvar_curve"], key=float) == [
        f"{a:g}" for a in EVALUATION_ALPHAS
    ]


def test_an_agent_of_a_gymnasium_instance_rebuilds_it_from_its_spec(tmp_path):
    agent = rewardrisk.Agent("ppo", gymnasium.make("CartPole-v1"), batch_size=64, n_envs=2, seed=0)
    agent.learn(64, progress=False)
    path = agent.save(tmp_path / "cartpole.npz")
    back = rewardrisk.Agent.load(path)  # no env given: its spec is in the file
    assert back.env is not None and back.config == agent.config and back.env.name == agent.env.name
    obs = np.zeros((2, 4), np.float32)
    np.testing.assert_array_equal(back.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])
    back.learn(64, progress=False)
    assert back.num_timesteps == 128


def test_the_trained_policy_s_edges_by_hand():
    """Defaults, dtypes and messages that the acting path keeps (the mutation selection's checks)."""
    network = GaussianPolicy(1, 0.0, False, 0.0)
    params = network.init(jax.random.PRNGKey(2), 3)
    obs = np.ones((2, 3), np.float32)
    mode = np.asarray(actor(network, params, True)(None, obs))
    np.testing.assert_array_equal(np.asarray(actor(network, params)(jax.random.PRNGKey(0), obs)), mode)  # the mean
    trained = TrainedPolicy(network, params, Box(-5.0, 5.0, (1,)), 3, 4)
    np.testing.assert_array_equal(trained.batch_actor()(jax.random.PRNGKey(0), obs), mode)
    sampled = trained.batch_actor(False)
    one, two = sampled(jax.random.PRNGKey(0), obs), sampled(jax.random.PRNGKey(1), obs)
    assert not np.array_equal(one, two) and not np.array_equal(one, mode)  # samples, by the key given
    flat, single = trained.flattened(np.zeros(3))
    assert flat.dtype == np.float32 and flat.shape == (1, 3) and single
    _, counts = trained.act(np.zeros((2, 2)), key=jax.random.PRNGKey(0))
    assert counts.dtype == np.int64 and counts.tolist() == [1, 1]
    no_clock = TrainedPolicy(network, params, Box(-5.0, 5.0, (1,)), 3)
    with pytest.raises(RewardRiskError, match=r"^observation has size 2; this env's has size 3$"):
        no_clock.act(np.zeros(2), key=jax.random.PRNGKey(0))
    boxed = TrainedPolicy(CategoricalPolicy(2), None, Discrete(2), 5, None, None, spaces.Box(0, 1, (2, 2)))
    with pytest.raises(
        RewardRiskError, match=r"^its observations are a gymnasium space that only its env can flatten$"
    ):
        TrainedPolicy.interface(boxed.describe())
    discrete = TrainedPolicy(CategoricalPolicy(3), CategoricalPolicy(3).init(jax.random.PRNGKey(0), 5), Discrete(3), 5)
    discrete = dataclasses.replace(discrete, horizon=10, raw_space=spaces.Discrete(4))
    as_seen, single = discrete.flattened(np.zeros(5, np.float32))  # the policy's own observation, time included
    assert as_seen.shape == (1, 5) and single


def test_a_trained_policy_of_a_duck_typed_env_without_the_clock_attribute():
    class Minimal:  # an env that declares nothing of the time feature: its observations are the policy's
        action_space = Box(-1.0, 1.0, (1,))
        observation_size = 2
        horizon = 9
        infinite_horizon = False

    network = GaussianPolicy(1)
    params = network.init(jax.random.PRNGKey(0), 2)
    norm = ObsNorm(np.zeros(2), np.ones(2), np.asarray(1.0))
    trained = TrainedPolicy.of(Minimal(), network, params, norm)
    assert trained.horizon is None and trained.network is network and trained.params is params
    assert trained.obs_norm is norm and trained.observation_size == 2
