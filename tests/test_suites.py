"""The JAX env suites in the compiled path (envs.suites, docs/math.md §5.3): Brax's envs as
`brax:NAME`, gymnax's as `gymnax:ID`, and users' instances of either; their time limits and
terminations kept apart, by hand; the CLI, TOML and Agent forms; bad input."""

import json
import sys

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from suite_envs import Gamble, Rise, TupleActions, Walk, WalkParams

from rewardrisk import Agent, envs
from rewardrisk.cli import main
from rewardrisk.compute import programs
from rewardrisk.envs.suites import BraxEnv, GymnaxEnv
from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.config import load_config
from rewardrisk.experiments.sweep import sweep
from rewardrisk.rl.rollout import Transition, reset_envs, step_envs
from rewardrisk.training import TrainConfig, Trainer

# A user's envs of both suites, horizon 5: gymnax's from its params, Brax's from the EpisodeWrapper
# of Brax's training wrappers (time limit, auto-reset, vmap), which the library takes off.
SUITES = {
    "gymnax": lambda: envs.as_env(Walk()),
    "brax": lambda: envs.as_env(brax.envs.training.wrap(Rise(), episode_length=5)),
}
GAMMA = 0.9


def run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def hand_rollout(env, actions):
    """Five steps of two envs with fixed actions [steps, envs], through the training rollout's step."""
    carry = reset_envs(env, jax.random.PRNGKey(0), 2)
    rows = []
    for k, action in enumerate(actions):
        obs = carry.obs
        carry, reward, terminated, truncated, time, ended, tail, _ = step_envs(
            env, jax.random.PRNGKey(k + 1), carry, jnp.asarray(action), GAMMA
        )
        rows.append((obs, jnp.asarray(action), jnp.zeros(2), reward, time, terminated, truncated, ended, tail))
    obs, action, log_prob, reward, time, terminated, truncated, ended, tail = (jnp.stack(x) for x in zip(*rows))
    return Transition(obs, action, log_prob, reward, time, terminated, truncated, jnp.zeros((5, 2, 1)), ended, tail)


@pytest.mark.parametrize("suite", SUITES)
def test_a_suites_time_limit_is_the_horizon_and_its_terminations_are_absorbing(suite):
    """Env 0 steps forward: rewards 2 then 3, the goal reached at k = 1 (a termination), a fresh
    episode from the library's reset, the goal again at k = 3. Env 1 stays: reward 1 a step until
    the time limit T = 5 cuts it at k = 4 (a truncation: not bootstrapped, though the critic says 5)."""
    env = SUITES[suite]()
    assert env.horizon == 5 and env.observation_size == 2 and env.absorbing_termination
    forward, stay = (1, 0) if suite == "gymnax" else (1.0, 0.0)
    actions = [[forward, stay]] * 5
    if suite == "brax":
        actions = [[[a] for a in row] for row in actions]
    trans = hand_rollout(env, actions)
    np.testing.assert_array_equal(np.asarray(trans.reward), [[2, 1], [3, 1], [2, 1], [3, 1], [2, 1]])
    np.testing.assert_array_equal(np.asarray(trans.time), [[0, 0], [1, 1], [0, 2], [1, 3], [0, 4]])
    np.testing.assert_array_equal(np.asarray(trans.terminated[:, 0]), [False, True, False, True, False])
    np.testing.assert_array_equal(np.asarray(trans.terminated[:, 1]), False)
    np.testing.assert_array_equal(np.asarray(trans.truncated), [[False, False]] * 4 + [[False, True]])
    # the library's reset after the goal: position 0 and the whole time remaining; env 1's clock
    np.testing.assert_allclose(np.asarray(trans.obs[2, 0]), [0.0, 1.0])
    np.testing.assert_allclose(np.asarray(trans.obs[:, 1, 1]), [1.0, 0.8, 0.6, 0.4, 0.2], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(trans.episode_return[1, 0]), 2 + GAMMA * 3, rtol=1e-6)  # a zero tail

    config = TrainConfig(env=env.name, algo="ppo", batch_size=10, n_envs=2, gamma=GAMMA, gae_lambda=1.0)
    trainer = Trainer(config, env=env)
    r, w, tail_length = trainer.weighted_sample(trans)
    np.testing.assert_array_equal(np.asarray(tail_length[:, 0]), [0, 3, 0, 3, 0])  # T - k - 1 after each goal
    np.testing.assert_array_equal(np.asarray(tail_length[:, 1]), 0)
    steps = GAMMA ** np.asarray(trans.time, np.float64)
    tail = sum(GAMMA**j for j in range(2, 5))  # the tail steps k = 2, 3, 4 of an episode ended at k = 1
    total = steps.sum() + 2 * tail
    np.testing.assert_allclose(np.asarray(w[10:])[[2, 6]], tail / total, rtol=1e-6)  # the tails are counted
    np.testing.assert_allclose(np.asarray(r[10:])[[2, 6]], 0.0)  # at reward 0
    expected_j = float((steps * np.asarray(trans.reward)).sum() / total)
    np.testing.assert_allclose(float(jnp.sum(r * w)), expected_j, rtol=1e-6)

    adv, _, _ = trainer.advantages(trainer.objective(0.0, 0), trans, jnp.full((2, 1), 5.0), r, w, tail_length)
    np.testing.assert_allclose(float(adv[4, 1, 0]), 1.0, rtol=1e-6)  # the time limit: no bootstrap
    np.testing.assert_allclose(float(adv[1, 0, 0]), 3.0, rtol=1e-6)  # the goal: its tail is worth 0
    np.testing.assert_allclose(float(adv[4, 0, 0]), 2.0 + GAMMA * 5.0, rtol=1e-6)  # cut by the rollout


