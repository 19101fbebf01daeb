"""End-to-end: short learning runs move toward the optimum; determinism;
checkpoints and resume; evaluation; the occupancy sampler; the train/optimum CLI."""

import dataclasses
import functools
import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from rewardrisk import envs
from rewardrisk.cli import main
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation.episodes import evaluate_episodes, rollout_episodes
from rewardrisk.evaluation.optimum import optimum
from rewardrisk.rl.ppo import PPOConfig
from rewardrisk.rl.rollout import Segment, rollout
from rewardrisk.rl.trained import actor
from rewardrisk.rl.trpo import TRPOConfig
from rewardrisk.training import TrainConfig, Trainer, checkpoint, paper_config, train, validate_config
from rewardrisk.training.config import same_config


def bandit_mean_actions(result):
    trainer = Trainer(result.config)
    obs = trainer.env.observe(trainer.env.reset(jax.random.PRNGKey(0))[1])
    mode = jax.vmap(lambda p: trainer.policy.mode(trainer.policy.distribution(p, obs))[0])(result.state.policy_params)
    return np.abs(np.asarray(mode))


def test_metrics_are_consistent():
    """rmad-trpo on the Noisy Point Reacher: the objective metric (the measure's own sum form)
    equals J - lam RMAD from the separately computed J and RMAD; the KL stays within max_kl."""
    result = train(
        paper_config("noisy-point-reacher", "rmad-trpo", total_steps=6000, batch_size=2000),
        [0.3],
        seeds=[0],
        progress=False,
    )
    mt = {k: v[0] for k, v in result.metrics.items()}  # the one run
    np.testing.assert_array_equal(mt["env_steps"], [2000, 4000, 6000])
    np.testing.assert_allclose(mt["objective"], mt["J"] - 0.3 * mt["rmad"], rtol=1e-5, atol=1e-6)
    assert np.all(mt["rcvar"] <= mt["J"] + 1e-6) and np.all(mt["rmad"] >= 0)
    np.testing.assert_allclose(mt["alpha"], 0.1)  # the metric alpha of non-RCVaR algorithms
    assert np.all(mt["kl"] <= 0.005 * (1 + 1e-4)) and np.all(mt["kl"] > 0)
    # every episode is whole in a batch of 200 envs x 10 steps: the mean discounted return of
    # 200 episodes equals J times the normaliser sum_k 0.9^k
    np.testing.assert_allclose(mt["episode_return"], mt["J"] * (1 - 0.9**10) / (1 - 0.9), rtol=1e-4)


