"""What every figure shares: its data as plain JSON numbers, and pyplot-free drawing (panels,
labels, saving).

Figures are `matplotlib.figure.Figure` objects on an Agg canvas: no pyplot, so no backend is
chosen for the user's process (`matplotlib.use`) and no figure outlives its drawing.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.io import atomic_write_bytes


def subplots(rows: int = 1, cols: int = 1, *, figsize, squeeze: bool = True, **kwargs):
    """`pyplot.subplots` without pyplot: -> (figure, axes), laid out by matplotlib's constrained layout."""
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)  # its canvas: renders and saves without a GUI
    return fig, fig.subplots(rows, cols, squeeze=squeeze, **kwargs)


def save(fig, directory: Path, name: str, formats: tuple[str, ...] = ("png", "pdf")) -> list[Path]:
    """DIRECTORY/<name>.png and .pdf (or `formats`), each written atomically."""
    paths = []
    for fmt in formats:
        buffer = io.BytesIO()
        fig.savefig(buffer, format=fmt, dpi=110, bbox_inches="tight")
        path = directory / f"{name}.{fmt}"
        data = buffer.getvalue()
        atomic_write_bytes(path, lambda f, data=data: f.write(data))
        paths.append(path)
    return paths


def jsonable(value):
    """`value` with numpy arrays and scalars as lists and Python numbers: a figure's data as JSON holds it."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def mean_std_curve(store: ResultsStore, runs, column) -> dict:
    """{steps, mean, std, low, high} of a metric over the runs (seeds) against env steps; low and high
    bound the band drawn, mean -/+ std (in the metric's own precision)."""
    steps, mean, std = mean_std(store, runs, column)
    band = {"low": (mean - std).tolist(), "high": (mean + std).tolist()}
    return {"steps": steps.tolist(), "mean": mean.tolist(), "std": std.tolist(), **band}


def finished(store: ResultsStore):
    runs = [r for r in store.runs() if store.is_done(r)]
    if not runs:
        raise RewardRiskError(f"{store.root}: no finished runs to plot yet")
    return runs


def by_algo(runs):
    out: dict[str, list] = {}
    for r in runs:
        out.setdefault(r.algo, []).append(r)
    return out


def levels_of(runs):
    return sorted({r.level for r in runs}, key=lambda v: -1 if v is None else v)


def level_label(run_or_algo, level):
    risk = run_or_algo.risk_param
    return f"{risk}={level:g}" if risk else "risk-neutral"


def panel_grid(n: int, width=4.2, height=3.2):
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def style_axes(ax, title, xlabel, ylabel, legend=True) -> None:
    if title:
        ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if legend:
        ax.legend(fontsize=8)


def mean_std(store, runs, column):
    frames = [store.metrics(r) for r in runs]
    values = np.stack([f[column].to_numpy() for f in frames])
    return frames[0]["env_steps"].to_numpy(), values.mean(0), values.std(0)
