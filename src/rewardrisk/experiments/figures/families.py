"""Envs with fixed policies: the optimal fixed action against the risk level, and which
fixed policies each criterion can choose (each as `<name>_data(store)`, then the drawing
`<name>(data)`; the closed-form curves come from the store, computed once)."""

from __future__ import annotations

import warnings

import numpy as np

from rewardrisk.errors import CoherenceWarning, RewardRiskError
from rewardrisk.evaluation.optimum import curve_levels
from rewardrisk.experiments.figures import not_for
from rewardrisk.experiments.figures.common import by_algo, finished, panel_grid, style_axes, subplots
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


def optimal_action_data(store: ResultsStore) -> dict:
    """Per objective with a risk level: the optimal fixed action (or speed) against the level, by brute
    force over the family and in closed form where the env has one, and each trained policy's action
    at the start."""
    env, fam = _numeric_family(store, "optimal-action")
    groups = by_algo(finished(store))
    by_objective: dict[str, list] = {}  # objective -> algorithms with a risk level
    for algo in groups:
        spec = get_algorithm(algo)
        if spec.risk_param and spec.objective_name != "custom":
            by_objective.setdefault(spec.objective_name, []).append(algo)
    if not by_objective:
        raise RewardRiskError("figure 'optimal-action' needs algorithms with a risk level")
    exact = store.exact_curves()["optimal_action"] if env.has_closed_form else {}
    panels = []
    for objective_name, algos in by_objective.items():
        spec = get_algorithm(algos[0])
        levels = sorted({lv for a in algos for lv in (r.level for r in groups[a])})
        if spec.risk_param == "alpha":
            grid = np.union1d(np.asarray(fam["alphas"], float), levels)
        else:
            grid = curve_levels(spec.risk_param, levels)
        brute = [(lv, _brute_force(store, fam, spec, objective_name, lv)) for lv in grid]
        brute = [(float(lv), a) for lv, a in brute if a is not None]
        trained = []
        for algo in algos:
            pairs = [(r.level, store.result(r).get("mean_action")) for r in groups[algo]]
            trained.append({"algo": algo, "points": [list(p) for p in pairs if p[1] is not None]})
        panels.append(
            {
                "title": _criterion_title(objective_name),
                "risk_param": spec.risk_param,
                "largest_level": max(levels),
                "brute_force": {"levels": [b[0] for b in brute], "action": [b[1] for b in brute]},
                "closed_form": exact.get(objective_name),
                "trained": trained,
            }
        )
    return {"env": env.name, "param": fam["param"], "family_size": len(fam["grid"]), "panels": panels}


def optimal_action(data: dict):
    panels, param = data["panels"], data["param"]
    fig, axes = panel_grid(len(panels), width=4.4 if len(panels) > 1 else 5.4, height=3.6)
    for ax, panel in zip(axes, panels):
        brute = panel["brute_force"]
        label = f"brute force ({data['family_size']} {param}s)"
        ax.plot(brute["levels"], brute["action"], color="0.4", lw=1.2, marker=".", ms=3, label=label)
        if panel["closed_form"] is not None:
            exact = panel["closed_form"]
            ax.plot(exact["levels"], exact["action"], color="k", ls="--", lw=1, label="closed form")
        for i, algo in enumerate(panel["trained"]):
            points = np.array(algo["points"], float).reshape(-1, 2)
            ax.scatter(
                points[:, 0],
                points[:, 1],
                s=28,
                marker="os^v"[i % 4],
                facecolors="none",
                edgecolors=f"C{i}",
                lw=1.2,
                label=f"{algo['algo']} (trained, each seed)",
                zorder=3,
            )
        risk_param, largest = panel["risk_param"], panel["largest_level"]
        style_axes(ax, panel["title"], risk_param, f"optimal {param}")
        if risk_param != "alpha" and largest >= 5:
            ax.set_xscale("symlog", linthresh=1.0)  # the interesting levels are below 1, the largest far above
            ticks = [t for t in (0, 0.25, 0.5, 1, 2, 5, 10, 20, 50, 100) if t <= largest]
            ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    fig.suptitle(
        f"{data['env']}: the optimal fixed {param} vs the risk level\n(trained: the deterministic policy's "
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


def criteria_data(store: ResultsStore) -> dict:
    """The fixed policies' J, RMAD and volatility (exact where the env gives them), and per criterion
    the policies it chooses at some level of its risk parameter (indices into the family)."""
    env = store.env
    fam = store.family()
    if not fam:
        raise not_for("criteria", env.name)
    if env.has_closed_form:
        fam = store.exact_curves()["family"]
    alphas = np.asarray(fam["alphas"], float)
    chosen = []
    for objective_name, param, title in CRITERIA:
        levels = alphas if param == "alpha" else CRITERIA_LEVELS[param]
        best = sorted(
            {int(np.argmax(v)) for lv in levels if (v := _criterion_values(fam, objective_name, lv)) is not None}
        )
        chosen.append(
            {
                "objective": objective_name,
                "param": param,
                "title": title,
                "range": [levels[0], levels[-1]],
                "chosen": best,
            }
        )
    named = isinstance(fam["grid"][0], str)
    family = {k: fam[k] for k in ("param", "grid", "J", "rmad", "volatility")}
    how = "exact" if env.has_closed_form or named else "Monte Carlo"
    return {"env": env.name, "how": how, "named": named, "family": family, "criteria": chosen}


def criteria(data: dict):
    """The fixed policies on the J-RMAD and J-volatility planes, with each criterion's optimum over its levels."""
    fam = data["family"]
    markers = {"mean_rmad": "o", "rcvar": "s", "mean_volatility": "^"}
    fig, axes = subplots(1, 2, figsize=(10.5, 4.2))
    for ax, x in zip(axes, ("rmad", "volatility")):
        if data["named"]:
            ax.scatter(fam[x], fam["J"], marker="*", s=110, color="0.6", label="fixed policies (exact)", zorder=1)
            for name, xv, jv in zip(fam["grid"], fam[x], fam["J"]):
                ax.annotate(name, (xv, jv), fontsize=7, xytext=(5, -10), textcoords="offset points")
        else:
            ax.plot(fam[x], fam["J"], color="0.6", lw=1.5, label=f"fixed policies ({fam['param']})", zorder=1)
        for i, criterion in enumerate(data["criteria"]):
            best = criterion["chosen"]
            low, high = criterion["range"]
            size = 90 - 25 * i  # nested markers stay visible where criteria pick the same policy
            ax.scatter(
                [fam[x][b] for b in best],
                [fam["J"][b] for b in best],
                s=size,
                marker=markers[criterion["objective"]],
                facecolors="none",
                edgecolors=f"C{i}",
                lw=1.3,
                zorder=2 + i,
                label=f"{criterion['title']} optimum, {criterion['param']} in [{low:g}, {high:g}]",
            )
        style_axes(ax, None, "RMAD" if x == "rmad" else "volatility", "J (expected reward)")
    fig.suptitle(f"{data['env']}: which fixed policies each criterion can choose ({data['how']} values)", fontsize=10)
    return fig
