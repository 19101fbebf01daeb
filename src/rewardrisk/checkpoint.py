"""Checkpoints as data: npz arrays plus a JSON header, written atomically.

Each file holds the flattened leaves of a pytree (`leaf_0`, `leaf_1`, ...) and a
`meta` entry with a JSON string; structure comes back from a template built
from the stored config, so nothing is unpickled (`allow_pickle=False`).
Writes go to a temporary file in the same folder, then `os.replace`.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rewardrisk.errors import RewardRiskError

FORMAT = 1
TRAINING_FILE = "training.npz"


def atomic_write_bytes(path: str | Path, write) -> None:
    """Call write(file_object) on a temp file beside `path`, then rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def save_arrays(path: str | Path, tree: Any, meta: dict) -> None:
    leaves = jax.tree.leaves(tree)
    arrays = {f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["meta"] = np.frombuffer(json.dumps({**meta, "format": FORMAT, "n_leaves": len(leaves)}).encode(), np.uint8)
    atomic_write_bytes(path, lambda f: np.savez(f, **arrays))


def load_arrays(path: str | Path) -> tuple[list[np.ndarray], dict]:
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(data["meta"].tobytes().decode())
            leaves = [data[f"leaf_{i}"] for i in range(meta["n_leaves"])]
    except (OSError, KeyError, ValueError) as err:
        raise RewardRiskError(f"{path}: not a rewardrisk checkpoint ({err})") from None
    return leaves, meta


def restore_tree(template: Any, leaves: list[np.ndarray], source: str = "checkpoint") -> Any:
    treedef = jax.tree.structure(template)
    expected = jax.tree.leaves(template)
    if len(leaves) != len(expected) or any(np.shape(a) != np.shape(b) for a, b in zip(leaves, expected)):
        raise RewardRiskError(f"{source}: its arrays do not match this configuration")
    return jax.tree.unflatten(treedef, [np.asarray(a, np.asarray(b).dtype) for a, b in zip(leaves, expected)])


# --- training state, between chunks --------------------------------------------------


def save_training(directory, config, levels, seeds, state, iterations_done: int, history: list[dict]) -> None:
    metrics = {k: np.concatenate([h[k] for h in history], axis=1) for k in history[0]} if history else {}
    meta = {"config": config.to_dict(), "levels": np.asarray(levels).tolist(), "seeds": np.asarray(seeds).tolist(),
            "iterations_done": iterations_done, "metric_names": sorted(metrics)}  # fmt: skip
    save_arrays(Path(directory) / TRAINING_FILE, (state, [metrics[k] for k in sorted(metrics)]), meta)


def load_training(directory, config, levels, seeds):
    """The saved training of exactly this config/levels/seeds, or None if there is none."""
    path = Path(directory) / TRAINING_FILE
    if not path.exists():
        return None
    leaves, meta = load_arrays(path)
    same = (meta["config"] == json.loads(json.dumps(config.to_dict()))
            and np.allclose(meta["levels"], levels) and meta["seeds"] == np.asarray(seeds).tolist())  # fmt: skip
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


def save_policy(path, config, level: float, seed: int, policy_params) -> None:
    meta = {"config": config.to_dict(), "level": float(level), "seed": int(seed)}
    save_arrays(path, policy_params, meta)


def load_policy(path):
    """-> (config, level, seed, policy, params)."""
    from rewardrisk import envs
    from rewardrisk.train import TrainConfig, make_policy

    leaves, meta = load_arrays(path)
    config = TrainConfig.from_dict(meta["config"])
    env = envs.make(config.env, **config.env_kwargs)
    policy = make_policy(env, config)
    template = policy.init(jax.random.PRNGKey(0), env.observation_size)
    return config, meta["level"], meta["seed"], policy, restore_tree(template, leaves, str(path))
