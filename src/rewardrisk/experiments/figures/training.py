"""The figures of training: learning curves, and the algorithms compared at one level each."""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.lines import Line2D

from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.figures.common import (
    by_algo,
    finished,
    level_label,
    levels_of,
    mean_std,
    panel_grid,
    style_axes,
    subplots,
)
from rewardrisk.experiments.figures.policies import exact_point
from rewardrisk.experiments.store import ResultsStore, optimum_by_level
from rewardrisk.rl import get_algorithm


def learning_curves(store: ResultsStore, metric: str = "objective"):
    groups = by_algo(finished(store))
    fig, axes = panel_grid(len(groups))
    for ax, (algo, runs) in zip(axes, groups.items()):
        best = optimum_by_level(store.optimum(algo))
        for color, level in zip(colormaps["viridis"](np.linspace(0, 0.9, len(levels_of(runs)))), levels_of(runs)):
            steps, mean, std = mean_std(store, [r for r in runs if r.level == level], metric)
            ax.plot(steps, mean, color=color, lw=1.2, label=level_label(runs[0], level))
            ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, lw=0)
            opt = best.get(0.0 if level is None else level)
            if opt is not None:
                ax.axhline(opt["value"], color=color, ls="--", lw=0.8)
        style_axes(ax, algo, "env steps", f"{metric} (training batch)")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    fig.suptitle(f"learning curves: mean and std over seeds; dashed: optimum ({store.root.name})", fontsize=10)
    return fig


def comparison_levels(store: ResultsStore) -> tuple[dict, bool]:
    """algo -> the level it is compared at (None: risk-neutral), and whether the config named them.

    A config's `comparison` table gives one level per risk parameter; without it each
    algorithm is shown at its middle level."""
    meta = store.config()["config"]
    named = meta.get("comparison") or {}
    out = {}
    for a in meta["algorithms"]:
        risk = get_algorithm(a["algo"]).risk_param
        levels = sorted(a["levels"])
        out[a["algo"]] = None if not risk else named.get(risk, levels[(len(levels) - 1) // 2])
    return out, bool(named)


def _optimal_policy_measures(store: ResultsStore, env, algo: str, level) -> dict | None:
    """J, RMAD and volatility of the algorithm's best fixed policy at `level` (None if unknown)."""
    best = optimum_by_level(store.optimum(algo)).get(0.0 if level is None else float(level))
    if best is None:
        return None
    if env.has_closed_form:
        return {k: float(v) for k, v in env.closed_form_measures(best["action"]).items()}
    fam = store.family()
    if not fam:
        return None
    grid = fam["grid"]
    matches = [
        i for i, g in enumerate(grid) if (g == best["action"] if isinstance(g, str) else np.isclose(g, best["action"]))
    ]
    if not matches:
        return None
    return {k: fam[k][matches[0]] for k in ("J", "rmad", "volatility")}


def comparison(store: ResultsStore):
    runs = finished(store)
    env = store.env
    levels, named = comparison_levels(store)
    fig, axes = subplots(1, 2, figsize=(11, 4))
    handles = []
    for i, (algo, group) in enumerate(by_algo(runs).items()):
        chosen = [r for r in group if r.level == levels.get(algo)]
        if not chosen:
            continue
        label = f"{algo} ({level_label(chosen[0], chosen[0].level)})"
        best = _optimal_policy_measures(store, env, algo, chosen[0].level)
        final = [exact_point(env, ev) or ev for ev in (store.result(r) for r in chosen)]
        for ax, column in zip(axes, ("J", "rmad")):
            steps, mean, std = mean_std(store, chosen, column)
            ax.plot(steps, mean, color=f"C{i}", lw=1.3)
            ax.fill_between(steps, mean - std, mean + std, color=f"C{i}", alpha=0.15, lw=0)
            ax.scatter(
                np.full(len(final), steps[-1] * 1.03),
                [f[column] for f in final],
                marker="x",
                s=22,
                color=f"C{i}",
                zorder=3,
            )
            if best is not None:
                ax.axhline(best[column], color=f"C{i}", ls="--", lw=0.8)
        handles.append(Line2D([], [], color=f"C{i}", lw=1.3, label=label))
    if not handles:
        raise RewardRiskError(f"{store.root}: no finished run at the comparison levels yet")
    for ax, ylabel in zip(axes, ("J: expected reward (training batch)", "RMAD (training batch)")):
        style_axes(ax, None, "env steps", ylabel, legend=False)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    handles.append(Line2D([], [], color="0.3", ls="", marker="x", label="the trained deterministic policy (each seed)"))
    handles.append(Line2D([], [], color="0.3", ls="--", lw=0.8, label="its optimal fixed policy"))
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4), fontsize=8)
    source = "the config's comparison levels" if named else "each algorithm's middle level (the config names none)"
    fig.suptitle(
        f"algorithms compared at {source} ({store.root.name}): the training batch of the stochastic policy, "
        "mean and std over seeds;\nat the end, x: the trained deterministic policy; dashed: the optimal "
        "deterministic fixed policy",
        fontsize=9,
    )
    return fig
