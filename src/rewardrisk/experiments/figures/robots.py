"""Envs whose episodes can end early (the robots): fall rates, episode lengths, velocity; and their gait."""

from __future__ import annotations

import base64

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments import gait as gait_films
from rewardrisk.experiments.figures import not_for
from rewardrisk.experiments.figures.common import by_algo, finished, level_label, levels_of, subplots
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.training import checkpoint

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


# the algorithm whose most risk-neutral and most risk-averse levels the gait figure films (the paper's first)
GAIT_ALGORITHMS = ("rmad-trpo", "rmad-ppo", "rcvar-trpo", "rcvar-ppo", "trvo", "mvpi-ppo")
GAIT_FRAMES = 8


def gait_ends(runs) -> tuple[float, float]:
    """(most risk-neutral, most risk-averse) of the runs' levels: alpha near 1 is neutral, lam and beta 0."""
    levels = levels_of(runs)
    neutral_first = sorted(levels, reverse=runs[0].risk_param == "alpha")
    return neutral_first[0], neutral_first[-1]


def gait_data(store: ResultsStore) -> dict:
    """The first of `GAIT_ALGORITHMS` the sweep has at two levels or more, at its most risk-neutral and
    most risk-averse level (RMAD-TRPO at lam 0 and 0.5 on the Hopper, as in the paper): each level's
    first seed's deterministic policy filmed on evaluation episode 0 (`experiments.gait`), as a
    filmstrip's frames and the whole animation (base64 PNG and GIF), with its J, RMAD and fall rate."""
    env = store.env
    if not (env.renders and env.ends_early):
        raise not_for("gait", store.config()["config"]["env"])
    groups = by_algo(finished(store))
    ranked = [a for a in GAIT_ALGORITHMS if a in groups and len(levels_of(groups[a])) >= 2]
    if not ranked:
        raise RewardRiskError(
            f"{store.root}: the gait figure needs one of {', '.join(GAIT_ALGORITHMS)} at two levels or more"
        )
    algo = ranked[0]
    rows = []
    for level in gait_ends(groups[algo]):
        run = min((r for r in groups[algo] if r.level == level), key=lambda r: r.seed)
        _, _, _, trained = checkpoint.load_policy(store.run_dir(run) / "policy.npz", env)
        film = gait_films.record(env, trained, episode=0)
        chosen = gait_films.frame_indices(film, GAIT_FRAMES)
        ev = store.result(run)
        rows.append(
            {
                "algo": algo,
                "level": level,
                "seed": run.seed,
                "title": (
                    f"{algo} {level_label(run, level)} (seed {run.seed}): J = {ev['J']:.3g}, RMAD = {ev['rmad']:.3g}, "
                    f"fall rate {ev['termination_rate']:.2f}; this episode: {int(film.steps[-1])} steps"
                    + (", a fall" if film.terminated else ", no fall")
                ),
                "frames": [gait_films.png_base64(film.frames[i]) for i in chosen],
                "steps": [int(film.steps[i]) for i in chosen],
                "seconds": [float(film.seconds[i]) for i in chosen],
                "animation": base64.b64encode(gait_films.animation_bytes(film, "gif")).decode(),
            }
        )
    return {"sweep": store.root.name, "env": env.name, "rows": rows}


def gait(data: dict):
    """The two filmstrips, one above the other (the layout of the paper's Figures 9-10)."""
    rows = data["rows"]
    n = max(len(row["frames"]) for row in rows)
    fig = Figure(figsize=(1.9 * n, 2.4 * len(rows)), layout="constrained")
    FigureCanvasAgg(fig)  # renders and saves without a GUI
    for row, part in zip(rows, fig.subfigures(len(rows), 1, squeeze=False)[:, 0]):
        line = part.subplots(1, n, squeeze=False)[0]
        part.suptitle(row["title"], fontsize=8)
        for ax, frame, step, seconds in zip(line, row["frames"], row["steps"], row["seconds"]):
            ax.imshow(gait_films.decode_png(frame))
            ax.set_title(f"step {step}, t = {seconds:.2f} s", fontsize=7)
            ax.set_xticks([])
            ax.set_yticks([])
        for ax in line[len(row["frames"]) :]:
            ax.axis("off")
    fig.suptitle(f"gait of the trained deterministic policies on {data['env']} ({data['sweep']})", fontsize=10)
    return fig
