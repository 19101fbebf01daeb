"""End-to-end: short learning runs move toward the optimum; determinism;
checkpoints and resume; evaluation; the occupancy sampler; the train/optimum CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from rewardrisk import checkpoint, envs
from rewardrisk.cli import main
from rewardrisk.envs.base import Box, FunctionalEnv
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluate import evaluate_episodes, occupancy_samples, policy_actor, rollout_episodes
from rewardrisk.optimum import bandit_exact, optimum
from rewardrisk.train import Trainer, paper_config, train


def bandit_mean_actions(result):
    trainer = Trainer(result.config)
    obs = trainer.env.observe(trainer.env.reset(jax.random.PRNGKey(0))[1])
    mode = jax.vmap(lambda p: trainer.policy.mode(trainer.policy.distribution(p, obs))[0])(result.state.policy_params)
    return np.abs(np.asarray(mode))


@pytest.mark.parametrize("algo, level", [("rmad-ppo", 0.58), ("rmad-trpo", 0.58), ("rcvar-trpo", 0.44), ("rcvar-ppo", 0.44)])
def test_short_training_moves_toward_the_optimum(algo, level):
    """From the initial mean action 0.8 (SPEC 6 bias), 40k steps must close most of the gap."""
    config = paper_config("bandit", algo, total_steps=40_000)
    result = train(config, [level], seeds=[0], progress=False)
    target = bandit_exact(config_objective(algo), level)["exact_action"]
    a = bandit_mean_actions(result)[0]
    assert abs(a - target) < 0.5 * abs(0.8 - target), (a, target)


def config_objective(algo):
    from rewardrisk.algos import get_algorithm

    return get_algorithm(algo).objective


def test_risk_neutral_ppo_goes_to_zero_action():
    result = train(paper_config("bandit", "ppo", total_steps=40_000), None, seeds=[0], progress=False)
    assert bandit_mean_actions(result)[0] < 0.3


def test_determinism_and_vmapped_grid_matches_single_runs():
    config = paper_config("bandit", "rmad-ppo", total_steps=4000)
    a = train(config, [0.3, 0.6], seeds=[0, 1], progress=False, chunks=2)
    b = train(config, [0.3, 0.6], seeds=[0, 1], progress=False, chunks=5)
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k])
    single = train(config, [0.6], seeds=[1], progress=False)
    np.testing.assert_allclose(single.metrics["objective"][0, 0], a.metrics["objective"][1, 1], rtol=1e-5, atol=1e-6)
    assert a.metrics["J"].shape == (2, 2, 10)
    assert not np.array_equal(a.metrics["J"][0, 0], a.metrics["J"][0, 1])  # seeds differ


def test_metrics_are_consistent():
    result = train(paper_config("noisy-point-reacher", "rcvar-trpo", total_steps=6000, batch_size=2000), [0.5],
                   seeds=[0], progress=False)  # fmt: skip
    mt = {k: v[0, 0] for k, v in result.metrics.items()}
    np.testing.assert_array_equal(mt["env_steps"], [2000, 4000, 6000])
    assert np.all(mt["rcvar"] <= mt["J"] + 1e-6) and np.all(mt["rmad"] >= 0)
    np.testing.assert_allclose(mt["objective"], mt["rcvar"], rtol=1e-5)
    assert np.all(mt["kl"] <= 0.005 * (1 + 1e-4))
    assert np.all(np.isfinite(mt["episode_return"]))


def test_absorbing_env_trains_and_bootstraps_the_tail():
    """A tiny env whose episodes may terminate into an absorbing reward runs the
    tail path of SPEC 1 end to end (weights and tail bootstrap)."""
    result = train(paper_config("point-reacher", "rmad-ppo", total_steps=400, batch_size=200),
                   [0.3], seeds=[0], progress=False)  # fmt: skip
    assert np.all(np.isfinite(result.metrics["objective"]))
    trainer = Trainer(paper_config("point-reacher", "rmad-ppo", batch_size=200))
    trainer.env = _Absorbing()
    state = trainer.init(jax.random.PRNGKey(0))
    _, metrics = jax.jit(lambda s: trainer.iteration(s, 0.3))(state)
    assert np.isfinite(float(metrics["objective"]))


class _Absorbing(envs.PointReacher):
    """Point Reacher that terminates (absorbing, reward -1) once |s| > 6."""

    absorbing_reward = -1.0

    def _step(self, key, s, action, params):
        s_next, reward, _ = super()._step(key, s, action, params)
        return s_next, reward, jnp.abs(s_next) > 6.0


def test_resume_after_interruption_equals_uninterrupted(tmp_path, monkeypatch):
    config = paper_config("bandit", "rcvar-ppo", total_steps=8000)
    full = train(config, [0.5], seeds=[0, 1], progress=False, chunks=4)
    calls = {"n": 0}
    original = checkpoint.save_training

    def save_then_die(*args, **kwargs):
        original(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "save_training", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(config, [0.5], seeds=[0, 1], progress=False, chunks=4, checkpoint_dir=tmp_path)
    monkeypatch.setattr(checkpoint, "save_training", original)
    resumed = train(config, [0.5], seeds=[0, 1], progress=False, chunks=4, checkpoint_dir=tmp_path)
    for k in full.metrics:
        np.testing.assert_array_equal(full.metrics[k], resumed.metrics[k])
    with pytest.raises(RewardRiskError, match="another training"):
        train(config, [0.6], seeds=[0, 1], progress=False, chunks=4, checkpoint_dir=tmp_path)


def test_policy_checkpoint_roundtrip(tmp_path):
    config = paper_config("noisy-point-reacher", "rmad-trpo", total_steps=2000)
    result = train(config, [0.2], seeds=[3], progress=False)
    path = tmp_path / "p.npz"
    checkpoint.save_policy(path, config, 0.2, 3, result.policy_params(0, 0))
    cfg2, level, seed, policy, params = checkpoint.load_policy(path)
    assert cfg2 == config and level == pytest.approx(0.2) and seed == 3
    jax.tree.map(np.testing.assert_array_equal, params, result.policy_params(0, 0))
    (tmp_path / "bad.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(RewardRiskError, match="not a rewardrisk checkpoint"):
        checkpoint.load_policy(tmp_path / "bad.npz")


def test_evaluation_and_bootstrap_interval_cover_the_truth():
    env = envs.make("bandit")
    act = lambda key, obs: jnp.array([0.4])  # noqa: E731  (reward mean 0.6)
    rewards, lengths, terminated = rollout_episodes(env, act, jax.random.PRNGKey(0), 4000)
    assert rewards.shape == (4000, 1) and np.all(np.asarray(lengths) == 1) and not np.any(terminated)
    ev = evaluate_episodes(np.asarray(rewards), np.asarray(lengths), 0.99, horizon=1, n_bootstrap=300)
    lo, hi = ev["ci"]["expected_reward"]
    assert lo < 0.6 < hi and hi - lo < 0.05


def test_deterministic_actor_uses_the_mean():
    config = paper_config("bandit", "ppo")
    trainer = Trainer(config)
    params = trainer.policy.init(jax.random.PRNGKey(0), 2)
    act = policy_actor(trainer.policy, params, deterministic=True)
    obs = jnp.array([1.0, 1.0])
    np.testing.assert_allclose(act(jax.random.PRNGKey(1), obs), act(jax.random.PRNGKey(2), obs))
    np.testing.assert_allclose(act(jax.random.PRNGKey(1), obs), [0.8], atol=0.05)  # SPEC 6 mean bias


class _Clock(FunctionalEnv):
    """Reward = in-episode time index k: its occupancy distribution is known."""

    name, horizon, gamma = "clock", 6, 0.7
    action_space, observation_size, observation_bounds = Box(-1.0, 1.0, (1,)), 2, ((0, 0), (1, 1))

    def _reset(self, key, params):
        return jnp.zeros(())

    def _step(self, key, inner, action, params):
        return inner + 1.0, inner, jnp.bool_(False)

    def _observe(self, inner, params):
        return inner[None]


def test_occupancy_sampler_visits_steps_as_gamma_to_the_k():
    env = _Clock()
    samples = occupancy_samples(env, lambda k, o: jnp.zeros(1), jax.random.PRNGKey(0), 200_000, env.gamma)
    p = env.gamma ** np.arange(6)
    p /= p.sum()
    freq = np.bincount(samples.astype(int), minlength=6) / len(samples)
    np.testing.assert_allclose(freq, p, atol=0.006)


def test_optimum_bandit_brute_force_matches_closed_form():
    out = optimum("bandit", "rcvar-ppo", [0.62], n_episodes=20_000)
    row = out["optimum"][0]
    assert abs(row["action"] - row["exact_action"]) <= 0.06
    assert abs(row["value"] - row["exact_value"]) < 0.02


def run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_train_json_and_files(capsys, tmp_path):
    code, out, err = run(capsys, "train", "--env", "bandit", "--algo", "rmad-ppo", "--lam", "0.3", "--lam", "0.5",
                         "--steps", "2000", "--seeds", "2", "--out", str(tmp_path), "--json", "--no-progress",
                         "--eval-episodes", "200")  # fmt: skip
    assert code == 0, err
    rows = json.loads(out)
    assert len(rows) == 4 and {r["seed"] for r in rows} == {0, 1}
    assert all({"objective", "stochastic_objective", "J", "rmad", "mean_action", "exact_objective"} <= set(r) for r in rows)
    frame = pd.read_parquet(tmp_path / "metrics.parquet")
    assert len(frame) == 4 * 5 and {"level", "seed", "iteration", "J", "kl"} <= set(frame.columns)
    assert len(list((tmp_path / "policies").glob("*.npz"))) == 4
    assert json.loads((tmp_path / "evaluation.json").read_text())["runs"] == rows


def test_cli_optimum(capsys):
    code, out, err = run(capsys, "optimum", "--env", "bandit", "--algo", "rmad-ppo", "--lam", "0.58", "--episodes", "2000", "--json")
    assert code == 0, err
    row = json.loads(out)["optimum"][0]
    assert row["exact_action"] == pytest.approx(0.236, abs=0.002)


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--env", "moon", "--algo", "ppo", "--out", "x"], "valid: bandit"),
        (["train", "--env", "bandit", "--algo", "sac", "--out", "x"], "valid: ppo, trpo"),
        (["train", "--env", "bandit", "--algo", "rmad-ppo", "--alpha", "0.5", "--out", "x"], "takes --lam, not --alpha"),
        (["train", "--env", "bandit", "--algo", "ppo", "--lam", "0.5", "--out", "x"], "takes no risk parameter, not --lam"),
        (["train", "--env", "bandit", "--algo", "rcvar-ppo", "--out", "x"], "needs --alpha"),
        (["train", "--env", "bandit", "--algo", "rcvar-ppo", "--alpha", "1.5", "--out", "x"], r"alpha must lie in \(0, 1\]"),
        (["train", "--env", "bandit", "--algo", "trvo", "--beta", "-1", "--out", "x"], "beta must be >= 0"),
        (["train", "--env", "bandit", "--algo", "trvo", "--beta", "1", "--seeds", "0", "--out", "x"], "--seeds must be >= 1"),
        (["optimum", "--env", "garden2", "--algo", "trvo", "--beta", "1"], "valid: bandit"),
        (["optimum", "--env", "bandit", "--algo", "rcvar-trpo", "--alpha", "0"], r"alpha must lie in \(0, 1\]"),
    ],
)
def test_cli_bad_input(capsys, tmp_path, monkeypatch, args, message):
    import re

    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, *args)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and re.search(message, err), err
    assert not (tmp_path / "x").exists()  # nothing half-written


def test_alpha_curriculum_and_no_offset_reach_training():
    from rewardrisk.objectives import alpha_curriculum

    config = paper_config("bandit", "rcvar-trpo", total_steps=2000, curriculum_tau=2.0, offset=False)
    result = train(config, [0.2], seeds=[0], progress=False)
    alphas = result.metrics["alpha"][0, 0]
    np.testing.assert_allclose(alphas, alpha_curriculum(np.arange(5), 0.2, 2.0), rtol=1e-6)
    assert np.all(np.isfinite(result.metrics["objective"]))
