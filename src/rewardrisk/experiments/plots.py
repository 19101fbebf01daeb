"""Figures of a sweep (docs/math.md §6), drawn from its results store; docs/figures.md
lists them next to the paper's.

    learning-curves  training objective vs env steps, mean and std over seeds,
                     per algorithm and risk level (the optimum dashed)
    comparison       every algorithm at its comparison level on one plot: J and RMAD
                     of the training batch vs env steps
    frontier         J vs RMAD and J vs volatility of the trained deterministic
                     policies, over the fixed-policy family (exact where the env allows)
    rcvar-alpha      RCVaR(alpha) of the trained policies (RCVaR algorithms if
                     any), next to the best fixed policy at each alpha
    histograms       occupancy-sampled rewards (docs/math.md §5) of each level's first
                     seed, RCVaR at two alphas and J marked
    optimal-action   (bandit, Point Reachers) the optimal fixed action / speed vs the
                     risk level, brute force and closed form, the trained policies on top
    criteria         the J-RMAD and J-volatility planes of the fixed policies with the
                     optimum of each criterion (Mean-RMAD, RCVaR, Mean-Volatility) over
                     its risk levels
    fixed-policies   (Garden, Bridge) each fixed policy's exact Mean-RMAD vs lam,
                     RCVaR vs alpha, Mean-Volatility vs beta
    layout           (Garden, Bridge) the grid, its key, and the fixed policies' routes
    action-map       (trading) the position of each level's first seed on every validation
                     day (rows) at every time of day (columns): short, flat or long
    fall-rates       (robots) per algorithm and level, how often the trained policy falls,
                     its episode length and mean forward velocity
Each is written as FIGURES/<kind>.png and .pdf, atomically.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap, to_rgb  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from rewardrisk import envs  # noqa: E402
from rewardrisk.envs.grid import CELL_NAMES  # noqa: E402
from rewardrisk.errors import CoherenceWarning, RewardRiskError  # noqa: E402
from rewardrisk.evaluation.optimum import closed_form_optimum, exact_policy_values  # noqa: E402
from rewardrisk.experiments.store import ResultsStore, optimum_by_level  # noqa: E402
from rewardrisk.io import atomic_write_bytes  # noqa: E402
from rewardrisk.risk import objectives as o  # noqa: E402
from rewardrisk.rl import get_algorithm  # noqa: E402

KINDS = ("learning-curves", "comparison", "frontier", "rcvar-alpha", "histograms")
HISTOGRAM_ALPHAS = (0.1, 0.5)  # the two RCVaR levels marked on every histogram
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


CAPTIONS = {
    "learning-curves": "The training objective of each algorithm and risk level against env steps (mean and std "
    "over seeds); dashed: the optimum over fixed policies at that level.",
    "comparison": "Every algorithm at its comparison level on one plot: the expected reward J and the RMAD of the "
    "training batch, whose action noise adds risk; at the end (x) the same measures of each trained "
    "deterministic policy, and dashed those of each algorithm's optimal deterministic fixed policy.",
    "frontier": "Each trained deterministic policy on the J-RMAD and J-volatility planes, over the fixed-policy "
    "family. Exact values where the env has a closed form or a tabular model; otherwise Monte Carlo "
    "estimates with 95% bootstrap intervals.",
    "rcvar-alpha": "RCVaR at every alpha of the trained policies, next to the best fixed policy at each alpha.",
    "histograms": "Rewards sampled from the occupancy measure under each level's first trained seed, with RCVaR at "
    "alpha 0.1 and 0.5 and the expected reward marked.",
    "optimal-action": "The optimal fixed action (bandit) or speed (Point Reachers) against each criterion's risk "
    "level: brute force over the family, the closed form where there is one, and the trained "
    "policies' action at the start. Training optimises a Gaussian policy with a fixed std, whose "
    "best mean sits below the deterministic optimum at some levels (docs/math.md §6).",
    "criteria": "The fixed policies on the J-RMAD and J-volatility planes; marked: the policies that Mean-RMAD, "
    "RCVaR and Mean-Volatility choose at some level of their risk parameter.",
    "fixed-policies": "The exact Mean-RMAD, RCVaR and Mean-Volatility of each named fixed policy against the "
    "risk level.",
    "layout": "The grid, its key, and each fixed policy's intended route from the start.",
    "action-map": "Short, flat or long: the trained deterministic policy's position on each validation day at "
    "each decision time.",
    "fall-rates": "How often each trained deterministic policy falls (its episode terminates before the horizon) "
    "on the validation episodes, how long the episodes last and how fast it moves forward; bars: the "
    "mean over seeds, dots: the seeds. A fall is absorbing with reward 0 (docs/math.md §1.2, §5).",
}


def _save(fig, directory: Path, name: str) -> list[Path]:
    paths = []
    for fmt in ("png", "pdf"):
        buffer = io.BytesIO()
        fig.savefig(buffer, format=fmt, dpi=110, bbox_inches="tight")
        path = directory / f"{name}.{fmt}"
        atomic_write_bytes(path, lambda f: f.write(buffer.getvalue()))
        paths.append(path)
    plt.close(fig)
    return paths


def _finished(store: ResultsStore):
    runs = [r for r in store.runs() if store.is_done(r)]
    if not runs:
        raise RewardRiskError(f"{store.root}: no finished runs to plot yet")
    return runs


def _by_algo(runs):
    out: dict[str, list] = {}
    for r in runs:
        out.setdefault(r.algo, []).append(r)
    return out


def _levels(runs):
    return sorted({r.level for r in runs}, key=lambda v: -1 if v is None else v)


def _label(run_or_algo, level):
    risk = run_or_algo.risk_param
    return f"{risk}={level:g}" if risk else "risk-neutral"


def _grid(n: int, width=4.2, height=3.2):
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False, layout="constrained")
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def _axes(ax, title, xlabel, ylabel, legend=True) -> None:
    if title:
        ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if legend:
        ax.legend(fontsize=8)


def _mean_std(store, runs, column):
    frames = [store.metrics(r) for r in runs]
    values = np.stack([f[column].to_numpy() for f in frames])
    return frames[0]["env_steps"].to_numpy(), values.mean(0), values.std(0)


def learning_curves(store: ResultsStore, metric: str = "objective"):
    groups = _by_algo(_finished(store))
    fig, axes = _grid(len(groups))
    for ax, (algo, runs) in zip(axes, groups.items()):
        best = optimum_by_level(store.optimum(algo))
        for color, level in zip(plt.cm.viridis(np.linspace(0, 0.9, len(_levels(runs)))), _levels(runs)):
            steps, mean, std = _mean_std(store, [r for r in runs if r.level == level], metric)
            ax.plot(steps, mean, color=color, lw=1.2, label=_label(runs[0], level))
            ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, lw=0)
            opt = best.get(0.0 if level is None else level)
            if opt is not None:
                ax.axhline(opt["value"], color=color, ls="--", lw=0.8)
        _axes(ax, algo, "env steps", f"{metric} (training batch)")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    fig.suptitle(f"learning curves: mean and std over seeds; dashed: optimum ({store.root.name})", fontsize=10)
    return fig


# --- the comparison panel -------------------------------------------------------------------------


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
    runs = _finished(store)
    env = store.make_env()
    levels, named = comparison_levels(store)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    handles = []
    for i, (algo, group) in enumerate(_by_algo(runs).items()):
        chosen = [r for r in group if r.level == levels.get(algo)]
        if not chosen:
            continue
        label = f"{algo} ({_label(chosen[0], chosen[0].level)})"
        best = _optimal_policy_measures(store, env, algo, chosen[0].level)
        final = [_exact_point(env, ev) or ev for ev in (store.evaluation(r) for r in chosen)]
        for ax, column in zip(axes, ("J", "rmad")):
            steps, mean, std = _mean_std(store, chosen, column)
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
        _axes(ax, None, "env steps", ylabel, legend=False)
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


# --- trained policies against the fixed-policy family ---------------------------------------------


def _exact_family(env, alphas=()):
    """The family's exact J, RMAD, volatility (and RCVaR on `alphas`) on a fine grid, from the closed form."""
    fam = env.policy_family()
    grid = np.linspace(float(fam.grid.min()), float(fam.grid.max()), 401)
    out = {"param": fam.param_name, "grid": grid, **env.closed_form_measures(grid), "alphas": list(alphas)}
    out["rcvar"] = [env.closed_form(grid, o.RCVaR(alpha=float(a))) for a in alphas]
    return out


