"""The trained deterministic policies: on the risk/return planes, RCVaR against alpha, reward
histograms (each as `<name>_data(store)`, then the drawing `<name>(data)`)."""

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

HISTOGRAM_ALPHAS = (0.1, 0.5)  # the two RCVaR levels marked on every histogram


def exact_point(ev) -> dict | None:
    """A trained policy's exact J, RMAD and volatility, where the env gives them."""
    if "exact_J" in ev:
        return {k: ev[f"exact_{k}"] for k in ("J", "rmad", "volatility")}
    return None


def frontier_data(store: ResultsStore) -> dict:
    """The fixed-policy family on the J-RMAD and J-volatility planes (exact curve, named policies or
    Monte Carlo), and each trained deterministic policy: exact where the env gives it, otherwise the
    Monte Carlo estimate with its 95% bootstrap intervals."""
    runs = finished(store)
    fam = store.family()
    env = store.env
    evaluations = {algo: [store.result(r) for r in group] for algo, group in by_algo(runs).items()}
    exact = {algo: [exact_point(e) for e in evs] for algo, evs in evaluations.items()}
    exact_points = all(p is not None for points in exact.values() for p in points)
    if env.has_closed_form:
        curve = store.exact_curves()["family"]
        family = {"kind": "exact curve", **{k: curve[k] for k in ("param", "J", "rmad", "volatility")}}
    elif fam:
        kind = "named" if fam.get("exact") else "Monte Carlo curve"
        family = {"kind": kind, **{k: fam[k] for k in ("param", "grid", "J", "rmad", "volatility")}}
    else:
        family = None
    algorithms = []
    for algo, evs in evaluations.items():
        if exact_points:
            points = [{k: p[k] for k in ("J", "rmad", "volatility")} for p in exact[algo] if p is not None]
        else:  # 95% bootstrap intervals, where evaluated with them
            points = [
                {**{k: e[k] for k in ("J", "rmad", "volatility")}, "ci": e.get("measures", {}).get("ci", {})}
                for e in evs
            ]
        algorithms.append({"algo": algo, "points": points})
    return {"exact_points": exact_points, "family": family, "algorithms": algorithms}


