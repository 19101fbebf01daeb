"""Envs with fixed policies: the optimal fixed action against the risk level, and which
fixed policies each criterion can choose."""

from __future__ import annotations

import warnings

import numpy as np

from rewardrisk.errors import CoherenceWarning, RewardRiskError
from rewardrisk.evaluation.optimum import closed_form_optimum
from rewardrisk.experiments.figures import not_for
from rewardrisk.experiments.figures.common import by_algo, finished, panel_grid, style_axes, subplots
from rewardrisk.experiments.figures.policies import exact_family
from rewardrisk.experiments.store import ResultsStore, optimum_by_level
from rewardrisk.risk.objectives import OBJECTIVES
from rewardrisk.rl import get_algorithm

CRITERIA = (
    ("mean_rmad", "lam", "Mean-RMAD"),
    ("rcvar", "alpha", "RCVaR"),
    ("mean_volatility", "beta", "Mean-Volatility"),
)


CRITERIA_LEVELS = {
    "lam": np.linspace(0.0, 5.0, 101),
    "alpha": np.linspace(0.02, 1.0, 50),
    "beta": np.linspace(0.0, 5.0, 51),
}


def _numeric_family(store: ResultsStore, figure: str):
    env = store.env
    fam = store.family()
    if env.policy_family() is None or not fam or fam.get("exact"):
        raise not_for(figure, env.name)
    return env, fam


def _criterion_values(fam, objective_name, level):
    """The objective of every family member at `level`, from the family's measures, as the objective
    itself computes it (None where they do not determine it)."""
    measures = {k: fam[k] for k in ("J", "rmad", "volatility")}
    measures["rcvar"] = {float(a): values for a, values in zip(fam.get("alphas", ()), fam.get("rcvar", ()))}
    cls = OBJECTIVES.get(objective_name)
    if cls is None or cls.risk_param is None:
        return None
    with warnings.catch_warnings():  # lam > 1/2 is the point of some of these levels
        warnings.simplefilter("ignore", CoherenceWarning)
        return cls(**{cls.risk_param: float(level)}).from_measures(measures)


def optimal_action(store: ResultsStore):
    env, fam = _numeric_family(store, "optimal-action")
    groups = by_algo(finished(store))
    panels: dict[str, list] = {}  # objective -> algorithms with a risk level
    for algo in groups:
        spec = get_algorithm(algo)
        if spec.risk_param and spec.objective_name != "custom":
            panels.setdefault(spec.objective_name, []).append(algo)
    if not panels:
        raise RewardRiskError("figure 'optimal-action' needs algorithms with a risk level")
    fig, axes = panel_grid(len(panels), width=4.4 if len(panels) > 1 else 5.4, height=3.6)
    param = fam["param"]
    for ax, (objective_name, algos) in zip(axes, panels.items()):
        spec = get_algorithm(algos[0])
        levels = sorted({lv for a in algos for lv in (r.level for r in groups[a])})
        if spec.risk_param == "alpha":
            grid = np.union1d(np.asarray(fam["alphas"], float), levels)
        else:
            grid = np.union1d(np.linspace(0.0, min(max(levels), 2.0), 81), np.linspace(0.0, max(levels), 41))
            grid = np.union1d(grid, levels)
        brute = [(lv, _brute_force(store, fam, spec, objective_name, lv)) for lv in grid]
        brute = [(lv, a) for lv, a in brute if a is not None]
        ax.plot(*zip(*brute), color="0.4", lw=1.2, marker=".", ms=3, label=f"brute force ({len(fam['grid'])} {param}s)")
        if env.has_closed_form:
            fine = np.linspace(0.01, 1.0, 100) if spec.risk_param == "alpha" else grid
            with warnings.catch_warnings():  # lam > 1/2 is the point of some of these levels
                warnings.simplefilter("ignore", CoherenceWarning)
                exact = [
                    closed_form_optimum(env, spec.make_objective(float(lv)), resolution=20_001)["exact_action"]
                    for lv in fine
                ]
            ax.plot(fine, exact, color="k", ls="--", lw=1, label="closed form")
        for i, algo in enumerate(algos):
            pairs = [(r.level, store.result(r).get("mean_action")) for r in groups[algo]]
            points = np.array([p for p in pairs if p[1] is not None], float).reshape(-1, 2)
            ax.scatter(
                points[:, 0],
                points[:, 1],
                s=28,
                marker="os^v"[i % 4],
                facecolors="none",
                edgecolors=f"C{i}",
                lw=1.2,
                label=f"{algo} (trained, each seed)",
                zorder=3,
            )
        style_axes(ax, _criterion_title(objective_name), spec.risk_param, f"optimal {param}")
        if spec.risk_param != "alpha" and max(levels) >= 5:
            ax.set_xscale("symlog", linthresh=1.0)  # the interesting levels are below 1, the largest far above
            ticks = [t for t in (0, 0.25, 0.5, 1, 2, 5, 10, 20, 50, 100) if t <= max(levels)]
            ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    fig.suptitle(
        f"{env.name}: the optimal fixed {param} vs the risk level\n(trained: the deterministic policy's "
        f"{param} at the start)",
        fontsize=9,
    )
    return fig


