"""The trading task: the trained policies' positions on the validation days."""

from __future__ import annotations

import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.patches import Patch

from rewardrisk.experiments.figures import not_for
from rewardrisk.experiments.figures.common import by_algo, finished, level_label, levels_of, panel_grid
from rewardrisk.experiments.store import ResultsStore

POSITION_COLOURS = (("short", "#d6604d"), ("flat", "#f0f0f0"), ("long", "#4393c3"))


def action_map_data(store: ResultsStore) -> dict:
    """Per algorithm and risk level (its first seed): the deterministic policy's position (-1 short,
    0 flat, 1 long) on each validation day at each decision time, and its share of flat decisions."""
    panels = []
    for runs in by_algo(finished(store)).values():
        for level in levels_of(runs):
            run = next(r for r in runs if r.level == level)
            panels.append((run, level, store.result(run)))
    if "action_map" not in panels[0][2]:
        raise not_for("action-map", store.config()["config"]["env"])
    table = panels[0][2]["action_map"]
    return {
        "sweep": store.root.name,
        "dates": table["dates"],
        "times": table["times"],
        "panels": [
            {
                "title": f"{run.algo} {level_label(run, level)}",
                "flat_share": ev["flat_share"],
                "positions": ev["action_map"]["positions"],
            }
            for run, level, ev in panels
        ],
    }


def action_map(data: dict):
    """Validation days x time of day, coloured by the position; one panel per algorithm and level."""
    dates, times = data["dates"], data["times"]
    n_days, n_times = len(dates), len(times)
    fig, axes = panel_grid(len(data["panels"]), width=4.4, height=max(2.6, 0.07 * n_days + 1.2))
    cmap = ListedColormap([c for _, c in POSITION_COLOURS])
    cmap.set_bad("white")
    for ax, panel in zip(axes, data["panels"]):
        picture = np.full((n_days, n_times), np.nan)
        for d, positions in enumerate(panel["positions"]):
            picture[d, : len(positions)] = positions
        ax.imshow(np.ma.masked_invalid(picture), cmap=cmap, vmin=-1.5, vmax=1.5, aspect="auto", interpolation="nearest")
        ticks = np.linspace(0, n_times - 1, min(6, n_times)).round().astype(int)
        ax.set_xticks(ticks, [times[t] for t in ticks], fontsize=7)
        rows = np.linspace(0, n_days - 1, min(8, n_days)).round().astype(int)
        ax.set_yticks(rows, [dates[d] for d in rows], fontsize=7)
        ax.set_title(f"{panel['title']}: flat {panel['flat_share']:.0%}", fontsize=8)
        ax.set_xlabel("time of day (decision)", fontsize=8)
        ax.set_ylabel("validation day", fontsize=8)
    fig.legend(
        handles=[Patch(facecolor=c, edgecolor="0.5", label=n) for n, c in POSITION_COLOURS],
        loc="outside lower center",
        ncols=3,
        fontsize=8,
    )
    fig.suptitle(
        f"positions of the trained deterministic policies on the validation days ({data['sweep']})", fontsize=10
    )
    return fig