def _exact_point(env, ev) -> dict | None:
    """A trained policy's exact J, RMAD and volatility, where the env gives them."""
    if "exact_J" in ev:
        return {k: ev[f"exact_{k}"] for k in ("J", "rmad", "volatility")}
    if env.has_closed_form and ev.get("mean_action") is not None:  # a store written before exact_J was kept
        return {k: float(v) for k, v in env.closed_form_measures(ev["mean_action"]).items()}
    return None


def frontier(store: ResultsStore):
    runs = _finished(store)
    fam = store.family()
    env = store.make_env()
    evaluations = {algo: [store.evaluation(r) for r in group] for algo, group in _by_algo(runs).items()}
    exact = {algo: [_exact_point(env, e) for e in evs] for algo, evs in evaluations.items()}
    exact_points = all(p is not None for points in exact.values() for p in points)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), layout="constrained")
    for ax, x in zip(axes, ("rmad", "volatility")):
        if env.has_closed_form:
            curve = _exact_family(env)
            ax.plot(
                curve[x], curve["J"], color="0.5", lw=1.5, label=f"fixed policies ({curve['param']}, exact)", zorder=1
            )
        elif fam and fam.get("exact"):  # a few named policies, evaluated exactly
            ax.scatter(fam[x], fam["J"], marker="*", s=90, color="0.3", label="fixed policies (exact)", zorder=3)
            for name, xv, jv in zip(fam["grid"], fam[x], fam["J"]):
                ax.annotate(name, (xv, jv), fontsize=7, xytext=(4, 4), textcoords="offset points")
        elif fam:
            ax.plot(
                fam[x], fam["J"], color="0.5", lw=1.5, label=f"fixed policies ({fam['param']}, Monte Carlo)", zorder=1
            )
        for i, (algo, evs) in enumerate(evaluations.items()):
            if exact_points:
                ax.scatter(
                    [p[x] for p in exact[algo]],
                    [p["J"] for p in exact[algo]],
                    s=18,
                    color=f"C{i}",
                    label=algo,
                    zorder=2,
                )
                continue
            xs, js = [e[x] for e in evs], [e["J"] for e in evs]
            ci = [e.get("measures", {}).get("ci", {}) for e in evs]  # 95% bootstrap intervals, if evaluated with them
            ax.errorbar(
                xs,
                js,
                xerr=_errors(xs, [c.get(x) for c in ci]),
                yerr=_errors(js, [c.get("expected_reward") for c in ci]),
                fmt="o",
                ms=4,
                lw=0.7,
                color=f"C{i}",
                label=algo,
                zorder=2,
            )
        _axes(ax, None, "RMAD" if x == "rmad" else "volatility", "J (expected reward)")
    how = (
        "exact values (closed form or dynamic programming)"
        if exact_points
        else "Monte Carlo estimates\n(the same validation episodes for every algorithm; bars: 95% bootstrap intervals)"
    )
    fig.suptitle(f"trained deterministic policies over the fixed-policy family: {how}", fontsize=9)
    return fig


