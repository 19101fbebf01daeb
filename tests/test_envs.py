"""Environment dynamics and reward moments (docs/math.md §5), fixed seeds, stated tolerances."""

import sys

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rewardrisk.envs  # noqa: F401  (registers the gymnasium ids)
from rewardrisk import envs
from rewardrisk.envs.bandit import closed_form_objective
from rewardrisk.envs.gym_adapter import GYM_IDS, ROBOT_IDS, TRADING_IDS
from rewardrisk.errors import RewardRiskError

N = 200_000


def steps_from(env, s0, action, n=N, seed=0):
    """n independent single steps from position s0 with a fixed action."""
    _, state = env.reset(jax.random.PRNGKey(0))
    state = state._replace(inner=jnp.asarray(s0, jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    obs, _, reward, term, trunc, _ = jax.vmap(lambda k: env.step(k, state, jnp.array([action])))(keys)
    return np.asarray(obs[:, 0], float), np.asarray(reward, float)


def within(sample, mean, var, k=5.0):
    """Sample mean within k standard errors of mean; sample variance within 3 %."""
    se = np.sqrt(var / len(sample))
    assert abs(sample.mean() - mean) < k * se + 1e-9, (sample.mean(), mean)
    np.testing.assert_allclose(sample.var(), var, rtol=0.03)


@pytest.mark.parametrize("action", [0.0, 0.3, -0.7, 1.5])
def test_bandit_reward_moments(action):
    env = envs.make("bandit")
    _, rewards = steps_from(env, 0.0, action)
    x = 1 - min(abs(action), 1.0)
    within(rewards, x, 2 * (x**2 + 1e-5) ** 2)


def test_bandit_one_step_episodes_and_constant_observation():
    env = envs.make("mab")
    obs0, state = env.reset(jax.random.PRNGKey(3))
    obs, _, _, term, trunc, _ = env.step(jax.random.PRNGKey(4), state, jnp.array([0.2]))
    assert bool(trunc) and not bool(term)
    np.testing.assert_array_equal(obs0, env.reset(jax.random.PRNGKey(9))[0])


def test_bandit_closed_form_against_samples():
    from rewardrisk.risk import measures as m

    rng = np.random.default_rng(0)
    a = 0.3
    x, sigma = 0.7, np.sqrt(2) * (0.49 + 1e-5)
    z = x + sigma * rng.standard_normal(2_000_000)
    w = np.ones_like(z)
    from rewardrisk.errors import quiet_coherence
    from rewardrisk.risk import objectives as o

    with quiet_coherence():
        cases = [
            (o.MeanRMAD(0.7), m.mean_rmad(z, w, 0.7)),
            (o.RCVaR(0.2), m.rcvar(z, w, 0.2)),
            (o.MeanVolatility(2.0), m.mean_volatility(z, w, 2.0)),
            (o.Neutral(), m.expected_reward(z, w)),
            (o.MeanSqrtVolatility(0.8), m.mean_sqrt_volatility(z, w, 0.8)),
            (o.MeanSqrtSemiVolatility(0.8), m.mean_sqrt_semi_volatility(z, w, 0.8)),
        ]
    for objective, sample_value in cases:
        assert abs(closed_form_objective(a, objective) - float(sample_value)) < 5e-3, objective


@pytest.mark.parametrize("s0, action", [(5.0, -1.0), (-5.05, 2.0), (3.0, -0.4), (9.5, 1.8)])
def test_point_reacher_dynamics_and_reward(s0, action):
    env = envs.make("point-reacher")
    s1, reward = steps_from(env, s0, action)
    # the reward is a deterministic function of s' and a
    np.testing.assert_allclose(reward, -(0.1 * np.abs(s1) + max(abs(action) - 1, 0) ** 2), rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(s1) <= 10.0)
    if abs(s0 + action) < 6:  # far from the clip: Normal(s + a, a^2 + 0.01)
        within(s1, s0 + action, action**2 + 0.01)


@pytest.mark.parametrize("s0, action", [(5.0, -1.0), (-3.0, 0.5), (2.0, 0.0)])
def test_noisy_point_reacher_moments(s0, action):
    env = envs.make("noisy-point-reacher")
    s1, reward = steps_from(env, s0, action)
    within(s1, s0 + action, (abs(action) + 0.01) ** 0.26)
    noise = reward - (-((0.1 * np.abs(s1)) ** 0.26))
    if action == 0.0:
        np.testing.assert_allclose(noise, 0.0, atol=1e-6)
    else:
        within(noise, 0.0, abs(action) ** 3)


def test_noisy_point_reacher_clips_position():
    s1, _ = steps_from(envs.make("noisy-point-reacher"), 9.9, 2.0)
    assert np.all(np.abs(s1) <= 10.0) and np.mean(s1 == 10.0) > 0.5


def test_point_reacher_reset_and_horizon():
    env = envs.make("point-reacher")
    obs, _ = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 20_000))
    s0 = np.asarray(obs[:, 0])
    assert np.all((np.abs(s0) >= 5.0) & (np.abs(s0) <= 5.1))
    assert abs(np.mean(s0 > 0) - 0.5) < 0.02
    np.testing.assert_array_equal(obs[:, 1], 1.0)  # time remaining
    _, state = env.reset(jax.random.PRNGKey(1))
    for k in range(10):
        obs, state, _, term, trunc, _ = env.step(jax.random.PRNGKey(k), state, jnp.array([0.1]))
        assert bool(trunc) == (k == 9) and not bool(term)
        np.testing.assert_allclose(obs[1], (10 - k - 1) / 10)