def frontier(data: dict):
    fig, axes = subplots(1, 2, figsize=(10, 4.2))
    fam = data["family"]
    for ax, x in zip(axes, ("rmad", "volatility")):
        if fam and fam["kind"] == "named":  # a few named policies, evaluated exactly
            ax.scatter(fam[x], fam["J"], marker="*", s=90, color="0.3", label="fixed policies (exact)", zorder=3)
            for name, xv, jv in zip(fam["grid"], fam[x], fam["J"]):
                ax.annotate(name, (xv, jv), fontsize=7, xytext=(4, 4), textcoords="offset points")
        elif fam:
            how = "exact" if fam["kind"] == "exact curve" else "Monte Carlo"
            ax.plot(fam[x], fam["J"], color="0.5", lw=1.5, label=f"fixed policies ({fam['param']}, {how})", zorder=1)
        for i, algo in enumerate(data["algorithms"]):
            points = algo["points"]
            xs, js = [p[x] for p in points], [p["J"] for p in points]
            if data["exact_points"]:
                ax.scatter(xs, js, s=18, color=f"C{i}", label=algo["algo"], zorder=2)
                continue
            ax.errorbar(
                xs,
                js,
                xerr=_errors(xs, [p["ci"].get(x) for p in points]),
                yerr=_errors(js, [p["ci"].get("expected_reward") for p in points]),
                fmt="o",
                ms=4,
                lw=0.7,
                color=f"C{i}",
                label=algo["algo"],
                zorder=2,
            )
        style_axes(ax, None, "RMAD" if x == "rmad" else "volatility", "J (expected reward)")
    how = (
        "exact values (closed form or dynamic programming)"
        if data["exact_points"]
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


def rcvar_alpha_data(store: ResultsStore) -> dict:
    """Per RCVaR algorithm (or every algorithm, where none is) and level: RCVaR on the evaluation's
    alphas, mean over seeds; and the best fixed policy's at each alpha."""
    groups = by_algo(finished(store))
    chosen = {a: g for a, g in groups.items() if a.startswith("rcvar")} or groups
    fam = store.family()
    panels = []
    for algo, runs in chosen.items():
        curves = []
        for level in levels_of(runs):
            stored = [store.result(r)["rcvar_curve"] for r in runs if r.level == level]
            keys = sorted(stored[0], key=float)
            curves.append(
                {
                    "label": level_label(runs[0], level),
                    "alphas": [float(k) for k in keys],
                    "rcvar": np.mean([[c[k] for k in keys] for c in stored], 0).tolist(),
                }
            )
        panels.append({"algo": algo, "curves": curves})
    best = {"alphas": fam["alphas"], "rcvar": np.max(np.asarray(fam["rcvar"]), axis=1).tolist()} if fam else None
    return {"panels": panels, "best_fixed": best}


def rcvar_alpha(data: dict):
    fig, axes = panel_grid(len(data["panels"]))
    for ax, panel in zip(axes, data["panels"]):
        curves = panel["curves"]
        for color, curve in zip(colormaps["viridis"](np.linspace(0, 0.9, len(curves))), curves):
            ax.plot(curve["alphas"], curve["rcvar"], color=color, marker=".", label=curve["label"])
        if data["best_fixed"]:
            best = data["best_fixed"]
            ax.plot(best["alphas"], best["rcvar"], "k--", lw=1, label="best fixed policy")
        style_axes(ax, panel["algo"], "alpha", "RCVaR (mean over seeds)")
    fig.suptitle("RCVaR vs alpha of the trained policies", fontsize=10)
    return fig


def _rcvar_at(ev, alpha):
    """The evaluation's RCVaR at the grid alpha nearest `alpha`, and that alpha."""
    curve = {float(a): v for a, v in ev["rcvar_curve"].items()}
    nearest = min(curve, key=lambda a: abs(a - alpha))
    return nearest, curve[nearest]


def histograms_data(store: ResultsStore) -> dict:
    """Per algorithm and level, its first seed's occupancy-sampled reward histogram, with RCVaR at
    the evaluation's alphas nearest `HISTOGRAM_ALPHAS`, and J."""
    rows = []
    for algo, runs in by_algo(finished(store)).items():
        cells = []
        for level in levels_of(runs):
            ev = store.result(next(r for r in runs if r.level == level))
            cells.append(
                {
                    "title": f"{algo} {level_label(runs[0], level)}",
                    "edges": ev["histogram"]["edges"],
                    "density": ev["histogram"]["density"],
                    "rcvar": [dict(zip(("alpha", "value"), _rcvar_at(ev, a))) for a in HISTOGRAM_ALPHAS],
                    "J": ev["J"],
                }
            )
        rows.append(cells)
    return {"rows": rows}


def histograms(data: dict):
    rows = data["rows"]
    n_cols = max(len(cells) for cells in rows)
    fig, axes = subplots(len(rows), n_cols, figsize=(2.9 * n_cols, 2.3 * len(rows) + 0.6), squeeze=False)
    marks: dict[str, Any] = {}
    for row, cells in zip(axes, rows):
        for ax in row[len(cells) :]:
            ax.set_visible(False)
        for ax, cell in zip(row, cells):
            edges, density = np.asarray(cell["edges"]), np.asarray(cell["density"])
            ax.stairs(density, edges, fill=True, alpha=0.6, color="C0")
            for color, mark in zip(("C3", "C1"), cell["rcvar"]):
                ax.axvline(mark["value"], color=color, lw=1.2)
                marks.setdefault(f"RCVaR at alpha {mark['alpha']:g}", Line2D([], [], color=color, lw=1.2))
            ax.axvline(cell["J"], color="k", lw=0.9, ls=":")
            _readable_range(ax, edges)
            ax.set_title(cell["title"], fontsize=8)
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
