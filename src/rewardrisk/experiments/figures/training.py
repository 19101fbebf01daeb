"""The figures of training: learning curves, and the algorithms compared at one level each
(each as `<name>_data(store)`, then the drawing `<name>(data)`)."""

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
    mean_std_curve,
    panel_grid,
    style_axes,
    subplots,
)
from rewardrisk.experiments.figures.policies import exact_point
from rewardrisk.experiments.store import ResultsStore, optimum_by_level
from rewardrisk.rl import get_algorithm


def learning_curves_data(store: ResultsStore, metric: str = "target_objective") -> dict:
    """Per algorithm and risk level: the metric's mean and std over seeds against env steps, and the
    optimum over fixed policies at that level where the env has one. The objective is drawn at the
    run's target level, the level its optimum belongs to; under RCVaR's curriculum, whose alpha_k
    moves towards the target, the objective at alpha_k is kept as "curriculum" (None without one)."""
    panels = []
    for algo, runs in by_algo(finished(store)).items():
        best = optimum_by_level(store.optimum(algo))
        curves = []
        for level in levels_of(runs):
            opt = best.get(0.0 if level is None else level)
            chosen = [r for r in runs if r.level == level]
            curve = mean_std_curve(store, chosen, metric)
            optimum = None if opt is None else opt["value"]
            curriculum = None
            if metric == "target_objective":
                at_alpha_k = mean_std_curve(store, chosen, "objective")
                curriculum = None if at_alpha_k["mean"] == curve["mean"] else at_alpha_k["mean"]
            curves.append({"label": level_label(runs[0], level), **curve, "optimum": optimum, "curriculum": curriculum})
        panels.append({"algo": algo, "curves": curves})
    return {"metric": metric, "sweep": store.root.name, "panels": panels}


def learning_curves(data: dict):
    fig, axes = panel_grid(len(data["panels"]))
    any_curriculum = False
    for ax, panel in zip(axes, data["panels"]):
        curves = panel["curves"]
        for color, curve in zip(colormaps["viridis"](np.linspace(0, 0.9, len(curves))), curves):
            ax.plot(curve["steps"], curve["mean"], color=color, lw=1.2, label=curve["label"])
            ax.fill_between(curve["steps"], curve["low"], curve["high"], color=color, alpha=0.2, lw=0)
            if curve["optimum"] is not None:
                ax.axhline(curve["optimum"], color=color, ls="--", lw=0.8)
            if curve.get("curriculum") is not None:
                any_curriculum = True
                ax.plot(curve["steps"], curve["curriculum"], color=color, lw=0.8, ls=":")
        ylabel = "objective at the target level" if data["metric"] == "target_objective" else data["metric"]
        style_axes(ax, panel["algo"], "env steps", f"{ylabel} (training batch)")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    note = "; dotted: at the curriculum's alpha_k" if any_curriculum else ""
    fig.suptitle(
        f"learning curves: mean and std over seeds; dashed: optimum at the target level{note} ({data['sweep']})",
        fontsize=10,
    )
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


def comparison_data(store: ResultsStore) -> dict:
    """Each algorithm at its comparison level: J and RMAD of the training batch (mean and std over
    seeds), its trained deterministic policies' final J and RMAD, and its optimal fixed policy's."""
    env = store.env
    levels, named = comparison_levels(store)
    algos = []
    for i, (algo, group) in enumerate(by_algo(finished(store)).items()):
        chosen = [r for r in group if r.level == levels.get(algo)]
        if not chosen:
            continue
        best = _optimal_policy_measures(store, env, algo, chosen[0].level)
        final = [exact_point(ev) or ev for ev in (store.result(r) for r in chosen)]
        algos.append(
            {
                "label": f"{algo} ({level_label(chosen[0], chosen[0].level)})",
                "colour": i,
                "curves": {column: mean_std_curve(store, chosen, column) for column in ("J", "rmad")},
                "final": {column: [f[column] for f in final] for column in ("J", "rmad")},
                "optimal": None if best is None else {column: best[column] for column in ("J", "rmad")},
            }
        )
    if not algos:
        raise RewardRiskError(f"{store.root}: no finished run at the comparison levels yet")
    return {"sweep": store.root.name, "named": named, "algorithms": algos}


def comparison(data: dict):
    fig, axes = subplots(1, 2, figsize=(11, 4))
    handles = []
    for algo in data["algorithms"]:
        colour = f"C{algo['colour']}"
        for ax, column in zip(axes, ("J", "rmad")):
            curve = algo["curves"][column]
            ax.plot(curve["steps"], curve["mean"], color=colour, lw=1.3)
            ax.fill_between(curve["steps"], curve["low"], curve["high"], color=colour, alpha=0.15, lw=0)
            final = algo["final"][column]
            ax.scatter(np.full(len(final), curve["steps"][-1] * 1.03), final, marker="x", s=22, color=colour, zorder=3)
            if algo["optimal"] is not None:
                ax.axhline(algo["optimal"][column], color=colour, ls="--", lw=0.8)
        handles.append(Line2D([], [], color=colour, lw=1.3, label=algo["label"]))
    for ax, ylabel in zip(axes, ("J: expected reward (training batch)", "RMAD (training batch)")):
        style_axes(ax, None, "env steps", ylabel, legend=False)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    handles.append(Line2D([], [], color="0.3", ls="", marker="x", label="the trained deterministic policy (each seed)"))
    handles.append(Line2D([], [], color="0.3", ls="--", lw=0.8, label="its optimal fixed policy"))
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4), fontsize=8)
    named = data["named"]
    source = "the config's comparison levels" if named else "each algorithm's middle level (the config names none)"
    fig.suptitle(
        f"algorithms compared at {source} ({data['sweep']}): the training batch of the stochastic policy, "
        "mean and std over seeds;\nat the end, x: the trained deterministic policy; dashed: the optimal "
        "deterministic fixed policy",
        fontsize=9,
    )
    return fig
