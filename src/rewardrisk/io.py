"""Files that are never half-written: atomic writes (temp file, then rename), Parquet
tables, and arrays-plus-JSON files (npz, no pickle).

An arrays file holds the flattened leaves of a pytree (`leaf_0`, `leaf_1`, ...)
and a `meta` entry with a JSON string; the structure comes back from a template,
so nothing is unpickled (`allow_pickle=False`).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd

from rewardrisk.errors import RewardRiskError

FORMAT = 1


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


def write_parquet(path: str | Path, frame: pd.DataFrame) -> None:
    buffer = io.BytesIO()
    frame.to_parquet(buffer, index=False)
    atomic_write_bytes(path, lambda f: f.write(buffer.getvalue()))