def _errors(centres, intervals):
    if any(iv is None for iv in intervals):
        return None
    lo = [max(c - iv[0], 0.0) for c, iv in zip(centres, intervals)]
    hi = [max(iv[1] - c, 0.0) for c, iv in zip(centres, intervals)]
    return np.array([lo, hi])


def rcvar_alpha(store: ResultsStore):
    groups = _by_algo(_finished(store))
    chosen = {a: g for a, g in groups.items() if a.startswith("rcvar")} or groups
    fam = store.family()
    fig, axes = _grid(len(chosen))
    for ax, (algo, runs) in zip(axes, chosen.items()):
        for color, level in zip(plt.cm.viridis(np.linspace(0, 0.9, len(_levels(runs)))), _levels(runs)):
            curves = [store.evaluation(r)["rcvar_curve"] for r in runs if r.level == level]
            alphas = sorted(float(a) for a in curves[0])
            keys = sorted(curves[0], key=float)
            ax.plot(
                alphas,
                np.mean([[c[k] for k in keys] for c in curves], 0),
                color=color,
                marker=".",
                label=_label(runs[0], level),
            )
        if fam:
            ax.plot(fam["alphas"], np.max(np.asarray(fam["rcvar"]), axis=1), "k--", lw=1, label="best fixed policy")
        _axes(ax, algo, "alpha", "RCVaR (mean over seeds)")
    fig.suptitle("RCVaR vs alpha of the trained policies", fontsize=10)
    return fig