def test_bandit_metrics_by_hand():
    """One-step episodes: the episode return is the reward, so its batch mean is J; the policy's
    log-std is held at -2, so its entropy is -2 + log(2 pi e) / 2 in every iteration; the critic
    learns the reward's mean, so after the first iteration its loss is the reward's variance
    (the volatility, as every weight is equal) plus a small error."""
    result = train(paper_config("bandit", "ppo", total_steps=8000), None, seeds=[0], progress=False)
    mt = {k: v[0] for k, v in result.metrics.items()}  # the one run
    np.testing.assert_allclose(mt["episode_return"], mt["J"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mt["entropy"], -2.0 + 0.5 * np.log(2 * np.pi * np.e), rtol=1e-6)
    np.testing.assert_allclose(mt["value_loss"][1:], mt["volatility"][1:], rtol=0.1)
    assert mt["value_loss"][0] > 1.5 * mt["volatility"][0]  # the untrained critic is off


def test_rcvar_offset_shifts_the_advantages_by_rho_alone():
    """On the bandit (one step, no bootstrap) R~ without the rho offset is R~ - rho, and with the
    same critic the advantages differ by exactly rho: after PPO's and TRPO's normalisation the
    policy sees the same advantages, so the offset changes nothing but the critic's targets."""
    from rewardrisk.rl.rollout import rollout

    with_offset = Trainer(paper_config("bandit", "rcvar-ppo", batch_size=400))
    without = Trainer(paper_config("bandit", "rcvar-ppo", batch_size=400, offset=False))
    state = with_offset.init(jax.random.PRNGKey(0))
    trans, _, last = rollout(
        with_offset.env,
        with_offset.policy,
        state.policy_params,
        state.critic_params,
        state.env,
        jax.random.PRNGKey(1),
        with_offset.n_steps,
        with_offset.gamma,
    )
    r, w, tails = with_offset.weighted_sample(trans)
    a_on, _, stats = with_offset.advantages(with_offset.objective(0.3, 0), trans, last, r, w, tails)
    a_off, _, _ = without.advantages(without.objective(0.3, 0), trans, last, r, w, tails)
    rho = float(stats["rho"])
    assert abs(rho) > 0.05  # the 0.3-quantile of rewards around 1 - 0.8: far from 0, so the offset shows
    np.testing.assert_allclose(np.asarray(a_on - a_off), rho, rtol=1e-5)
    normalise = lambda a: (a - a.mean()) / a.std()  # noqa: E731
    np.testing.assert_allclose(normalise(np.asarray(a_on)), normalise(np.asarray(a_off)), rtol=1e-4, atol=1e-4)


@pytest.mark.slow  # resuming bitwise is the default suite's in the test below, and the CLI's in test_faults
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


def test_a_run_is_the_same_alone_in_a_grid_in_any_chunks_and_on_two_devices(tmp_path, monkeypatch, compiled_as_users):
    """3 runs (levels) trained by one program equal each alone, in 2 chunks or 5, and spread over 2 CPU
    devices (blocks of 2, the last padded), interrupted and resumed from a checkpoint: every metric
    and parameter bitwise, but a run alone: its Adam sums the gradient norm in another order (1e-5).
    Over devices bitwise as users compile; to 1e-5 (a run alone's tolerance) under the default suite's fast
    compile (tests/conftest.py), whose older code generator rounds blocks of 2 and 3 runs apart."""
    runs_alone_in_a_grid_in_chunks_and_on_two_devices(tmp_path, monkeypatch, exact=compiled_as_users)


@pytest.mark.slow  # the same, compiled as users compile: bitwise over devices
def test_runs_on_two_devices_are_bitwise_those_on_one_as_users_compile(tmp_path, monkeypatch, compiled_as_users):
    assert compiled_as_users
    runs_alone_in_a_grid_in_chunks_and_on_two_devices(tmp_path, monkeypatch, exact=True)


def test_a_block_of_a_grids_runs_computes_what_they_compute_in_the_whole_grid(compiled_as_users):
    """Runs 1 and 2, and run 3 alone (still vmapped), of a 2 x 2 grid: their metrics and parameters
    those of the whole grid's training (bitwise as users compile; to 1e-5 under the suite's fast
    compile, which rounds blocks of other sizes apart in the last bit)."""
    config = paper_config("bandit", "rmad-ppo", total_steps=2000)
    whole = train(config, [0.0, 0.4], [0, 1], progress=False, devices=1)
    for block in ([1, 2], [3]):
        part = train(config, [0.0, 0.4], [0, 1], progress=False, devices=1, block=block)
        assert list(part.run_levels) == list(whole.run_levels[block])
        assert list(part.run_seeds) == list(whole.run_seeds[block])
        pairs = [(whole.metrics[k][block], part.metrics[k]) for k in whole.metrics]
        pairs += list(zip((np.asarray(x)[block] for x in jax.tree.leaves(whole.state)), jax.tree.leaves(part.state)))
        for a, b in pairs:
            if compiled_as_users:
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            else:
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    with pytest.raises(RewardRiskError, match=r"block must be increasing run indices in \[0, 4\), got \[2, 1\]"):
        train(config, [0.0, 0.4], [0, 1], progress=False, block=[2, 1])
    with pytest.raises(RewardRiskError, match="has no metrics on the grid"):
        part.grid_metrics()


def runs_alone_in_a_grid_in_chunks_and_on_two_devices(tmp_path, monkeypatch, exact: bool):
    from rewardrisk.compute.devices import training_devices

    assert jax.local_device_count() == 2  # tests/conftest.py splits the CPU in two
    assert len(training_devices(3, None)) == 1  # REWARDRISK_DEVICES=1 in the tests: one unless asked
    assert [d.id for d in training_devices(3, 2)] == [0, 1] and len(training_devices(1, 2)) == 1
    assert [d.id for d in training_devices(5, 4)] == [
        0,
        1,
        0,
    ]  # blocks of 2 or more; more blocks than devices take turns
    assert len(training_devices(2, 2)) == 1  # a block of one run is compiled otherwise (compute.devices.MIN_WIDTH)
    config = paper_config("bandit", "rmad-ppo", total_steps=4000)
    levels = [0.58, 1.2, 10.0]
    one = train(config, levels, seeds=[0], progress=False, chunks=2, devices=1)
    assert (
        one.metrics["J"].shape == (3, 10)
        and one.grid_metrics()["J"].shape == (3, 1, 10)
        and one.state.iteration.shape == (3,)
    )
    fives = train(config, levels, seeds=[0], progress=False, chunks=5, devices=1)
    for k in one.metrics:
        np.testing.assert_array_equal(one.metrics[k], fives.metrics[k])
    alone = train(config, [1.2], seeds=[0], progress=False)
    np.testing.assert_allclose(alone.metrics["objective"][0], one.metrics["objective"][1], rtol=1e-5, atol=1e-6)
    other_seed = train(config, [1.2], seeds=[1], progress=False)  # the same program
    assert not np.array_equal(alone.metrics["J"], other_seed.metrics["J"])  # seeds differ

    original = checkpoint.save_training

    def save_then_die(*args, **kwargs):
        original(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "save_training", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(config, levels, seeds=[0], progress=False, chunks=2, devices=2, checkpoint_dir=tmp_path)
    monkeypatch.setattr(checkpoint, "save_training", original)
    two = train(config, levels, seeds=[0], progress=False, chunks=2, devices=2, checkpoint_dir=tmp_path)
    assert set(one.metrics) == set(two.metrics)
    same = (
        np.testing.assert_array_equal if exact else functools.partial(np.testing.assert_allclose, rtol=1e-5, atol=1e-6)
    )
    for k in one.metrics:
        same(one.metrics[k], two.metrics[k])
    jax.tree.map(same, one.state, two.state)
    with pytest.raises(RewardRiskError, match="devices must be >= 1"):
        train(config, [0.58], seeds=[0], progress=False, devices=0)


def test_use_cpu_devices_after_jax_started_keeps_what_is():
    from rewardrisk.training import use_cpu_devices

    with pytest.warns(UserWarning, match="already started with 2 device"):
        assert use_cpu_devices(3) == 2
    assert use_cpu_devices(2) == 2  # what is already in effect: no warning
    with pytest.raises(RewardRiskError, match="devices must be >= 1, got 0"):
        use_cpu_devices(0)


SHARED_COMPILE = """
import sys
from pathlib import Path
import jax, jax.numpy as jnp, numpy as np
from rewardrisk.compute.devices import share_cpu_executables
jax.config.update("jax_num_cpu_devices", 2)
if sys.argv[2] == "shared":
    assert share_cpu_executables() and share_cpu_executables()  # once, however often asked
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
program = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * 3.0 + x**2))
x = np.linspace(-2.0, 2.0, 50, dtype=np.float32)
out = [program(jax.device_put(x, d)) for d in jax.local_devices()]
assert [o.devices() for o in out] == [{d} for d in jax.local_devices()]
assert np.asarray(out[0]).tobytes() == np.asarray(out[1]).tobytes()
print(len([p for p in Path(sys.argv[1]).iterdir() if "cumsum" in p.name or "lambda" in p.name]))
"""


@pytest.mark.parametrize("how, entries", [("shared", 1), ("apart", 2)])
def test_a_programs_copies_on_cpu_devices_compile_once(tmp_path, how, entries):
    """With `share_cpu_executables` (use_cpu_devices installs it) the second device's copy of a
    program is the first device's, loaded from the compilation cache, bitwise the same; without
    it each device compiles and keeps its own."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    done = subprocess.run(
        [sys.executable, "-c", SHARED_COMPILE, str(tmp_path / "cache"), how],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert int(done.stdout.split()[-1]) == entries


def test_training_under_x64_keeps_float32_networks():
    """With `jax_enable_x64` on, TRPO trains (its GAE and line search were the float64 steps there):
    the networks stay float32 and every metric is finite (the batch statistics are float64). The
    host path's own x64 step, the episode returns, is tested in test_host_by_hand.py."""
    with jax.enable_x64(True):
        result = train(paper_config("bandit", "rcvar-trpo", total_steps=800), [0.5], progress=False, chunks=2)
    for leaf in jax.tree.leaves((result.state.policy_params, result.state.critic_params)):
        assert leaf.dtype == jnp.float32
    for name in ("J", "rmad", "rcvar", "objective", "kl", "value_loss"):
        assert np.isfinite(result.metrics[name]).all(), name


def test_a_training_of_one_run_trains_it_unvmapped_and_a_block_of_one_stays_vmapped():
    """A training of one run is trained by a program of that run alone: no batched products (over one
    run, XLA:CPU keeps the transposes of their weight gradients), the vmapped program's numbers up to
    rounding. Two runs on two devices are one block of two (a block of one run is compiled otherwise,
    `compute.devices.MIN_WIDTH`); a block of one cut from a training of two runs stays vmapped, beside
    a copy of itself, so that its numbers are the one-device program's."""
    from rewardrisk.training.engines import CompiledRuns, chunk_function

    trainer = Trainer(paper_config("bandit", "rmad-ppo", total_steps=4000), one_run=True)
    engine = CompiledRuns(trainer, 2)
    state, levels = engine.init(np.arange(1)), jnp.asarray([0.58], jnp.float32)
    single, vmapped = (jax.jit(chunk_function(trainer, 2, single=s)) for s in (True, False))
    batched_products = re.compile(r"dot_general[^\n]* batching_dims")
    assert not batched_products.search(single.lower(state, levels).as_text())
    assert batched_products.search(vmapped.lower(state, levels).as_text())
    alone, batched = single(state, levels), vmapped(state, levels)
    assert alone[1]["J"].shape == batched[1]["J"].shape == (1, 2)
    for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(batched), strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    engine.start(state, np.asarray([0.58]), np.arange(1), 0).run(2, lambda n: None)
    several = CompiledRuns(Trainer(paper_config("bandit", "rmad-ppo", total_steps=4000)), 2)
    two = several.start(several.init(np.arange(2)), np.asarray([0.58, 0.58]), np.arange(2), 0)
    assert len(two.states) == 1 and jax.tree.leaves(two.states[0])[0].shape[0] == 2
    two.run(2, lambda n: None)
    part = several.start(several.init(np.arange(1)), np.asarray([0.58]), np.arange(1), 0)
    assert len(part.states) == 1 and jax.tree.leaves(part.states[0])[0].shape[0] == 2  # the run and its copy
    part.run(2, lambda n: None)
    assert set(engine._chunks) == {(2, True)} and set(several._chunks) == {(2, False)}


def test_flat_adam_makes_the_same_ppo_update_as_adam_per_array():
    """One run's Adam over a single raveled vector (`training.train`'s choice for a program of one run):
    the same parameters after 10 epochs, but for the order in which the gradient norm is summed."""
    trainer = Trainer(paper_config("bandit", "rmad-ppo", total_steps=4000))
    flat = Trainer(paper_config("bandit", "rmad-ppo", total_steps=4000), one_run=True)
    assert flat.policy_update.one_run and not trainer.policy_update.one_run
    state = trainer.init(jax.random.PRNGKey(0))
    trans, _, last_value = rollout(
        trainer.env,
        trainer.policy,
        state.policy_params,
        state.critic_params,
        state.env,
        jax.random.PRNGKey(1),
        trainer.n_steps,
        trainer.gamma,
    )
    segment = Segment(trans, last_value)
    a, _ = trainer.update(state, segment, jnp.float32(0.6), jax.random.PRNGKey(2))
    b, _ = flat.update(flat.init(jax.random.PRNGKey(0)), segment, jnp.float32(0.6), jax.random.PRNGKey(2))
    moved = jax.tree.leaves(jax.tree.map(lambda x, y: float(np.abs(x - y).max()), a.policy_params, state.policy_params))
    assert max(moved) > 1e-3
    jax.tree.map(
        lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7),
        (a.policy_params, a.critic_params),
        (b.policy_params, b.critic_params),
    )


def test_a_config_holds_its_algorithms_policy_update_alone():
    ppo = paper_config("bandit", "rmad-ppo", ppo={"clip": 0.1})
    trpo = paper_config("bandit", "rmad-trpo")
    assert ppo.update == PPOConfig(clip=0.1) and trpo.update == TRPOConfig(vf_iters=10, fvp_subsample=5)
    stored = json.loads(json.dumps(ppo.to_dict()))
    assert stored["update"] == {"type": "ppo", **dataclasses.asdict(PPOConfig(clip=0.1))}
    assert "ppo" not in stored and "trpo" not in stored
    assert TrainConfig.from_dict(stored) == ppo and TrainConfig.from_dict(trpo.to_dict()) == trpo
    assert same_config(stored, ppo) and not same_config(trpo.to_dict(), ppo)
    assert not same_config({**stored, "update": {**stored["update"], "clip": 0.3}}, ppo)
    assert not same_config({"algo": "rmad-ppo"}, ppo)  # a damaged one: not this config
    assert TrainConfig(env="bandit", algo="trvo").update == TRPOConfig()  # the algorithm's defaults


def test_policy_update_settings_check_their_own_ranges_in_order():
    """PPOConfig / TRPOConfig.validate, which validate_config calls: the first bad field, named as its table."""
    PPOConfig().validate()
    TRPOConfig().validate()
    with pytest.raises(RewardRiskError, match=r"^ppo.n_epochs must be a whole number >= 1, got 0$"):
        PPOConfig(n_epochs=0, clip=-1.0).validate()
    with pytest.raises(RewardRiskError, match=r"^ppo.clip must be > 0, got nan$"):
        PPOConfig(clip=float("nan"), ent_coef=-1.0).validate()
    with pytest.raises(RewardRiskError, match=r"^train.trpo.cg_damping must be >= 0, got -0.1$"):
        TRPOConfig(cg_damping=-0.1, line_search_shrink=1.0).validate("train.trpo")
    with pytest.raises(RewardRiskError, match=r"^trpo.line_search_shrink must lie in \(0, 1\), got 1.0$"):
        validate_config(paper_config("bandit", "rcvar-trpo", trpo={"line_search_shrink": 1.0}))


def test_settings_of_the_other_policy_update_are_refused_or_left_to_the_algorithms_they_are_for():
    ppo = paper_config("bandit", "rcvar-ppo")
    with pytest.raises(RewardRiskError, match="rcvar-trpo is a TRPO algorithm and takes TRPOConfig settings"):
        TrainConfig(env="bandit", algo="rcvar-trpo", update=PPOConfig())
    with pytest.raises(RewardRiskError, match="rcvar-ppo is a PPO algorithm; TRPO settings do not apply"):
        ppo.with_overrides({"trpo": {"max_kl": 0.02}})
    with pytest.raises(RewardRiskError, match="takes PPOConfig settings, got TRPOConfig"):
        ppo.with_overrides({"update": TRPOConfig()})
    assert ppo.with_overrides({"trpo": {"max_kl": 0.02}, "ppo": {"n_epochs": 3}}, shared=True) == ppo.replace(
        update=PPOConfig(n_epochs=3)
    )
    with pytest.raises(RewardRiskError, match="unknown key in trpo 'max_k'"):  # left to others, checked still
        ppo.with_overrides({"trpo": {"max_k": 0.02}}, shared=True)
    with pytest.raises(RewardRiskError, match="trpo.vf_iters must be an integer, got 2.5"):
        ppo.with_overrides({"trpo": {"vf_iters": 2.5}}, shared=True)


def test_policy_checkpoint_roundtrip(tmp_path):
    config = paper_config("noisy-point-reacher", "rmad-trpo", total_steps=2000)
    result = train(config, [0.2], seeds=[3], progress=False)
    path = tmp_path / "p.npz"
    checkpoint.save_policy(path, config, 0.2, 3, result.policy_params(0, 0))
    cfg2, level, seed, trained = checkpoint.load_policy(path)
    assert cfg2 == config and level == pytest.approx(0.2) and seed == 3 and trained.obs_norm is None
    jax.tree.map(np.testing.assert_array_equal, trained.params, result.policy_params(0, 0))
    (tmp_path / "bad.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(RewardRiskError, match="not a rewardrisk checkpoint"):
        checkpoint.load_policy(tmp_path / "bad.npz")


def test_evaluation_and_bootstrap_interval_cover_the_truth():
    env = envs.make("bandit")
    act = lambda key, obs: jnp.array([0.4])  # noqa: E731  (reward mean 0.6)
    rewards, lengths, terminated, *_ = rollout_episodes(env, act, jax.random.PRNGKey(0), 4000)
    assert rewards.shape == (4000, 1) and np.all(np.asarray(lengths) == 1) and not np.any(terminated)
    ev = evaluate_episodes(np.asarray(rewards), np.asarray(lengths), 0.99, horizon=1, n_bootstrap=300)
    lo, hi = ev["ci"]["expected_reward"]
    assert lo < 0.6 < hi and hi - lo < 0.05


@pytest.mark.parametrize("tails", [True, False])
def test_a_bootstrap_resample_is_the_batchs_sample_reweighted_by_its_episodes_copies(tails):
    """Each resample's measures from the batch's one sample, reweighted (`evaluation.measured`), equal
    those of the resampled episodes built and measured as `risk.measures` measures any batch: ties,
    early ends and absorbing tails included, to float32 rounding."""
    from rewardrisk.evaluation import measured
    from rewardrisk.risk import measures as m
    from rewardrisk.risk.summary import episode_returns

    rng = np.random.default_rng(3)
    n, t_max, b, gamma = 12, 40, 64, 0.97
    rewards = jnp.asarray(np.round(rng.normal(1.0, 1.0, (n, t_max)) * 2) / 2, jnp.float32)  # ties
    lengths = jnp.asarray(rng.integers(5, t_max + 1, n)) if tails else None
    episodes = measured.EpisodeBatch(rewards, lengths, jnp.full(n, -0.5, jnp.float32) if tails else None)
    alphas = jnp.asarray([0.05, 0.1, 0.3, 0.5, 1.0], jnp.float32)
    indices = jnp.asarray(measured.bootstrap_indices(n, b, 0))
    r, w = measured._sample(episodes, gamma, t_max)
    counts = measured._counts(indices, n, w.dtype)
    assert counts.sum(-1).tolist() == [n] * b and counts[0, 2] == np.sum(np.asarray(indices[0]) == 2)
    ws = measured._resampled_weights(w, counts, t_max, tails)
    built = jax.tree.map(lambda x: None if x is None else x[indices], episodes)  # [B, N, ...]
    rs, wb = measured._sample(built, gamma, t_max)
    np.testing.assert_allclose(
        measured.resampled_rcvar(r, ws, alphas), m.rcvar(rs[:, None], wb[:, None], alphas[None]), atol=2e-6
    )
    for measure in (m.expected_reward, m.rmad, m.volatility):
        np.testing.assert_allclose(measure(jnp.broadcast_to(r, ws.shape), ws), measure(rs, wb), atol=2e-6)
    g = episode_returns(rewards, gamma, lengths, t_max, episodes.tail_reward)
    g_built = episode_returns(built.rewards, gamma, built.lengths, t_max, built.tail_reward)
    np.testing.assert_allclose(counts @ g / n, m.return_mean(g_built), rtol=1e-6)


def test_deterministic_actor_uses_the_mean():
    config = paper_config("bandit", "ppo")
    trainer = Trainer(config)
    params = trainer.policy.init(jax.random.PRNGKey(0), 2)
    act = actor(trainer.policy, params, deterministic=True)
    obs = jnp.array([1.0, 1.0])
    np.testing.assert_allclose(act(jax.random.PRNGKey(1), obs), act(jax.random.PRNGKey(2), obs))
    np.testing.assert_allclose(act(jax.random.PRNGKey(1), obs), [0.8], atol=0.05)  # docs/math.md §6 mean bias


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
    code, out, err = run(
        capsys,
        "train",
        "--env",
        "bandit",
        "--algo",
        "rmad-ppo",
        "--lam",
        "0.3",
        "--lam",
        "0.5",
        "--steps",
        "2000",
        "--seeds",
        "2",
        "--out",
        str(tmp_path),
        "--json",
        "--no-progress",
        "--eval-episodes",
        "200",
        "--tensorboard",
        str(tmp_path / "tb"),
    )
    assert code == 0, err
    rows = json.loads(out)
    assert len(rows) == 4 and {r["seed"] for r in rows} == {0, 1}
    assert all(
        {"objective", "stochastic_objective", "J", "rmad", "mean_action", "exact_objective"} <= set(r) for r in rows
    )
    for r in rows:  # the fixed-noise policy's own optimum, mu*, and the trained policy's gap to it
        assert r["stochastic_gap"] == pytest.approx(r["stochastic_optimum"] - r["stochastic_exact_objective"])
        assert r["stochastic_gap"] >= 0.0 and 0.0 <= r["stochastic_optimal_action"] < 1.0
    frame = pd.read_parquet(tmp_path / "metrics.parquet")
    assert len(frame) == 4 * 5 and {"level", "seed", "iteration", "J", "kl"} <= set(frame.columns)
    assert (frame.target_objective == frame.objective).all()  # no curriculum: the target is every level
    assert len(list((tmp_path / "policies").glob("*.npz"))) == 4
    assert json.loads((tmp_path / "evaluation.json").read_text())["runs"] == rows
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "metrics.csv"), frame, check_dtype=False)
    from test_host import tensorboard_events

    runs = sorted(p.name for p in (tmp_path / "tb").iterdir())
    assert runs == [f"rmad-ppo_level{lv}_seed{s}" for lv in (0.3, 0.5) for s in (0, 1)]
    logged: dict = {}
    for event in tensorboard_events(tmp_path / "tb" / "rmad-ppo_level0.5_seed1"):
        for value in event.summary.value:
            logged.setdefault(value.tag, []).append((event.step, value.simple_value))
    curve = frame[(frame.level == 0.5) & (frame.seed == 1)]
    assert logged["train/J"] == [(400 * (i + 1), float(np.float32(j))) for i, j in enumerate(curve.J)]
    target = [(400 * (i + 1), float(np.float32(v))) for i, v in enumerate(curve.target_objective)]
    assert logged["train/target_objective"] == target
    assert {v for _, v in logged["train/level"]} == {0.5} and all(v > 0 for _, v in logged["train/steps_per_second"])


