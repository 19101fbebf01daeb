"""What users' environments do to a training: non-finite numbers, envs that raise, worker processes
that die or hang. Each stops with one line naming the env, the run and where, keeps the last good
checkpoint and the policy, and the same command resumes once the env is fixed; a sweep marks the
failing run and trains the others."""

import json
import multiprocessing
import sys

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_cli import run

import rewardrisk
from rewardrisk import envs
from rewardrisk.envs.base import Box, FunctionalEnv
from rewardrisk.errors import EnvError
from rewardrisk.experiments.config import load_config
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.experiments.sweep import sweep
from rewardrisk.rl.rollout import Transition
from rewardrisk.training import checkpoint, paper_config, train
from rewardrisk.training.faults import FAULT_CODE, FAULT_ENV, FAULT_STEP, NonFiniteError, fault_metrics

# A user's module: an env whose n-th step (counted over the process) raises, pays NaN, kills or
# stops its own process, as the environment variables say; 10 steps an episode.
USER_MODULE = """
import os, signal, time
import gymnasium as gym
import numpy as np

class Flaky(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    n = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        Flaky.n += 1
        at = lambda name: Flaky.n == int(os.environ.get(name, "0"))
        every = int(os.environ.get("RR_RAISE_EVERY", "0"))
        if at("RR_RAISE_AT") or every and Flaky.n % every == 0:
            raise ValueError("simulator exploded\\nsee its log")
        if at("RR_KILL_AT"):
            os.kill(os.getpid(), signal.SIGKILL)
        if at("RR_HANG_AT"):
            time.sleep(600)
        reward = float("nan") if at("RR_NAN_AT") else -abs(float(action[0]))
        return np.zeros(1, np.float32), reward, False, False, {}

gym.register("RRFlaky-v0", entry_point=Flaky, max_episode_steps=10)
"""
ENV = "gym:rr_flaky:RRFlaky-v0"
TRAIN = ["--algo", "rmad-ppo", "--lam", "0.3", "--steps", "2000", "--batch-size", "100", "--eval-episodes", "20"]


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """rr_flaky importable from the working directory (and by spawned workers), freshly imported."""
    (tmp_path / "rr_flaky.py").write_text(USER_MODULE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "rr_flaky", raising=False)
    for name in ("RR_RAISE_AT", "RR_RAISE_EVERY", "RR_KILL_AT", "RR_HANG_AT", "RR_NAN_AT"):
        monkeypatch.delenv(name, raising=False)
    yield tmp_path
    gym.registry.pop("RRFlaky-v0", None)


def test_fault_metrics_name_the_first_non_finite_step_and_what(x64):
    n_steps, n_envs = 6, 3
    zeros = jnp.zeros((n_steps, n_envs))
    trans = Transition(
        obs=jnp.zeros((n_steps, n_envs, 2)),
        action=zeros,
        log_prob=zeros,
        reward=zeros,
        time=zeros.astype(int),
        terminated=zeros.astype(bool),
        truncated=zeros.astype(bool),
        value=zeros[..., None],
        episode_return=zeros,
        tail_reward=zeros,
    )
    info = {"policy_loss": jnp.array(0.5), "value_loss": jnp.array(1.0)}
    params = {"w": jnp.ones((2, 2))}

    def faults(trans=trans, info=info, params=params):
        out = fault_metrics(trans, info, params)
        return int(out[FAULT_CODE]), int(out[FAULT_STEP]), int(out[FAULT_ENV])

    assert faults() == (0, -1, -1)
    reward = zeros.at[4, 2].set(jnp.nan).at[2, 1].set(jnp.inf)
    assert faults(trans._replace(reward=reward)) == (1, 2, 1)  # the first in time, then env
    assert faults(trans._replace(tail_reward=zeros.at[5, 0].set(-jnp.inf))) == (1, 5, 0)
    assert faults(trans._replace(obs=trans.obs.at[3, 0, 1].set(jnp.nan))) == (2, 3, 0)
    assert faults(info={"policy_loss": jnp.array(jnp.nan), "value_loss": jnp.array(1.0)}) == (4, -1, -1)
    assert faults(info={"policy_loss": jnp.array(0.0), "value_loss": jnp.array(jnp.inf)}) == (4, -1, -1)
    assert faults(params={"w": jnp.ones((2, 2)).at[1, 1].set(jnp.nan)}) == (8, -1, -1)