def _rcvar_at(ev, alpha):
    """The evaluation's RCVaR at the grid alpha nearest `alpha`, and that alpha."""
    curve = {float(a): v for a, v in ev["rcvar_curve"].items()}
    nearest = min(curve, key=lambda a: abs(a - alpha))
    return nearest, curve[nearest]


def histograms(store: ResultsStore):
    groups = _by_algo(_finished(store))
    n_cols = max(len(_levels(g)) for g in groups.values())
    fig, axes = plt.subplots(
        len(groups), n_cols, figsize=(2.9 * n_cols, 2.3 * len(groups) + 0.6), squeeze=False, layout="constrained"
    )
    marks = {}
    for row, (algo, runs) in zip(axes, groups.items()):
        for ax in row[len(_levels(runs)) :]:
            ax.set_visible(False)
        for ax, level in zip(row, _levels(runs)):
            ev = store.evaluation(next(r for r in runs if r.level == level))
            edges, density = np.asarray(ev["histogram"]["edges"]), np.asarray(ev["histogram"]["density"])
            ax.stairs(density, edges, fill=True, alpha=0.6, color="C0")
            for color, alpha in zip(("C3", "C1"), HISTOGRAM_ALPHAS):
                used, value = _rcvar_at(ev, alpha)
                ax.axvline(value, color=color, lw=1.2)
                marks.setdefault(f"RCVaR at alpha {used:g}", Line2D([], [], color=color, lw=1.2))
            ax.axvline(ev["J"], color="k", lw=0.9, ls=":")
            _readable_range(ax, edges)
            ax.set_title(f"{algo} {_label(runs[0], level)}", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.set_xlabel("reward", fontsize=7)
            ax.set_ylabel("density", fontsize=7)
    marks["J (expected reward)"] = Line2D([], [], color="k", lw=0.9, ls=":")
    marks["occupancy-sampled rewards"] = Patch(facecolor="C0", alpha=0.6)
    fig.legend(
        handles=list(marks.values()),
        labels=list(marks),
        loc="outside lower center",
        ncols=len(marks) if n_cols >= 3 else 2,
        fontsize=8,
    )
    fig.suptitle("occupancy-sampled rewards of each level's first seed (deterministic policy)", fontsize=10)
    return fig


def _readable_range(ax, edges) -> None:
    """Plain tick labels (no offset text), and a visible width for a nearly constant reward."""
    ax.ticklabel_format(axis="x", useOffset=False, style="plain")
    low, high = float(edges[0]), float(edges[-1])
    if high - low < 0.05:
        centre = 0.5 * (low + high)
        ax.set_xlim(centre - 0.05, centre + 0.05)
        ax.text(
            0.03,
            0.95,
            f"every reward within\n{high - low:.1g} of {centre:.3g}",
            transform=ax.transAxes,
            fontsize=7,
            va="top",
        )


# --- the optimal action and the criteria (envs with a one-parameter family) ----------------------


def _numeric_family(store: ResultsStore, figure: str):
    env = store.make_env()
    fam = store.family()
    if env.policy_family() is None or not fam or fam.get("exact"):
        raise RewardRiskError(f"figure {figure!r} is for {NEEDS[figure]}, not {env.name}")
    return env, fam


def _criterion_values(fam, objective_name, level):
    """The objective of every family member at `level`, from the family's measures (None if unknown)."""
    J, rmad, vol = (np.asarray(fam[k], float) for k in ("J", "rmad", "volatility"))
    if objective_name == "mean_rmad":
        return J - level * rmad
    if objective_name == "mean_volatility":
        return J - level * vol
    if objective_name == "mean_sqrt_volatility":
        return J - level * np.sqrt(vol)
    if objective_name == "rcvar":
        alphas = np.asarray(fam["alphas"], float)
        close = np.flatnonzero(np.isclose(alphas, level))
        return np.asarray(fam["rcvar"][int(close[0])], float) if close.size else None
    return None


def optimal_action(store: ResultsStore):
    env, fam = _numeric_family(store, "optimal-action")
    groups = _by_algo(_finished(store))
    panels: dict[str, list] = {}  # objective -> algorithms with a risk level
    for algo in groups:
        spec = get_algorithm(algo)
        if spec.risk_param and spec.objective_name != "custom":
            panels.setdefault(spec.objective_name, []).append(algo)
    if not panels:
        raise RewardRiskError("figure 'optimal-action' needs algorithms with a risk level")
    fig, axes = _grid(len(panels), width=4.4 if len(panels) > 1 else 5.4, height=3.6)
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
            points = [(r.level, store.evaluation(r).get("mean_action")) for r in groups[algo]]
            points = np.array([p for p in points if p[1] is not None], float).reshape(-1, 2)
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
        _axes(ax, _criterion_title(objective_name), spec.risk_param, f"optimal {param}")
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
    env = store.make_env()
    fam = store.family()
    if not fam:
        raise RewardRiskError(f"figure 'criteria' is for {NEEDS['criteria']}, not {env.name}")
    if env.has_closed_form:
        fam = _exact_family(env, CRITERIA_LEVELS["alpha"])
        alphas = CRITERIA_LEVELS["alpha"]
    else:
        alphas = np.asarray(fam["alphas"], float)
    named = isinstance(fam["grid"][0], str)
    markers = {"mean_rmad": "o", "rcvar": "s", "mean_volatility": "^"}
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 4.2), layout="constrained")
    for ax, x in zip(axes, ("rmad", "volatility")):
        if named:
            ax.scatter(fam[x], fam["J"], marker="*", s=110, color="0.6", label="fixed policies (exact)", zorder=1)
            for name, xv, jv in zip(fam["grid"], fam[x], fam["J"]):
                ax.annotate(name, (xv, jv), fontsize=7, xytext=(5, -10), textcoords="offset points")
        else:
            ax.plot(fam[x], fam["J"], color="0.6", lw=1.5, label=f"fixed policies ({fam['param']})", zorder=1)
        for i, (objective_name, param, title) in enumerate(CRITERIA):
            levels = alphas if param == "alpha" else CRITERIA_LEVELS[param]
            best = {int(np.argmax(v)) for lv in levels if (v := _criterion_values(fam, objective_name, lv)) is not None}
            best = sorted(best)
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
        _axes(ax, None, "RMAD" if x == "rmad" else "volatility", "J (expected reward)")
    how = "exact" if env.has_closed_form or named else "Monte Carlo"
    fig.suptitle(f"{env.name}: which fixed policies each criterion can choose ({how} values)", fontsize=10)
    return fig


