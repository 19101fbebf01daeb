"""Checkpoints as data (`rewardrisk.io` arrays files, written atomically): the
training state between chunks, and trained policies. The structure comes back
from a template built from the stored config, so nothing is unpickled.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from rewardrisk import envs
from rewardrisk.errors import RewardRiskError
from rewardrisk.io import load_arrays, restore_tree, save_arrays
from rewardrisk.rl.host_rollout import ObsNorm, init_obs_norm
from rewardrisk.rl.trained import TrainedPolicy
from rewardrisk.training.config import TrainConfig, same_config
from rewardrisk.training.trainer import make_policy

TRAINING_FILE = "training.npz"


# --- training state, between chunks --------------------------------------------------


def save_training(
    directory,
    config,
    levels,
    seeds,
    state,
    iterations_done: int,
    history: list[dict],
    algorithm: str | None = None,
    file: str = TRAINING_FILE,
) -> None:
    metrics = {k: np.concatenate([h[k] for h in history], axis=1) for k in history[0]} if history else {}
    meta = {
        "config": config.to_dict(),
        "levels": np.asarray(levels).tolist(),
        "seeds": np.asarray(seeds).tolist(),
        "iterations_done": iterations_done,
        "metric_names": sorted(metrics),
        "algorithm": algorithm or config.algo,
    }
    save_arrays(Path(directory) / file, (state, [metrics[k] for k in sorted(metrics)]), meta)


def load_training(directory, config, levels, seeds, algorithm: str | None = None, file: str = TRAINING_FILE):
    """The saved training of exactly this config/levels/seeds (and algorithm), or None if there is none."""
    path = Path(directory) / file
    if not path.exists():
        return None
    leaves, meta = load_arrays(path)
    same = (
        same_config(meta["config"], config)
        and np.allclose(meta["levels"], levels)
        and meta["seeds"] == np.asarray(seeds).tolist()
        and meta.get("algorithm", config.algo) == (algorithm or config.algo)
    )
    if not same:
        raise RewardRiskError(f"{path}: a checkpoint of another training is there; use another directory")
    return leaves, meta


def restore_state(template_state, resumed):
    leaves, meta = resumed
    names = meta["metric_names"]
    n_state = len(jax.tree.leaves(template_state))
    state = restore_tree(template_state, leaves[:n_state])
    metrics = dict(zip(names, leaves[n_state:]))
    return state, meta["iterations_done"], [metrics] if metrics else []


# --- a trained policy, for evaluation --------------------------------------------------


def save_policy(path, config, level: float, seed: int, policy_params, obs_norm=None) -> None:
    """A trained policy; `obs_norm` (host envs) the observation statistics it was trained with."""
    meta = {"config": config.to_dict(), "level": float(level), "seed": int(seed), "obs_norm": obs_norm is not None}
    save_arrays(path, (policy_params, obs_norm) if obs_norm is not None else policy_params, meta)


def load_policy(path, env=None):
    """-> (config, level, seed, `TrainedPolicy`); `env` stands in for a user's env that has no name."""
    leaves, meta = load_arrays(path)
    try:
        config = TrainConfig.from_dict(meta["config"])
    except RewardRiskError as err:
        raise RewardRiskError(f"{path}: {err}") from None
    env = env if env is not None else envs.make(config.env, **config.env_kwargs)
    network = make_policy(env.action_space, config)
    template = network.init(jax.random.PRNGKey(0), env.observation_size)
    if meta.get("obs_norm"):
        template = (template, init_obs_norm(env.observation_size))
    tree = restore_tree(template, leaves, str(path))
    params, obs_norm = tree if meta.get("obs_norm") else (tree, None)
    if obs_norm is not None:
        obs_norm = ObsNorm(*(np.asarray(x, np.float64) for x in obs_norm))
    return config, meta["level"], meta["seed"], TrainedPolicy.of(env, network, params, obs_norm)