@pytest.mark.parametrize(("what", "at", "message"), [("reward", 150, "step 49"), ("observation", 155, "step 55")])
def test_a_non_finite_reward_or_observation_stops_the_agent_with_its_policy_untouched(what, at, message):
    """A user's env whose reward is NaN (or observation inf) at one step: `learn` stops with one line
    (which env, run, iteration and step, what), the agent keeps the policy it had."""

    class OneBadStep(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        n = 0

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(2, np.float32), {}

        def step(self, action):
            self.n += 1
            self.t += 1
            obs, reward = np.full(2, self.t / 10, np.float32), -abs(float(action[0]))
            if self.n == at:
                obs[1], reward = (obs[1], np.nan) if what == "reward" else (np.inf, reward)
            return obs, reward, False, self.t >= 10, {}

    agent = rewardrisk.Agent("rmad-ppo", OneBadStep(), lam=0.3, batch_size=100, horizon=10)
    agent.learn(100)  # steps 1-100 are finite
    before = [np.array(x) for x in jax.tree.leaves((agent.policy_params, agent.critic_params))]
    with pytest.raises(NonFiniteError) as caught:
        agent.learn(1000)
    assert str(caught.value) == (
        f"non-finite {what} in rmad-ppo on user:OneBadStep (run level 0.3, seed 0) at iteration 0, rollout "
        f"{message} of env 0: training stopped before that update, its parameters untouched"
    )
    after = jax.tree.leaves((agent.policy_params, agent.critic_params))
    assert all(np.array_equal(a, b) for a, b in zip(before, after))
    assert agent.num_timesteps == 100


class NaNBandit(FunctionalEnv):
    """A one-step task paying -|a|, but NaN with probability 1/4000 a step (deterministic by key)."""

    name, horizon, gamma = "nan-bandit", 1, 0.9
    action_space, observation_size, observation_bounds = Box(-1.0, 1.0, (1,)), 1, ((1.0,), (1.0,))
    absorbing_termination = False

    def _reset(self, key, params):
        return jnp.zeros(())

    def _step(self, key, inner, action, params):
        bad = jax.random.uniform(key) < 1 / 4000
        return inner, jnp.where(bad, jnp.nan, -jnp.abs(action[0])), jnp.zeros((), bool)

    def _observe(self, inner, params):
        return jnp.zeros(0)


def test_on_a_jax_env_a_nan_stops_the_compiled_runs_and_keeps_the_last_good_checkpoint(tmp_path):
    """Checked in the compiled program, read once a chunk: the error names the run and iteration,
    the checkpoint of the chunks before it stays, with finite parameters, and no chunk after."""
    config = paper_config("bandit", "rmad-ppo", total_steps=8000, batch_size=200, n_envs=200)
    with pytest.raises(NonFiniteError) as caught:
        train(config, [0.2, 0.4], [0, 1], progress=False, checkpoint_dir=tmp_path, env=NaNBandit(), chunks=20)
    text = str(caught.value)
    assert text.startswith("non-finite reward in rmad-ppo on nan-bandit (run level ")
    iteration = int(text.split(" at iteration ")[1].split(",")[0])
    kept = iteration // 2 * 2  # 40 iterations in 20 chunks of 2, checkpointed after each
    assert kept > 0 and text.endswith(f"its checkpoint after {kept} iterations kept")
    leaves, meta = checkpoint.load_training(tmp_path, config, np.repeat([0.2, 0.4], 2), np.tile([0, 1], 2), "rmad-ppo")
    assert meta["iterations_done"] == kept
    assert all(np.isfinite(x).all() for x in leaves if np.asarray(x).dtype.kind == "f")  # no NaN written
    assert all(np.shape(x)[1] == kept for x in leaves[-len(meta["metric_names"]) :])  # the chunks before it


def last_line(err: str) -> str:
    return err.strip().splitlines()[-1]


def test_an_env_that_raises_stops_train_with_one_line_and_the_same_command_resumes(capsys, user_module, monkeypatch):
    args = ["train", "--env", ENV, *TRAIN, "--no-progress", "--out", "o"]
    monkeypatch.setenv("RR_RAISE_AT", "450")  # in iteration 4 (100 steps each), one a chunk
    code, out, err = run(capsys, *args)
    assert code == 2 and "Traceback" not in err
    assert last_line(err) == (
        "error: environment 'gym:rr_flaky:RRFlaky-v0' raised ValueError: simulator exploded during step in "
        "rmad-ppo (run level 0.3, seed 0) at iteration 4; training stopped; its checkpoint after 4 iterations kept"
    )
    assert sorted(p.name for p in (user_module / "o").iterdir()) == ["training-level0.3-seed0.npz"]
    monkeypatch.delenv("RR_RAISE_AT")  # the user fixes the env
    code, out, err = run(capsys, *args, "--json")
    assert code == 0, err
    assert "resuming from iteration 4 of 20" in err
    (row,) = json.loads(out)
    assert row["level"] == 0.3 and -1.0 <= row["J"] <= 0.0
    assert len(json.loads((user_module / "o" / "evaluation.json").read_text())["runs"]) == 1
    assert len(__import__("pandas").read_csv(user_module / "o" / "metrics.csv")) == 20


def test_a_nan_reward_stops_train_with_one_line_before_its_chunk_is_kept(capsys, user_module, monkeypatch):
    monkeypatch.setenv("RR_NAN_AT", "150")  # 10 envs step in turn: the 150th is env 9's in vector step 14
    code, out, err = run(capsys, "train", "--env", ENV, *TRAIN, "--no-progress", "--out", "o")
    assert code == 2 and "Traceback" not in err
    assert last_line(err) == (
        "error: non-finite reward in rmad-ppo on gym:rr_flaky:RRFlaky-v0 (run level 0.3, seed 0) at iteration 1, "
        "rollout step 4 of env 9: training stopped before that update, its parameters untouched; its "
        "checkpoint after 1 iteration kept"
    )
    leaves = np.load(user_module / "o" / "training-level0.3-seed0.npz")
    assert all(np.isfinite(leaves[k]).all() for k in leaves.files if leaves[k].dtype.kind == "f")


@pytest.mark.parametrize(
    ("variable", "message"),
    [
        ("RR_KILL_AT", "a worker process died during step"),
        pytest.param(
            "RR_HANG_AT",
            "a worker process did not answer within 3 s (REWARDRISK_ENV_TIMEOUT sets the limit)",
            marks=pytest.mark.slow,  # the same path as a dead worker's, plus 3 s of waiting
        ),
    ],
)
def test_an_async_worker_that_dies_or_hangs_is_one_line_with_no_process_left(
    user_module, monkeypatch, variable, message
):
    """One of two AsyncVectorEnv workers is SIGKILLed (or stops answering) at its 250th step."""
    monkeypatch.setenv(variable, "250")
    monkeypatch.setenv("REWARDRISK_ENV_TIMEOUT", "3")
    config = paper_config(ENV, "rmad-ppo", total_steps=2000, batch_size=100, n_envs=2, vectorization="async")
    with pytest.raises(EnvError) as caught:
        train(config, [0.3], [0], progress=False, checkpoint_dir=user_module / "o", chunks=20)
    text = str(caught.value)
    assert text.startswith(f"environment 'gym:rr_flaky:RRFlaky-v0': {message} in rmad-ppo (run level 0.3, seed 0)")
    assert text.endswith("; training stopped; its checkpoint after 4 iterations kept")  # 250 steps of each env
    assert multiprocessing.active_children() == []  # every worker terminated, none left behind
    monkeypatch.setenv("REWARDRISK_ENV_TIMEOUT", "soon")
    with pytest.raises(
        rewardrisk.RewardRiskError, match="REWARDRISK_ENV_TIMEOUT must be a number of seconds > 0, got 'soon'"
    ):
        envs.make(ENV).vector_env(2, asynchronous=True)


SWEEP = """
name = "flaky"
env = "gym:rr_flaky:RRFlaky-v0"
seeds = 2
total_steps = 1000
[train]
batch_size = 100
[evaluation]
episodes = 10
histogram_samples = 100
optimum_episodes = 20
bootstrap = 10
[algorithms.rmad-ppo]
lam = [0.3]
"""


def test_a_sweep_marks_the_run_whose_env_fails_trains_the_others_and_retries_it(user_module, monkeypatch):
    (user_module / "flaky.toml").write_text(SWEEP)
    config = load_config(user_module / "flaky.toml")
    # seed 0 trains steps 1-1000, then evaluates 2 x 10 episodes of 10 steps: its 150th step fails
    monkeypatch.setenv("RR_RAISE_AT", "1150")
    lines: list[str] = []
    with pytest.raises(rewardrisk.RewardRiskError) as caught:
        sweep(config, user_module / "s", progress=False, echo=lines.append)
    assert str(caught.value).startswith("1 of 2 runs failed (rmad-ppo/lam=0.3/seed=0: environment ")
    index = ResultsStore(user_module / "s").index()
    assert index.status.tolist() == ["failed", "done"]
    assert index.error.iloc[0] == (
        "environment 'gym:rr_flaky:RRFlaky-v0' raised ValueError: simulator exploded during step, evaluating "
        "rmad-ppo's trained policies (training finished and kept)"
    )
    assert f"failed: {index.error.iloc[0]}" in lines
    assert (user_module / "s" / "index.csv").read_text().splitlines()[0].endswith(",error")
    monkeypatch.delenv("RR_RAISE_AT")
    index = sweep(config, user_module / "s", progress=False, echo=lines.append)  # retried; the done run kept
    assert index.status.tolist() == ["done", "done"] and "error" not in index.columns
    assert not (user_module / "s" / "runs" / "rmad-ppo" / "lam=0.3" / "seed=0" / "failed.json").exists()
    steps_so_far = sys.modules["rr_flaky"].Flaky.n  # the env counts its steps over the process
    monkeypatch.setenv("RR_RAISE_AT", str(steps_so_far + 450))  # a fresh sweep, stopped at the first failure
    with pytest.raises(EnvError, match=r"simulator exploded during step in rmad-ppo \(run level 0.3, seed 0\)"):
        sweep(config, user_module / "s2", progress=False, echo=lines.append, fail_fast=True)
    assert ResultsStore(user_module / "s2").index().status.tolist() == ["pending", "pending"]


@pytest.mark.slow  # a Ray of its own
def test_on_ray_a_failing_run_is_marked_and_the_others_are_stored(user_module, monkeypatch):
    ray = pytest.importorskip("ray")
    (user_module / "flaky.toml").write_text(SWEEP)
    config = load_config(user_module / "flaky.toml")
    monkeypatch.setenv("RR_RAISE_EVERY", "450")  # every worker's env fails within any run (one run a task)
    monkeypatch.setenv("PYTHONPATH", str(user_module))  # the workers import the user's module too
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with pytest.raises(rewardrisk.RewardRiskError, match="^2 of 2 runs failed"):
            sweep(config, user_module / "s", progress=False, echo=lambda _: None, backend="ray")
        index = ResultsStore(user_module / "s").index()
        assert index.status.tolist() == ["failed", "failed"]
        assert index.error.str.contains("raised ValueError: simulator exploded during step in rmad-ppo").all()
        with pytest.raises(rewardrisk.RewardRiskError, match="simulator exploded"):  # --fail-fast: at the first
            sweep(config, user_module / "s2", progress=False, echo=lambda _: None, backend="ray", fail_fast=True)
    finally:
        ray.shutdown()