# --- grid-worlds and trading --------------------------------------------------------------------


def fixed_policies(env_name: str):
    """An env with named fixed policies (Garden, Bridge): each one's exact Mean-RMAD vs lam,
    RCVaR vs alpha, Mean-Volatility vs beta."""
    sweeps = (
        ("lam", np.linspace(0, 4, 161), "rmad-ppo", "Mean-RMAD"),
        ("alpha", np.linspace(0.005, 1, 200), "rcvar-ppo", "RCVaR"),
        ("beta", np.linspace(0, 5, 101), "trvo", "Mean-Volatility"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), layout="constrained")
    for ax, (param, grid, algo, title) in zip(axes, sweeps):
        names, values = exact_policy_values(env_name, algo, grid)
        for name, column in zip(names, values.T):
            ax.plot(grid, column, label=name)
        if param == "lam":
            ax.axvline(0.5, color="k", ls=":", lw=1, label="lam = 1/2 (coherent below)")
        _axes(ax, f"{title} of the fixed policies", param, title)
    fig.suptitle(f"{env_name}: exact evaluation of the fixed policies", fontsize=10)
    return fig


COLOURS = {
    ".": "#f4f1e8",
    "-": "#c8a27a",
    "=": "#e0b050",
    "S": "#9ec5e8",
    "G": "#6cc070",
    "#": "#3c8d3c",
    "~": "#50607a",
}