def test_the_suites_own_step_would_reset_at_its_time_limit_which_the_library_does_not_use():
    """gymnax's `step` resets by itself at `max_steps_in_episode`; the library steps `step_env`, so the
    state it holds at the horizon is the last one reached, not a reset."""
    walk, params = Walk(), WalkParams()
    _, state = walk.reset(jax.random.PRNGKey(0), params)
    for k in range(5):
        _, state, _, terminated, truncated, _ = walk.step(jax.random.PRNGKey(k), state, 0, params)
    assert bool(truncated) and not bool(terminated) and int(state.time) == 0  # gymnax's own reset
    env = envs.as_env(walk)
    _, ours = env.reset(jax.random.PRNGKey(0))
    for k in range(5):
        _, ours, _, terminated, truncated, _ = env.step(jax.random.PRNGKey(k), ours, 0)
    assert bool(truncated) and not bool(terminated) and int(ours.time) == 5 and int(ours.inner.env.time) == 5


def test_the_suites_by_name_flatten_observations_and_map_their_spaces():
    cartpole = envs.make("gymnax:CartPole-v1")
    assert cartpole.horizon == 500 and cartpole.observation_size == 5 and cartpole.action_space == envs.Discrete(2)
    pendulum = envs.make("gymnax:Pendulum-v1", params={"max_steps_in_episode": 50})
    assert pendulum.horizon == 50 and pendulum.action_space == envs.Box((-2.0,), (2.0,), (1,))
    lake = envs.make("gymnax:FrozenLake-misc")  # a Discrete observation, one-hot
    obs, _ = lake.reset(jax.random.PRNGKey(0))
    assert lake.observation_size == 17 and float(obs[:16].sum()) == 1.0 and float(obs[16]) == 1.0
    breakout = envs.make("gymnax:Breakout-MinAtar")  # 10 x 10 x 4 images, flattened
    assert breakout.observation_size == 401
    for env in (cartpole, pendulum, lake, breakout):
        obs, state = env.reset(jax.random.PRNGKey(1))
        action = jnp.zeros(env.action_space.shape) if isinstance(env.action_space, envs.Box) else jnp.int32(1)
        obs, state, reward, terminated, truncated, _ = jax.jit(env.step)(jax.random.PRNGKey(2), state, action)
        assert obs.shape == (env.observation_size,) and reward.shape == () and reward.dtype == jnp.float32
    assert envs.env_type("gymnax:CartPole-v1") is GymnaxEnv and envs.env_type("brax:ant") is BraxEnv