def test_cli_optimum(capsys):
    code, out, err = run(
        capsys, "optimum", "--env", "bandit", "--algo", "rmad-ppo", "--lam", "0.58", "--episodes", "2000", "--json"
    )
    assert code == 0, err
    row = json.loads(out)["optimum"][0]
    assert row["exact_action"] == pytest.approx(0.236, abs=0.002)


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--env", "moon", "--algo", "ppo", "--out", "x"], "valid: bandit"),
        (["train", "--env", "bandit", "--algo", "sac", "--out", "x"], "valid: ppo, trpo"),
        (
            ["train", "--env", "bandit", "--algo", "rmad-ppo", "--alpha", "0.5", "--out", "x"],
            "takes --lam, not --alpha",
        ),
        (
            ["train", "--env", "bandit", "--algo", "ppo", "--lam", "0.5", "--out", "x"],
            "is risk-neutral and takes no risk level, not --lam",
        ),
        (["train", "--env", "bandit", "--algo", "rcvar-ppo", "--out", "x"], "needs its risk level: --alpha"),
        (
            ["train", "--env", "bandit", "--algo", "rcvar-ppo", "--alpha", "1.5", "--out", "x"],
            r"alpha must lie in \(0, 1\]",
        ),
        (["train", "--env", "bandit", "--algo", "trvo", "--beta", "-1", "--out", "x"], "beta must be >= 0"),
        (
            ["train", "--env", "bandit", "--algo", "trvo", "--beta", "1", "--seeds", "0", "--out", "x"],
            "--seeds must be >= 1",
        ),
        (["optimum", "--env", "garden2", "--algo", "trvo", "--beta", "1"], "valid: bandit"),
        (
            ["--devices", "0", "train", "--env", "bandit", "--algo", "ppo", "--out", "x"],
            r"--devices.*0 is not in the range x>=1",
        ),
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