def layout(env_name: str):
    """A picture of a grid-world, its key, and each fixed policy's intended route from the start."""
    env = envs.make(env_name)
    picture = np.array([[to_rgb(COLOURS.get(c, "#ffffff")) for c in row] for row in env.grid])
    fig, ax = plt.subplots(figsize=(max(0.6 * env.shape[1] + 1.0, 6.5), 0.6 * env.shape[0] + 2.6), layout="constrained")
    ax.imshow(picture)
    for (r, c), ch in np.ndenumerate(env.grid):
        ax.text(c, r, ch, ha="center", va="center", fontsize=8, color="0.2")
    routes = []
    for i, (name, cells) in enumerate(env.routes().items()):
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
        Patch(facecolor=COLOURS[ch], edgecolor="0.5", label=f"{ch}  {CELL_NAMES[ch]}")
        for ch in COLOURS
        if ch in env.grid
    ]
    ax.set_xticks([])
    ax.set_yticks([])
    fig.legend(handles=cells + routes, fontsize=8, loc="outside lower center", ncols=2)
    fig.suptitle(
        f"{env_name}: layout and the fixed policies' intended routes\n(a move stops at the border)", fontsize=9
    )
    return fig


POSITION_COLOURS = (("short", "#d6604d"), ("flat", "#f0f0f0"), ("long", "#4393c3"))


def action_map(store: ResultsStore):
    """Validation days x time of day, coloured by the deterministic policy's position; one panel
    per algorithm and risk level (its first seed), with the share of flat decisions."""
    panels = []
    for runs in _by_algo(_finished(store)).values():
        for level in _levels(runs):
            run = next(r for r in runs if r.level == level)
            panels.append((run, level, store.evaluation(run)))
    if "action_map" not in panels[0][2]:
        raise RewardRiskError(
            f"figure 'action-map' is for {NEEDS['action-map']}, not {store.config()['config']['env']}"
        )
    table = panels[0][2]["action_map"]
    n_days, n_times = len(table["dates"]), len(table["times"])
    fig, axes = _grid(len(panels), width=4.4, height=max(2.6, 0.07 * n_days + 1.2))
    cmap = ListedColormap([c for _, c in POSITION_COLOURS])
    cmap.set_bad("white")
    for ax, (run, level, ev) in zip(axes, panels):
        picture = np.full((n_days, n_times), np.nan)
        for d, positions in enumerate(ev["action_map"]["positions"]):
            picture[d, : len(positions)] = positions
        ax.imshow(np.ma.masked_invalid(picture), cmap=cmap, vmin=-1.5, vmax=1.5, aspect="auto", interpolation="nearest")
        ticks = np.linspace(0, n_times - 1, min(6, n_times)).round().astype(int)
        ax.set_xticks(ticks, [table["times"][t] for t in ticks], fontsize=7)
        rows = np.linspace(0, n_days - 1, min(8, n_days)).round().astype(int)
        ax.set_yticks(rows, [table["dates"][d] for d in rows], fontsize=7)
        ax.set_title(f"{run.algo} {_label(run, level)}: flat {ev['flat_share']:.0%}", fontsize=8)
        ax.set_xlabel("time of day (decision)", fontsize=8)
        ax.set_ylabel("validation day", fontsize=8)
    fig.legend(
        handles=[Patch(facecolor=c, edgecolor="0.5", label=n) for n, c in POSITION_COLOURS],
        loc="outside lower center",
        ncols=3,
        fontsize=8,
    )
    fig.suptitle(
        f"positions of the trained deterministic policies on the validation days ({store.root.name})", fontsize=10
    )
    return fig


FALL_PANELS = (
    ("termination_rate", "fall rate (episodes that terminate)"),
    ("episode_length", "episode length (steps)"),
    ("forward_velocity", "mean forward velocity"),
)