def test_what_a_suites_program_is_a_function_of():
    """By name: the name, kwargs and the suite's version, so programs are kept on disk; an
    instance runs its user's code and is never kept."""
    by_name = programs.key_of(envs.make("gymnax:CartPole-v1"))
    assert by_name is not None and "CartPole-v1" in by_name and "gymnax" in by_name
    assert programs.key_of(envs.make("gymnax:CartPole-v1", params={"max_steps_in_episode": 50})) != by_name
    assert programs.key_of(envs.as_env(Walk())) is None


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: envs.make("gymnax:CartPol"), "unknown gymnax env 'CartPol'; valid: CartPole-v1"),
        (lambda: envs.make("brax:antt"), "unknown brax env 'antt'; valid: ant"),
        (lambda: envs.make("gymnax:"), "'gymnax:' needs an id, e.g. gymnax:CartPole-v1"),
        (lambda: envs.make("gymnax:MNISTBandit-bsuite"), "downloads MNIST when it is built"),
        (lambda: envs.make("gymnax:CartPole-v1", bogus=1), "does not take ['bogus']"),
        (lambda: envs.make("gymnax:CartPole-v1", params={"mass": 1}), "params has no field mass; its fields:"),
        (lambda: envs.make("brax:inverted_pendulum", bogus=1), "does not take ['bogus']"),
        (lambda: envs.make("brax:inverted_pendulum", episode_length=0), "episode_length must be a whole number >= 1"),
        (lambda: envs.as_env(TupleActions()), "action space Tuple is not supported (Box, Discrete)"),
        (lambda: envs.as_env("bandit", env_params=WalkParams()), "env_params is for a gymnax Environment"),
        (lambda: envs.as_env(Rise(), env_params=WalkParams()), "env_params is for a gymnax env"),
    ],
)
def test_bad_suite_input_is_one_line(make, message):
    with pytest.raises(RewardRiskError) as err:
        make()
    assert message in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("suite, extra", [("gymnax:CartPole-v1", "gymnax"), ("brax:ant", "brax")])
def test_a_suite_not_installed_names_its_extra_and_exits_2(capsys, monkeypatch, suite, extra):
    module = suite.split(":")[0]
    monkeypatch.setitem(sys.modules, module, None)  # `import gymnax` / `import brax` raises ImportError
    monkeypatch.setitem(sys.modules, f"{module}.envs", None)
    code, out, err = run(capsys, "train", "--env", suite, "--algo", "ppo", "--steps", "1000", "--out", "x")
    assert code == 2 and f"pip install 'rewardrisk[{extra}]'" in err and "Traceback" not in err


def test_the_cli_trains_gymnax_and_brax_by_name(capsys, tmp_path):
    """`--env gymnax:ID` and `--env brax:NAME` with `--env-kwargs`: the compiled path's files."""
    code, out, err = run(
        capsys,
        *("train", "--env", "gymnax:CartPole-v1", "--algo", "rcvar-ppo", "--alpha", "0.5", "--alpha", "0.9"),
        *("--seeds", "2", "--steps", "2000", "--eval-episodes", "3", "--json", "--no-progress"),
        *("--env-kwargs", '{"params": {"max_steps_in_episode": 100}}', "--out", str(tmp_path / "cartpole")),
    )
    assert code == 0, err
    rows = json.loads(out)
    assert len(rows) == 4 and all(0 < r["episode_length"] <= 100 and 0 <= r["termination_rate"] <= 1 for r in rows)
    assert (tmp_path / "cartpole" / "metrics.parquet").exists()
    code, out, err = run(
        capsys,
        *("train", "--env", "brax:inverted_pendulum", "--algo", "rmad-ppo", "--lam", "0.3"),
        *("--steps", "400", "--eval-episodes", "2", "--json", "--no-progress", "--set", "batch_size=200"),
        *("--env-kwargs", '{"episode_length": 100}', "--out", str(tmp_path / "pendulum")),
    )
    assert code == 0, err
    (row,) = json.loads(out)
    assert 0 < row["episode_length"] <= 100


def test_a_toml_sweep_of_a_gymnax_env(tmp_path):
    path = tmp_path / "cartpole.toml"
    path.write_text(
        'name = "cartpole"\nenv = "gymnax:CartPole-v1"\nseeds = 2\ntotal_steps = 2000\n'
        "[train]\nbatch_size = 500\nenv_kwargs = { params = { max_steps_in_episode = 50 } }\n"
        "[evaluation]\nepisodes = 4\nhistogram_samples = 500\nbootstrap = 10\n"
        "[algorithms.rmad-ppo]\nlam = [0.0, 0.4]\n"
    )
    index = sweep(load_config(path), tmp_path / "out", progress=False)
    assert len(index) == 4 and (index.status == "done").all()
    assert (index.episode_length <= 50).all()


