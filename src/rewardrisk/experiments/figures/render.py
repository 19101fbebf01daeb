"""Drawing a sweep's figures into files: each one's data as JSON, then its PNG and PDF."""

from __future__ import annotations

import json
from pathlib import Path

from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.figures import FIGURES, NAMES, figures_for, not_for
from rewardrisk.experiments.figures.common import jsonable, save
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.io import atomic_write_text


def figure(name: str, store: ResultsStore):
    """-> (data, matplotlib Figure) of figure `name` of the sweep in `store`."""
    spec = FIGURES[name]
    data = jsonable(spec.gathering()(store.env if spec.of_env else store))
    return data, spec.drawing()(data)


def plot(kind: str, results_dir, out_dir=None) -> list[Path]:
    """Draw one figure (or "all") of the sweep in `results_dir`; returns the image files written
    (beside each, its data: <name>.json)."""
    if kind != "all" and kind not in FIGURES:
        raise RewardRiskError(f"unknown figure {kind!r}; valid: all, {', '.join(NAMES)}")
    store = ResultsStore(results_dir)
    directory = Path(out_dir) if out_dir else store.root / "figures"
    names = figures_for(store.env)  # the env built once, with the sweep's env_kwargs
    if kind != "all" and kind not in names:
        raise not_for(kind, store.config()["config"]["env"])
    paths = []
    for name in names if kind == "all" else (kind,):
        data, fig = figure(name, store)
        atomic_write_text(directory / f"{name}.json", json.dumps(data))
        paths += save(fig, directory, name)
    return paths