def fall_rates(store: ResultsStore):
    """Per algorithm and level: how often the trained deterministic policy falls (terminates), how long its
    episodes last and (where the env reports it) how fast it moves forward; bars the mean over seeds, dots
    the seeds."""
    groups = _by_algo(_finished(store))
    bars = [
        (algo, level, [store.evaluation(r) for r in runs if r.level == level])
        for algo, runs in groups.items()
        for level in _levels(runs)
    ]
    if "termination_rate" not in bars[0][2][0]:
        raise RewardRiskError(
            f"figure 'fall-rates' is for {NEEDS['fall-rates']}, not {store.config()['config']['env']}"
        )
    panels = [(key, label) for key, label in FALL_PANELS if key in bars[0][2][0]]
    fig, axes = plt.subplots(
        len(panels),
        1,
        figsize=(max(6.0, 0.45 * len(bars) + 2), 2.4 * len(panels)),
        squeeze=False,
        layout="constrained",
        sharex=True,
    )
    colours = {algo: plt.cm.tab10(i % 10) for i, algo in enumerate(groups)}
    x = np.arange(len(bars))
    for ax, (key, label) in zip(axes[:, 0], panels):
        for i, (algo, _, evs) in enumerate(bars):
            values = [ev[key] for ev in evs]
            ax.bar(i, np.mean(values), color=colours[algo], alpha=0.6)
            ax.plot(np.full(len(values), i), values, "k.", ms=4)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].set_ylim(0, 1.05)
    names = [f"{algo}\n{_label(groups[algo][0], level)}" for algo, level, _ in bars]
    axes[-1, 0].set_xticks(x, names, rotation=60, ha="right", fontsize=7)
    fig.suptitle(
        f"falls of the trained deterministic policies on the validation episodes ({store.root.name})", fontsize=10
    )
    return fig


DRAW = {
    "learning-curves": learning_curves,
    "comparison": comparison,
    "frontier": frontier,
    "rcvar-alpha": rcvar_alpha,
    "histograms": histograms,
}
FAMILY_DRAW = {"optimal-action": optimal_action, "criteria": criteria}
GRID_DRAW = {"fixed-policies": fixed_policies, "layout": layout}
TRADING_DRAW = {"action-map": action_map}
ROBOT_DRAW = {"fall-rates": fall_rates}
ALL_KINDS = (*DRAW, *FAMILY_DRAW, *GRID_DRAW, *TRADING_DRAW, *ROBOT_DRAW)
NEEDS = {
    "optimal-action": "an env with a one-parameter family of fixed policies (bandit, point-reacher, "
    "noisy-point-reacher)",
    "criteria": "an env with fixed policies (bandit, point reachers, garden, bridge)",
    "fixed-policies": "the tabular grid-worlds (garden, bridge)",
    "layout": "the tabular grid-worlds (garden, bridge)",
    "action-map": "the trading task",
    "fall-rates": "an env whose episodes can end early (the robots: hopper-brax, walker-brax, hopper, walker, ...)",
}  # what the figures beyond KINDS need


def kinds_for(env) -> tuple[str, ...]:
    """The figures `plot all` draws for a sweep on `env`."""
    numeric = env.policy_family() is not None
    grid = env.tabular_model() is not None
    trading = "flat_share" in env.evaluation_columns
    robot = "termination_rate" in env.evaluation_columns
    return (
        KINDS
        + (tuple(FAMILY_DRAW) if numeric else ())
        + (("criteria",) if grid else ())
        + (tuple(GRID_DRAW) if grid else ())
        + (tuple(TRADING_DRAW) if trading else ())
        + (tuple(ROBOT_DRAW) if robot else ())
    )


def plot(kind: str, results_dir, out_dir=None) -> list[Path]:
    """Draw one figure kind (or "all") of the sweep in `results_dir`; returns the files written."""
    if kind != "all" and kind not in ALL_KINDS:
        raise RewardRiskError(f"unknown figure {kind!r}; valid: all, {', '.join(ALL_KINDS)}")
    store = ResultsStore(results_dir)
    env_name = store.config()["config"]["env"]
    directory = Path(out_dir) if out_dir else store.root / "figures"
    env = store.make_env()
    names = kinds_for(env)
    if kind != "all" and kind not in names:
        raise RewardRiskError(f"figure {kind!r} is for {NEEDS[kind]}, not {env_name}")
    paths = []
    for name in names if kind == "all" else (kind,):
        figure = (
            GRID_DRAW[name](env_name)
            if name in GRID_DRAW
            else {**DRAW, **FAMILY_DRAW, **TRADING_DRAW, **ROBOT_DRAW}[name](store)
        )
        paths += _save(figure, directory, name)
    return paths
