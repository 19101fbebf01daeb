"""Drawing a sweep's figures into files."""

from __future__ import annotations

from pathlib import Path

from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.figures import FIGURES, NAMES, figures_for, not_for
from rewardrisk.experiments.figures.common import save
from rewardrisk.experiments.store import ResultsStore


def plot(kind: str, results_dir, out_dir=None) -> list[Path]:
    """Draw one figure (or "all") of the sweep in `results_dir`; returns the files written."""
    if kind != "all" and kind not in FIGURES:
        raise RewardRiskError(f"unknown figure {kind!r}; valid: all, {', '.join(NAMES)}")
    store = ResultsStore(results_dir)
    directory = Path(out_dir) if out_dir else store.root / "figures"
    env = store.env  # built once, with the sweep's env_kwargs
    names = figures_for(env)
    if kind != "all" and kind not in names:
        raise not_for(kind, store.config()["config"]["env"])
    paths = []
    for name in names if kind == "all" else (kind,):
        spec = FIGURES[name]
        paths += save(spec.drawing()(env if spec.of_env else store), directory, name)
    return paths
