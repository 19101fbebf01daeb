"""The tabular grid-worlds (Garden, Bridge): their fixed policies exactly, and their layout (each as
`<name>_data(env)`, then the drawing `<name>(data)`)."""

from __future__ import annotations

import numpy as np
from matplotlib.colors import to_rgb
from matplotlib.patches import Patch

from rewardrisk.envs.grid import CELL_NAMES
from rewardrisk.evaluation.optimum import exact_policy_values
from rewardrisk.experiments.figures.common import style_axes, subplots

COLOURS = {
    ".": "#f4f1e8",
    "-": "#c8a27a",
    "=": "#e0b050",
    "S": "#9ec5e8",
    "G": "#6cc070",
    "#": "#3c8d3c",
    "~": "#50607a",
}


FIXED_POLICY_SWEEPS = (
    ("lam", np.linspace(0, 4, 161), "rmad-ppo", "Mean-RMAD"),
    ("alpha", np.linspace(0.005, 1, 200), "rcvar-ppo", "RCVaR"),
    ("beta", np.linspace(0, 5, 101), "trvo", "Mean-Volatility"),
)


def fixed_policies_data(env) -> dict:
    """An env with named fixed policies (Garden, Bridge): each one's exact Mean-RMAD against lam,
    RCVaR against alpha and Mean-Volatility against beta."""
    sweeps = []
    for param, grid, algo, title in FIXED_POLICY_SWEEPS:
        names, values = exact_policy_values(env, algo, grid)
        sweeps.append({"param": param, "title": title, "levels": grid, "policies": dict(zip(names, values.T))})
    return {"env": env.name, "sweeps": sweeps}


def fixed_policies(data: dict):
    fig, axes = subplots(1, 3, figsize=(13, 3.8))
    for ax, sweep in zip(axes, data["sweeps"]):
        for name, values in sweep["policies"].items():
            ax.plot(sweep["levels"], values, label=name)
        if sweep["param"] == "lam":
            ax.axvline(0.5, color="k", ls=":", lw=1, label="lam = 1/2 (coherent below)")
        style_axes(ax, f"{sweep['title']} of the fixed policies", sweep["param"], sweep["title"])
    fig.suptitle(f"{data['env']}: exact evaluation of the fixed policies", fontsize=10)
    return fig


def layout_data(env) -> dict:
    """A grid-world's cells (one string per row) and each fixed policy's intended route from the start."""
    routes = {name: [list(cell) for cell in cells] for name, cells in env.routes().items()}
    return {"env": env.name, "rows": ["".join(row) for row in env.grid], "routes": routes}


def layout(data: dict):
    """A picture of a grid-world, its key, and each fixed policy's intended route from the start."""
    grid = np.array([list(row) for row in data["rows"]])
    picture = np.array([[to_rgb(COLOURS.get(c, "#ffffff")) for c in row] for row in grid])
    fig, ax = subplots(figsize=(max(0.6 * grid.shape[1] + 1.0, 6.5), 0.6 * grid.shape[0] + 2.6))
    ax.imshow(picture)
    for (r, c), ch in np.ndenumerate(grid):
        ax.text(c, r, ch, ha="center", va="center", fontsize=8, color="0.2")
    routes = []
    for i, (name, cells) in enumerate(data["routes"].items()):
        shift = 0.12 * (i - 1)  # side by side where routes share cells
        routes += ax.plot(
            [c + shift for _, c in cells],
            [r + shift for r, _ in cells],
            marker="o",
            ms=3,
            lw=1.5,
            color=f"C{i}",
            label=f"route: {name}",
        )
    cells = [
        Patch(facecolor=COLOURS[ch], edgecolor="0.5", label=f"{ch}  {CELL_NAMES[ch]}") for ch in COLOURS if ch in grid
    ]
    ax.set_xticks([])
    ax.set_yticks([])
    fig.legend(handles=cells + routes, fontsize=8, loc="outside lower center", ncols=2)
    fig.suptitle(
        f"{data['env']}: layout and the fixed policies' intended routes\n(a move stops at the border)", fontsize=9
    )
    return fig