def test_an_agent_on_a_gymnax_instance_with_its_params_and_on_a_brax_instance(tmp_path):
    agent = Agent("rcvar-ppo", Walk(), env_params=WalkParams(max_steps_in_episode=8, goal=3), alpha=0.5, batch_size=80)
    assert agent.env.horizon == 8 and agent.env.name == "user:Walk"
    agent.learn(800, progress=False)
    action, _ = agent.predict(np.array([1.0], np.float32), deterministic=True)
    assert int(action) in (0, 1)
    result = agent.evaluate(episodes=4)
    assert 0 < result["episode_length"] <= 8
    agent.save(tmp_path / "walk")
    loaded = Agent.load(tmp_path / "walk")  # predicts without the env
    assert loaded.predict(np.array([1.0], np.float32), deterministic=True)[0] == action

    rise = Agent("ppo", brax.envs.training.wrap(Rise(), episode_length=6), batch_size=60)
    assert rise.env.horizon == 6
    rise.learn(120, progress=False)
    assert np.isfinite(rise.metrics["J"]).all()


@pytest.mark.slow
def test_gymnax_cartpole_is_balanced_within_300k_steps():
    agent = Agent("ppo", "gymnax:CartPole-v1", seed=0).learn(300_000, progress=False)
    assert agent.evaluate(episodes=20)["episode_length"] >= 475


@pytest.mark.slow
def test_brax_inverted_pendulum_balances():
    agent = Agent("ppo", "brax:inverted_pendulum", seed=0).learn(200_000, progress=False)
    result = agent.evaluate(episodes=10)
    assert result["episode_length"] >= 900 and result["termination_rate"] <= 0.1


@pytest.mark.slow
def test_rcvar_at_low_alpha_takes_the_safe_way_that_ppo_does_not():
    """Gamble: PPO takes the risky arm (mean 0.6 against 0.5), RCVaR at alpha 0.1 the safe one, and
    raises the reward's lower tail (its CVaR at 0.1) from about -3 to 0.5."""
    ppo = Agent("ppo", Gamble(), seed=0, batch_size=400).learn(40_000, progress=False)
    rcvar = Agent("rcvar-ppo", Gamble(), alpha=0.1, seed=0, batch_size=400).learn(40_000, progress=False)
    neutral, averse = ppo.evaluate(episodes=50), rcvar.evaluate(episodes=50)
    tail = lambda result: result["rcvar_curve"]["0.1"]  # noqa: E731  (the reward's CVaR at 0.1)
    assert neutral["J"] > 0.55 and tail(neutral) < -1.0
    assert tail(averse) > 0.45 and tail(averse) > tail(neutral) + 1.0


def test_what_a_brax_env_declares_of_itself_by_name_and_as_an_instance():
    """Its spaces, bounds, horizon, frame rate and pictures; the listings of both suites."""
    pendulum = envs.make("brax:inverted_pendulum", episode_length=50)
    assert pendulum.name == "brax:inverted_pendulum" and pendulum.horizon == 50 and pendulum.gamma == 0.99
    assert pendulum.action_space == envs.Box(-1.0, 1.0, (1,)) and pendulum.observation_size == 5
    inf = float("inf")
    assert pendulum.observation_bounds == ((-inf,) * 4 + (0.0,), (inf,) * 4 + (1.0,))
    assert pendulum.frame_rate == pytest.approx(1.0 / float(pendulum.suite.dt)) and pendulum.renders
    assert pendulum.identity["kwargs"] == {"backend": "positional"} and pendulum.identity["horizon"] == 50
    rise = envs.as_env(Rise())
    assert rise.name == "user:Rise" and rise.horizon == 1000 and rise.frame_rate == 30.0 and not rise.renders
    assert rise.observation_bounds == ((-inf, 0.0), (inf, 1.0)) and rise.identity is None
    assert BraxEnv(brax.envs.training.wrap(Rise(), episode_length=7), episode_length=3).horizon == 3
    from rewardrisk.envs.suites import brax_names, gymnax_ids

    assert "ant" in brax_names() and brax_names() == sorted(brax_names()) and len(brax_names()) == 12
    assert "CartPole-v1" in gymnax_ids() and "MNISTBandit-bsuite" not in gymnax_ids() and len(gymnax_ids()) == 25
    with pytest.raises(RewardRiskError) as err:
        envs.make("brax:walker")
    assert str(err.value) == (
        "unknown brax env 'walker'; valid: walker2d, ... (12 in all: rewardrisk.envs.suites.brax_names())"
    )
    with pytest.raises(RewardRiskError, match="expected a Brax Env, got Walk"):
        BraxEnv(Walk())
    with pytest.raises(RewardRiskError, match="expected a gymnax Environment, got Rise"):
        GymnaxEnv(Rise())
    with pytest.raises(RewardRiskError, match="action_repeat 2: pass the env it wraps"):
        envs.as_env(brax.envs.training.EpisodeWrapper(Rise(), 5, 2))
