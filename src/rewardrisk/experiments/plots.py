"""Figures of a sweep (docs/math.md §6), drawn from its results store.

    learning-curves  training objective vs env steps, mean and std over seeds,
                     per algorithm and risk level (the optimum dashed)
    frontier         J vs RMAD and J vs volatility of the trained deterministic
                     policies, over the brute-force fixed-policy family
    rcvar-alpha      RCVaR(alpha) of the trained policies (RCVaR algorithms if
                     any), next to the best fixed policy at each alpha
    histograms       occupancy-sampled rewards (docs/math.md §5) of each level's first
                     seed, its RCVaR marked
    fixed-policies   (Garden, Bridge) each fixed policy's exact Mean-RMAD vs lam,
                     RCVaR vs alpha, Mean-Volatility vs beta
    layout           (Garden, Bridge) the grid and the fixed policies' routes
    action-map       (trading) the position of each level's first seed on every validation
                     day (rows) at every time of day (columns): short, flat or long
Each is written as FIGURES/<kind>.png and .pdf, atomically.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from matplotlib.colors import ListedColormap, to_rgb  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from rewardrisk import envs  # noqa: E402
from rewardrisk.errors import RewardRiskError  # noqa: E402
from rewardrisk.evaluation.optimum import exact_policy_values  # noqa: E402
from rewardrisk.experiments.store import ResultsStore, optimum_by_level  # noqa: E402
from rewardrisk.io import atomic_write_bytes  # noqa: E402

KINDS = ("learning-curves", "frontier", "rcvar-alpha", "histograms")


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


def _axes(ax, title, xlabel, ylabel) -> None:
    if title:
        ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)


def learning_curves(store: ResultsStore, metric: str = "objective"):
    groups = _by_algo(_finished(store))
    fig, axes = _grid(len(groups))
    for ax, (algo, runs) in zip(axes, groups.items()):
        best = optimum_by_level(store.optimum(algo))
        for color, level in zip(plt.cm.viridis(np.linspace(0, 0.9, len(_levels(runs)))), _levels(runs)):
            frames = [store.metrics(r) for r in runs if r.level == level]
            steps = frames[0]["env_steps"].to_numpy()
            values = np.stack([f[metric].to_numpy() for f in frames])
            mean, std = values.mean(0), values.std(0)
            ax.plot(steps, mean, color=color, lw=1.2, label=_label(runs[0], level))
            ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, lw=0)
            opt = best.get(0.0 if level is None else level)
            if opt is not None:
                ax.axhline(opt["value"], color=color, ls="--", lw=0.8)
        _axes(ax, algo, "env steps", f"{metric} (training batch)")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    fig.suptitle(f"learning curves: mean and std over seeds; dashed: optimum ({store.root.name})", fontsize=10)
    return fig


def frontier(store: ResultsStore):
    runs = _finished(store)
    fam = store.family()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), layout="constrained")
    for ax, x in zip(axes, ("rmad", "volatility")):
        if fam and fam.get("exact"):  # a few named policies, evaluated exactly
            ax.scatter(fam[x], fam["J"], marker="*", s=90, color="0.3", label="fixed policies (exact)", zorder=3)
            for name, xv, jv in zip(fam["grid"], fam[x], fam["J"]):
                ax.annotate(name, (xv, jv), fontsize=7, xytext=(4, 4), textcoords="offset points")
        elif fam:
            ax.plot(fam[x], fam["J"], color="0.5", lw=1.5, label=f"fixed policies ({fam['param']})", zorder=1)
        for i, (algo, group) in enumerate(_by_algo(runs).items()):
            evs = [store.evaluation(r) for r in group]
            ax.scatter([e[x] for e in evs], [e["J"] for e in evs], s=18, color=f"C{i}", label=algo, zorder=2)
        _axes(ax, None, "RMAD" if x == "rmad" else "volatility", "J (expected reward)")
    fig.suptitle("trained deterministic policies over the brute-force fixed-policy family", fontsize=10)
    return fig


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
            ax.plot(alphas, np.mean([[c[k] for k in keys] for c in curves], 0), color=color, marker=".",
                    label=_label(runs[0], level))  # fmt: skip
        if fam:
            ax.plot(fam["alphas"], np.max(np.asarray(fam["rcvar"]), axis=1), "k--", lw=1, label="best fixed policy")
        _axes(ax, algo, "alpha", "RCVaR (mean over seeds)")
    fig.suptitle("RCVaR vs alpha of the trained policies", fontsize=10)
    return fig


def histograms(store: ResultsStore):
    groups = _by_algo(_finished(store))
    n_cols = max(len(_levels(g)) for g in groups.values())
    fig, axes = plt.subplots(len(groups), n_cols, figsize=(2.8 * n_cols, 2.2 * len(groups)), squeeze=False,
                             layout="constrained")
    for row, (algo, runs) in zip(axes, groups.items()):
        for ax in row[len(_levels(runs)) :]:
            ax.set_visible(False)
        for ax, level in zip(row, _levels(runs)):
            ev = store.evaluation(next(r for r in runs if r.level == level))
            edges, density = np.asarray(ev["histogram"]["edges"]), np.asarray(ev["histogram"]["density"])
            ax.stairs(density, edges, fill=True, alpha=0.6)
            ax.axvline(ev["rcvar"], color="C3", lw=1.2, label=f"RCVaR@{ev['rcvar_alpha']:g}")
            ax.axvline(ev["J"], color="k", lw=0.8, ls=":", label="J")
            ax.set_title(f"{algo} {_label(runs[0], level)}", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.legend(fontsize=6)
    fig.suptitle("occupancy-sampled rewards of each level's first seed", fontsize=10)
    return fig


def fixed_policies(env_name: str):
    """An env with named fixed policies (Garden, Bridge): each one's exact Mean-RMAD vs lam,
    RCVaR vs alpha, Mean-Volatility vs beta."""
    sweeps = (("lam", np.linspace(0, 4, 161), "rmad-ppo", "Mean-RMAD"),
              ("alpha", np.linspace(0.005, 1, 200), "rcvar-ppo", "RCVaR"),
              ("beta", np.linspace(0, 5, 101), "trvo", "Mean-Volatility"))  # fmt: skip
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), layout="constrained")
    for ax, (param, grid, algo, title) in zip(axes, sweeps):
        names, values = exact_policy_values(env_name, algo, grid)
        for name, column in zip(names, values.T):
            ax.plot(grid, column, label=name)
        if param == "lam":
            ax.axvline(0.5, color="k", ls=":", lw=1, label="lam = 1/2 (coherent below)")
        _axes(ax, f"{title} of the fixed policies", param, title)
    fig.suptitle(f"{env_name}: exact evaluation of the fixed policies", fontsize=10)
    return fig


COLOURS = {".": "#f4f1e8", "-": "#c8a27a", "=": "#e0b050", "S": "#9ec5e8", "G": "#6cc070", "#": "#3c8d3c",
           "~": "#50607a"}  # fmt: skip


def layout(env_name: str):
    """A picture of a grid-world with each fixed policy's intended route from the start."""
    env = envs.make(env_name)
    picture = np.array([[to_rgb(COLOURS.get(c, "#ffffff")) for c in row] for row in env.grid])
    fig, ax = plt.subplots(figsize=(0.6 * env.shape[1] + 2.5, 0.6 * env.shape[0] + 0.8), layout="constrained")
    ax.imshow(picture)
    for (r, c), ch in np.ndenumerate(env.grid):
        ax.text(c, r, ch, ha="center", va="center", fontsize=8, color="0.2")
    for i, (name, cells) in enumerate(env.routes().items()):
        shift = 0.12 * (i - 1)  # side by side where routes share cells
        ax.plot([c + shift for _, c in cells], [r + shift for r, _ in cells], marker="o", ms=3, lw=1.5,
                color=f"C{i}", label=name)  # fmt: skip
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    ax.set_title(f"{env_name}: layout and the fixed policies' intended routes", fontsize=9)
    return fig


