"""Envs whose episodes can end early (the robots): fall rates, episode lengths, velocity."""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps

from rewardrisk.experiments.figures import not_for
from rewardrisk.experiments.figures.common import by_algo, finished, level_label, levels_of, subplots
from rewardrisk.experiments.store import ResultsStore

FALL_PANELS = (
    ("termination_rate", "fall rate (episodes that terminate)"),
    ("episode_length", "episode length (steps)"),
    ("forward_velocity", "mean forward velocity"),
)


def fall_rates_data(store: ResultsStore) -> dict:
    """Per algorithm and level: each seed's fall rate (episodes that terminate), episode length and,
    where the env reports it, mean forward velocity, on the validation episodes."""
    groups = by_algo(finished(store))
    bars = [
        (algo, level, [store.result(r) for r in runs if r.level == level])
        for algo, runs in groups.items()
        for level in levels_of(runs)
    ]
    if "termination_rate" not in bars[0][2][0]:
        raise not_for("fall-rates", store.config()["config"]["env"])
    panels = [(key, label) for key, label in FALL_PANELS if key in bars[0][2][0]]
    return {
        "sweep": store.root.name,
        "panels": [{"key": key, "label": label} for key, label in panels],
        "bars": [
            {
                "algo": algo,
                "label": f"{algo}\n{level_label(groups[algo][0], level)}",
                "seeds": {key: [ev[key] for ev in evs] for key, _ in panels},
            }
            for algo, level, evs in bars
        ],
    }


def fall_rates(data: dict):
    """Bars: the mean over seeds; dots: the seeds."""
    panels, bars = data["panels"], data["bars"]
    fig, axes = subplots(
        len(panels),
        1,
        figsize=(max(6.0, 0.45 * len(bars) + 2), 2.4 * len(panels)),
        squeeze=False,
        sharex=True,
    )
    algos = list(dict.fromkeys(bar["algo"] for bar in bars))
    colours = {algo: colormaps["tab10"](i % 10) for i, algo in enumerate(algos)}
    x = np.arange(len(bars))
    for ax, panel in zip(axes[:, 0], panels):
        for i, bar in enumerate(bars):
            values = bar["seeds"][panel["key"]]
            ax.bar(i, np.mean(values), color=colours[bar["algo"]], alpha=0.6)
            ax.plot(np.full(len(values), i), values, "k.", ms=4)
        ax.set_ylabel(panel["label"], fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].set_ylim(0, 1.05)
    axes[-1, 0].set_xticks(x, [bar["label"] for bar in bars], rotation=60, ha="right", fontsize=7)
    fig.suptitle(
        f"falls of the trained deterministic policies on the validation episodes ({data['sweep']})", fontsize=10
    )
    return fig
