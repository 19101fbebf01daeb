"""The trained deterministic policies: on the risk/return planes, RCVaR against alpha, reward
histograms."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from rewardrisk.experiments.figures.common import (
    by_algo,
    finished,
    level_label,
    levels_of,
    panel_grid,
    style_axes,
    subplots,
)
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.risk import objectives as o

HISTOGRAM_ALPHAS = (0.1, 0.5)  # the two RCVaR levels marked on every histogram


def exact_family(env, alphas=()):
    """The family's exact J, RMAD, volatility (and RCVaR on `alphas`) on a fine grid, from the closed form."""
    fam = env.policy_family()
    grid = np.linspace(float(fam.grid.min()), float(fam.grid.max()), 401)
    out = {"param": fam.param_name, "grid": grid, **env.closed_form_measures(grid), "alphas": list(alphas)}
    out["rcvar"] = [env.closed_form(grid, o.RCVaR(alpha=float(a))) for a in alphas]  # type: ignore[call-arg]
    return out


def exact_point(env, ev) -> dict | None:
    """A trained policy's exact J, RMAD and volatility, where the env gives them."""
    if "exact_J" in ev:
        return {k: ev[f"exact_{k}"] for k in ("J", "rmad", "volatility")}
    if env.has_closed_form and ev.get("mean_action") is not None:  # a store written before exact_J was kept
        return {k: float(v) for k, v in env.closed_form_measures(ev["mean_action"]).items()}
    return None


def frontier(store: ResultsStore):
    runs = finished(store)
    fam = store.family()
    env = store.env
    evaluations = {algo: [store.result(r) for r in group] for algo, group in by_algo(runs).items()}
    exact = {algo: [exact_point(env, e) for e in evs] for algo, evs in evaluations.items()}
    exact_points = all(p is not None for points in exact.values() for p in points)
    fig, axes = subplots(1, 2, figsize=(10, 4.2))
    for ax, x in zip(axes, ("rmad", "volatility")):
        if env.has_closed_form:
            curve = exact_family(env)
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
                points = [p for p in exact[algo] if p is not None]  # all of them, here
                ax.scatter(
                    [p[x] for p in points],
                    [p["J"] for p in points],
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
        style_axes(ax, None, "RMAD" if x == "rmad" else "volatility", "J (expected reward)")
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
    groups = by_algo(finished(store))
    chosen = {a: g for a, g in groups.items() if a.startswith("rcvar")} or groups
    fam = store.family()
    fig, axes = panel_grid(len(chosen))
    for ax, (algo, runs) in zip(axes, chosen.items()):
        for color, level in zip(colormaps["viridis"](np.linspace(0, 0.9, len(levels_of(runs)))), levels_of(runs)):
            curves = [store.result(r)["rcvar_curve"] for r in runs if r.level == level]
            alphas = sorted(float(a) for a in curves[0])
            keys = sorted(curves[0], key=float)
            ax.plot(
                alphas,
                np.mean([[c[k] for k in keys] for c in curves], 0),
                color=color,
                marker=".",
                label=level_label(runs[0], level),
            )
        if fam:
            ax.plot(fam["alphas"], np.max(np.asarray(fam["rcvar"]), axis=1), "k--", lw=1, label="best fixed policy")
        style_axes(ax, algo, "alpha", "RCVaR (mean over seeds)")
    fig.suptitle("RCVaR vs alpha of the trained policies", fontsize=10)
    return fig


def _rcvar_at(ev, alpha):
    """The evaluation's RCVaR at the grid alpha nearest `alpha`, and that alpha."""
    curve = {float(a): v for a, v in ev["rcvar_curve"].items()}
    nearest = min(curve, key=lambda a: abs(a - alpha))
    return nearest, curve[nearest]


def histograms(store: ResultsStore):
    groups = by_algo(finished(store))
    n_cols = max(len(levels_of(g)) for g in groups.values())
    fig, axes = subplots(len(groups), n_cols, figsize=(2.9 * n_cols, 2.3 * len(groups) + 0.6), squeeze=False)
    marks: dict[str, Any] = {}
    for row, (algo, runs) in zip(axes, groups.items()):
        for ax in row[len(levels_of(runs)) :]:
            ax.set_visible(False)
        for ax, level in zip(row, levels_of(runs)):
            ev = store.result(next(r for r in runs if r.level == level))
            edges, density = np.asarray(ev["histogram"]["edges"]), np.asarray(ev["histogram"]["density"])
            ax.stairs(density, edges, fill=True, alpha=0.6, color="C0")
            for color, alpha in zip(("C3", "C1"), HISTOGRAM_ALPHAS):
                used, value = _rcvar_at(ev, alpha)
                ax.axvline(value, color=color, lw=1.2)
                marks.setdefault(f"RCVaR at alpha {used:g}", Line2D([], [], color=color, lw=1.2))
            ax.axvline(ev["J"], color="k", lw=0.9, ls=":")
            _readable_range(ax, edges)
            ax.set_title(f"{algo} {level_label(runs[0], level)}", fontsize=8)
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