POSITION_COLOURS = (("short", "#d6604d"), ("flat", "#f0f0f0"), ("long", "#4393c3"))


def action_map(store: ResultsStore):
    """Validation days x time of day, coloured by the deterministic policy's position; one panel
    per algorithm and risk level (its first seed), with the share of flat decisions."""
    panels = []
    for algo, runs in _by_algo(_finished(store)).items():
        for level in _levels(runs):
            run = next(r for r in runs if r.level == level)
            panels.append((run, level, store.evaluation(run)))
    if "action_map" not in panels[0][2]:
        raise RewardRiskError(f"figure 'action-map' is for the trading task, not {store.config()['config']['env']}")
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
    fig.legend(handles=[Patch(facecolor=c, edgecolor="0.5", label=n) for n, c in POSITION_COLOURS], loc="outside lower center",
               ncols=3, fontsize=8)  # fmt: skip
    fig.suptitle(f"positions of the trained deterministic policies on the validation days ({store.root.name})",
                 fontsize=10)  # fmt: skip
    return fig


DRAW = {"learning-curves": learning_curves, "frontier": frontier, "rcvar-alpha": rcvar_alpha, "histograms": histograms}
GRID_DRAW = {"fixed-policies": fixed_policies, "layout": layout}
TRADING_DRAW = {"action-map": action_map}


def plot(kind: str, results_dir, out_dir=None) -> list[Path]:
    """Draw one figure kind (or "all") of the sweep in `results_dir`; returns the files written."""
    if kind != "all" and kind not in DRAW and kind not in GRID_DRAW and kind not in TRADING_DRAW:
        raise RewardRiskError(f"unknown figure {kind!r}; valid: all, {', '.join((*KINDS, *GRID_DRAW, *TRADING_DRAW))}")
    store = ResultsStore(results_dir)
    env_name = store.config()["config"]["env"]
    directory = Path(out_dir) if out_dir else store.root / "figures"
    env = store.make_env()
    grid = env.tabular_model() is not None
    trading = "flat_share" in env.evaluation_columns
    if kind in GRID_DRAW and not grid:
        raise RewardRiskError(f"figure {kind!r} is for the tabular grid-worlds (garden, bridge), not {env_name}")
    if kind in TRADING_DRAW and not trading:
        raise RewardRiskError(f"figure {kind!r} is for the trading task, not {env_name}")
    names = KINDS + (tuple(GRID_DRAW) if grid else ()) + (tuple(TRADING_DRAW) if trading else ())
    paths = []
    for name in names if kind == "all" else (kind,):
        figure = GRID_DRAW[name](env_name) if name in GRID_DRAW else {**DRAW, **TRADING_DRAW}[name](store)
        paths += _save(figure, directory, name)
    return paths
