"""Train a grid of risk levels x seeds, evaluate each trained policy, write files.

Files in the output directory (all written atomically):
  metrics.parquet   per (level, seed, iteration) training metrics
  evaluation.json   per (level, seed) the deterministic policy's evaluation
  policies/*.npz    one checkpoint per (level, seed), loadable by checkpoint.load_policy
  training.npz      the whole runner state, to resume an interrupted training
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Sequence

import jax
import numpy as np
import pandas as pd

from rewardrisk import checkpoint, envs
from rewardrisk.envs.bandit import closed_form_objective
from rewardrisk.evaluate import evaluate_episodes, policy_actor, rollout_episodes
from rewardrisk.occupancy import episode_sample
from rewardrisk.train import TrainResult, Trainer, paper_config, train


def metrics_frame(result: TrainResult) -> pd.DataFrame:
    """Long format: one row per (level, seed, iteration)."""
    n_levels, n_seeds, n_iter = result.metrics["J"].shape
    index = pd.MultiIndex.from_product([result.levels, result.seeds, np.arange(n_iter)], names=["level", "seed", "iteration"])
    return pd.DataFrame({k: v.reshape(-1) for k, v in result.metrics.items()}, index=index).reset_index()


def write_parquet(path: Path, frame: pd.DataFrame) -> None:
    buffer = io.BytesIO()
    frame.to_parquet(buffer, index=False)
    checkpoint.atomic_write_bytes(path, lambda f: f.write(buffer.getvalue()))


def evaluate_result(result: TrainResult, eval_episodes: int, seed: int = 12345) -> list[dict]:
    """Every run's policy on `eval_episodes` validation episodes: the deterministic
    one (mean / most likely action) in full, and the stochastic one's objective."""
    trainer = Trainer(result.config)
    env, algo, policy = trainer.env, trainer.algo, trainer.policy
    keys = jax.random.split(jax.random.PRNGKey(seed), len(result.levels) * len(result.seeds))

    def run(params, key, deterministic):
        return rollout_episodes(env, policy_actor(policy, params, deterministic), key, eval_episodes)

    rewards, lengths, _ = jax.jit(jax.vmap(lambda p, k: run(p, k, True)))(result.state.policy_params, keys)
    sto_rewards, sto_lengths, _ = jax.jit(jax.vmap(lambda p, k: run(p, k, False)))(result.state.policy_params, keys)
    rows = []
    for i, level in enumerate(result.levels):
        for j, seed_ in enumerate(result.seeds):
            run_index = i * len(result.seeds) + j
            objective = algo.make_objective(float(level))
            alpha = getattr(objective, "alpha", result.config.metric_alpha)
            ev = evaluate_episodes(np.asarray(rewards[run_index]), np.asarray(lengths[run_index]), trainer.gamma,
                                   horizon=env.horizon, absorbing_reward=env.absorbing_reward, objective=objective,
                                   alphas=sorted({float(alpha), 0.1, 0.5, 1.0}), n_bootstrap=200)  # fmt: skip
            row = {"level": float(level) if algo.risk_param else None, "seed": int(seed_),
                   "objective": ev["objective"], "objective_ci": ev["ci"]["objective"],
                   "J": ev["expected_reward"], "rmad": ev["rmad"], "volatility": ev["volatility"],
                   f"rcvar_{alpha:g}": ev["rcvar"][f"{alpha:g}"], "return_mean": ev["return_mean"],
                   "stochastic_objective": float(objective.value(*episode_sample(
                       sto_rewards[run_index], trainer.gamma, lengths=sto_lengths[run_index], horizon=env.horizon,
                       absorbing_reward=env.absorbing_reward)))}  # fmt: skip
            if env.name == "bandit":
                params = result.policy_params(i, j)
                obs = env.observe(env.reset(jax.random.PRNGKey(0))[1])
                action = float(np.clip(policy.mode(policy.distribution(params, obs))[0], -1, 1))
                row["mean_action"] = abs(action)
                row["exact_objective"] = float(closed_form_objective(action, algo.objective, float(level)))
            rows.append(row)
    return rows


def train_and_evaluate(env: str, algo: str, levels: Sequence[float] | None, seeds: Sequence[int], out_dir,
                       *, overrides: dict | None = None, eval_episodes: int = 2000, progress: bool = True) -> list[dict]:  # fmt: skip
    out = Path(out_dir)
    config = paper_config(envs.ALIASES.get(env, env), algo, **(overrides or {}))
    result = train(config, levels, list(seeds), progress=progress, checkpoint_dir=out)
    write_parquet(out / "metrics.parquet", metrics_frame(result))
    for i, level in enumerate(result.levels):
        for j, seed in enumerate(result.seeds):
            name = f"{algo}_level{level:g}_seed{seed}.npz"
            checkpoint.save_policy(out / "policies" / name, config, float(level), int(seed), result.policy_params(i, j))
    rows = evaluate_result(result, eval_episodes)
    checkpoint.atomic_write_text(out / "evaluation.json", json.dumps(
        {"config": config.to_dict(), "levels": result.levels.tolist(), "seeds": result.seeds.tolist(),
         "train_seconds": result.wall_time, "runs": rows}, indent=2))  # fmt: skip
    return rows