BRAX_ROBOTS = ("hopper-brax", "walker-brax")  # each compiles Brax's step for the adapter: slow


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n in BRAX_ROBOTS else n for n in sorted(GYM_IDS)]
)
def test_gymnasium_registration_and_checker(name):
    """gymnasium's checker on the env without its TimeLimit (the checker refuses a truncation after one
    step: the bandit's horizon), SB3's on the env as made."""
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gymnasium.make(GYM_IDS[name])
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env, warn=False)
    horizon = envs.make(name).horizon
    assert horizon == env.spec.max_episode_steps
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    steps, done = 0, False
    while not done:
        obs, reward, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        assert trunc == (steps == horizon)  # the TimeLimit truncates exactly where the horizon terminates
        done = term  # the horizon is terminal for peers (see gym_adapter), as is a fall
    assert steps == horizon or name in BRAX_ROBOTS  # only the robots end before the horizon
    # seeded resets are reproducible
    zero = np.zeros(env.action_space.shape, np.float32) if env.action_space.shape else np.zeros(1, np.float32)
    a = env.reset(seed=5)[0], env.step(zero)[1]
    b = env.reset(seed=5)[0], env.step(zero)[1]
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]


@pytest.mark.parametrize("name", [*TRADING_IDS, *ROBOT_IDS])
def test_the_trading_task_and_the_host_robots_are_gymnasium_ids_that_pass_both_checkers(name):
    """Each as `rewardrisk train --env NAME` trains it: the same spaces, horizon and wrappers (the
    robots' noise and absorbing fall, the time remaining); gymnasium's and SB3's checkers pass."""
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    gym_id = {**TRADING_IDS, **ROBOT_IDS}[name]
    env, ours = gymnasium.make(gym_id), envs.make(name)
    check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)
    assert env.observation_space.shape == (ours.observation_size,)
    assert env.get_wrapper_attr("_max_episode_steps") == ours.horizon  # what rewardrisk.sb3 reads
    if name in ROBOT_IDS:
        assert wrapper_chain(env.env) == wrapper_chain(ours.make_env())  # the wrappers `train` steps
        assert env.get_wrapper_attr("absorbing_reward") == 0.0
        quiet = gymnasium.make(gym_id, noise=False)
        assert "ActionNoise" not in str(quiet) and "AbsorbingTermination" in str(quiet)
    env.close()


def wrapper_chain(env) -> list[str]:
    names = []
    while isinstance(env, gymnasium.Wrapper):
        names.append(type(env).__name__)
        env = env.env
    return [*names, type(env).__name__]


def test_unknown_env_lists_valid_ones():
    with pytest.raises(
        RewardRiskError,
        match="valid: bandit, bridge, garden, hopper-brax, noisy-point-reacher, point-reacher, walker-brax",
    ):
        envs.make("hopper-v9")


def in_fresh_interpreter(code: str) -> str:
    """What `code` prints, run by a new Python process (nothing imported or registered before)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()


def test_gymnasium_make_imports_the_envs_itself():
    """A fresh interpreter: `import rewardrisk` registers nothing; the module prefix does it."""
    code = (
        "import gymnasium, rewardrisk; assert 'rewardrisk/Bandit-v0' not in gymnasium.registry; "
        "env = gymnasium.make('rewardrisk.envs:rewardrisk/Garden-v0'); print(env.reset(seed=0)[0].shape)"
    )
    assert in_fresh_interpreter(code) == "(101,)"  # one-hot of 100 cells and the time remaining


@pytest.mark.parametrize(
    "env, blocked, extra, said",
    [
        ("hopper", ["pybullet_envs_gymnasium"], "robots", "hopper"),
        ("walker-mujoco", ["mujoco"], "robots", "walker-mujoco"),
        ("gym:HopperBulletEnv-v0", ["pybullet_envs_gymnasium"], "robots", "gym:HopperBulletEnv-v0"),
        ("trading-spy", [], "trading", "trading-spy"),
        ("hopper-brax", ["brax", "brax.envs"], "brax", "hopper in Brax"),
    ],
)
def test_a_missing_extra_is_one_line_naming_it(capsys, monkeypatch, tmp_path, env, blocked, extra, said):
    """As in an install without the extra (its modules cannot be imported, or its data is not there)."""
    from importlib import metadata

    from rewardrisk.cli import main
    from rewardrisk.envs import brax_robots

    for module in blocked:
        monkeypatch.setitem(sys.modules, module, None)  # an import of it fails
    if extra == "trading":

        def not_installed(name):
            raise metadata.PackageNotFoundError(name)

        monkeypatch.setattr(metadata, "distribution", not_installed)
    if extra == "brax":
        brax_robots._brax_env.cache_clear()
    args = ["train", "--env", env, "--algo", "ppo", "--steps", "10", "--out", str(tmp_path / "out"), "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {said} needs: pip install 'rewardrisk[{extra}]'"), err
    assert len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


def test_rewardrisk_sb3_without_sb3_names_the_extra():
    code = (
        "import sys; sys.modules['stable_baselines3'] = None\n"
        "try:\n    import rewardrisk.sb3\nexcept ImportError as err:\n    print(err)"
    )
    assert in_fresh_interpreter(code).startswith("rewardrisk.sb3 needs: pip install 'rewardrisk[sb3]'")