def _brute_force(store, fam, spec, objective_name, level):
    values = _criterion_values(fam, objective_name, level)
    if values is not None:
        return float(fam["grid"][int(np.argmax(values))])
    best = optimum_by_level(store.optimum(spec.name)).get(float(level))  # the sweep's own brute force
    return None if best is None else best.get("action")


def _criterion_title(objective_name):
    return {
        "mean_rmad": "Mean-RMAD",
        "rcvar": "RCVaR",
        "mean_volatility": "Mean-Volatility",
        "mean_sqrt_volatility": "Mean-sqrt-Volatility",
    }.get(objective_name, objective_name)


def criteria(store: ResultsStore):
    """The fixed policies on the J-RMAD and J-volatility planes, with each criterion's optimum over its levels."""
    env = store.env
    fam = store.family()
    if not fam:
        raise not_for("criteria", env.name)
    if env.has_closed_form:
        fam = exact_family(env, CRITERIA_LEVELS["alpha"])
        alphas = CRITERIA_LEVELS["alpha"]
    else:
        alphas = np.asarray(fam["alphas"], float)
    named = isinstance(fam["grid"][0], str)
    markers = {"mean_rmad": "o", "rcvar": "s", "mean_volatility": "^"}
    fig, axes = subplots(1, 2, figsize=(10.5, 4.2))
    for ax, x in zip(axes, ("rmad", "volatility")):
        if named:
            ax.scatter(fam[x], fam["J"], marker="*", s=110, color="0.6", label="fixed policies (exact)", zorder=1)
            for name, xv, jv in zip(fam["grid"], fam[x], fam["J"]):
                ax.annotate(name, (xv, jv), fontsize=7, xytext=(5, -10), textcoords="offset points")
        else:
            ax.plot(fam[x], fam["J"], color="0.6", lw=1.5, label=f"fixed policies ({fam['param']})", zorder=1)
        for i, (objective_name, param, title) in enumerate(CRITERIA):
            levels = alphas if param == "alpha" else CRITERIA_LEVELS[param]
            best = sorted(
                {int(np.argmax(v)) for lv in levels if (v := _criterion_values(fam, objective_name, lv)) is not None}
            )
            size = 90 - 25 * i  # nested markers stay visible where criteria pick the same policy
            ax.scatter(
                [fam[x][b] for b in best],
                [fam["J"][b] for b in best],
                s=size,
                marker=markers[objective_name],
                facecolors="none",
                edgecolors=f"C{i}",
                lw=1.3,
                zorder=2 + i,
                label=f"{title} optimum, {param} in [{levels[0]:g}, {levels[-1]:g}]",
            )
        style_axes(ax, None, "RMAD" if x == "rmad" else "volatility", "J (expected reward)")
    how = "exact" if env.has_closed_form or named else "Monte Carlo"
    fig.suptitle(f"{env.name}: which fixed policies each criterion can choose ({how} values)", fontsize=10)
    return fig