def test_cli_train_curriculum_no_offset_and_n_envs_reach_training(capsys, tmp_path):
    """alpha_k = 0.5^(k / tau) (1 - alpha) + alpha with tau 2 and alpha 0.2, by hand; the batch of
    400 runs on 4 envs of 100 steps; the transformed reward has no rho offset; --gamma and --set
    (a TrainConfig field, a policy update's) reach the config."""
    code, out, err = run(
        capsys,
        "train",
        "--env",
        "bandit",
        "--algo",
        "rcvar-trpo",
        "--alpha",
        "0.2",
        "--steps",
        "2000",
        "--curriculum-tau",
        "2",
        "--no-offset",
        "--n-envs",
        "4",
        "--gamma",
        "0.9",
        "--set",
        "vf_iters=5",
        "--set",
        "gae-lambda=0.9",
        "--out",
        str(tmp_path),
        "--json",
        "--no-progress",
        "--eval-episodes",
        "100",
    )
    assert code == 0, err
    frame = pd.read_parquet(tmp_path / "metrics.parquet")
    by_hand = [1.0, 0.5**0.5 * 0.8 + 0.2, 0.6, 0.5**1.5 * 0.8 + 0.2, 0.4]
    np.testing.assert_allclose(frame.alpha.to_numpy(), by_hand, rtol=1e-6)
    config = json.loads((tmp_path / "evaluation.json").read_text())["config"]
    assert (config["offset"], config["n_envs"], config["curriculum_tau"]) == (False, 4, 2.0)
    assert (config["gamma"], config["gae_lambda"], config["update"]["vf_iters"]) == (0.9, 0.9, 5)
    leaves, meta = checkpoint.load_arrays(tmp_path / "training.npz")
    trainer = Trainer(checkpoint_config(meta))
    assert trainer.n_envs == 4 and trainer.n_steps == 100
    obs_leaves = [x for x in leaves if x.shape == (1, 4, 2)]  # [runs, envs, observation]
    assert obs_leaves, [x.shape for x in leaves]


def checkpoint_config(meta):
    from rewardrisk.training import TrainConfig

    return TrainConfig.from_dict(meta["config"])


def test_checkpoint_whose_arrays_do_not_fit_its_config_is_refused(tmp_path):
    config = paper_config("bandit", "ppo")
    policy = Trainer(config).policy
    params = policy.init(jax.random.PRNGKey(0), 2)
    params["log_std"] = jnp.zeros(3)  # the bandit's action has one dimension, not three
    checkpoint.save_policy(tmp_path / "p.npz", config, 0.0, 0, params)
    with pytest.raises(RewardRiskError, match="p.npz: its arrays do not match this configuration"):
        checkpoint.load_policy(tmp_path / "p.npz")


def test_cli_train_json_stdout_is_one_document_and_progress_goes_to_stderr(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rewardrisk.cli",
            "train",
            "--env",
            "bandit",
            "--algo",
            "rcvar-ppo",
            "--alpha",
            "0.5",
            "--steps",
            "800",
            "--out",
            str(tmp_path),
            "--json",
            "--eval-episodes",
            "50",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(proc.stdout)  # nothing but the JSON document
    assert [r["level"] for r in rows] == [0.5]
    assert "steps" in proc.stderr  # the progress bar
