"""Figures of a sweep (docs/math.md §6), drawn from its results store; docs/figures.md
lists them next to the paper's.

This module is the registry: every figure's name, caption, what it needs of the env, and
where its drawing lives, without importing matplotlib (the CLI's choices come from here).
The drawings are grouped by what they show: `training` (learning curves, comparison),
`policies` (frontier, RCVaR vs alpha, histograms), `families` (optimal action, criteria),
`grids` (fixed policies, layout), `trading` (action map) and `robots` (fall rates).

Each figure is two steps: `<drawing>_data(store)` (or `(env)` for a figure of the env alone)
gathers its numbers from the results store as plain JSON data, and `<drawing>(data)` draws
them without reading anything else. `render.plot` does both and writes FIGURES/<name>.json
(the numbers, to draw them again in one's own style) and <name>.png and .pdf, atomically.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING

from rewardrisk.errors import RewardRiskError

if TYPE_CHECKING:  # the registry stays light: the CLI reads its names at start-up
    from rewardrisk.envs import Env


def _always(env: Env) -> bool:
    return True


def _has_family(env: Env) -> bool:
    return env.policy_family() is not None


def _has_fixed_policies(env: Env) -> bool:
    return env.policy_family() is not None or env.tabular_model() is not None


def _is_tabular(env: Env) -> bool:
    return env.tabular_model() is not None


def _trades(env: Env) -> bool:
    return env.holds_positions


def _ends_early(env: Env) -> bool:
    return env.ends_early


def _films(env: Env) -> bool:
    return env.ends_early and env.renders


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    name: str
    summary: str  # one line, for `rewardrisk plot --help`
    caption: str
    draw: str  # "module:function" under this package
    applies: Callable[[Env], bool] = _always
    needs: str = ""  # who it is for, in the refusal elsewhere
    of_env: bool = False  # drawn from the env alone, not from the store

    def drawing(self) -> Callable:
        """data -> the matplotlib Figure."""
        return self._function("")

    def gathering(self) -> Callable:
        """The store (the env, for a figure of the env alone) -> the figure's data (`render.figure`
        turns numpy values into JSON ones)."""
        return self._function("_data")

    def _function(self, suffix: str) -> Callable:
        module, function = self.draw.split(":")
        return getattr(importlib.import_module(f"{__name__}.{module}"), function + suffix)


FIGURES = {
    spec.name: spec
    for spec in (
        FigureSpec(
            "learning-curves",
            "objective vs env steps, per algorithm and level",
            "The training objective of each algorithm and risk level against env steps (mean and std over "
            "seeds), at the run's target level; dashed, where the env has one: the optimum over fixed policies "
            "at that level; dotted, under RCVaR's curriculum: the objective at the iteration's alpha_k.",
            "training:learning_curves",
        ),
        FigureSpec(
            "comparison",
            "every algorithm at its comparison level: J and RMAD vs env steps",
            "Every algorithm at its comparison level on one plot: the expected reward J and the RMAD of the "
            "training batch, whose action noise adds risk; at the end (x) the same measures of each trained "
            "deterministic policy, and dashed those of each algorithm's optimal deterministic fixed policy.",
            "training:comparison",
        ),
        FigureSpec(
            "frontier",
            "trained policies on the J-RMAD / J-volatility planes",
            "Each trained deterministic policy on the J-RMAD and J-volatility planes, over the fixed-policy "
            "family. Exact values where the env has a closed form or a tabular model; otherwise Monte Carlo "
            "estimates with 95% bootstrap intervals.",
            "policies:frontier",
        ),
        FigureSpec(
            "rcvar-alpha",
            "RCVaR vs alpha of the trained policies",
            "RCVaR at every alpha of the trained policies, next to the best fixed policy at each alpha.",
            "policies:rcvar_alpha",
        ),
        FigureSpec(
            "histograms",
            "occupancy-sampled rewards, RCVaR at alpha 0.1 and 0.5",
            "Rewards sampled from the occupancy measure under each level's first trained seed, with RCVaR at "
            "alpha 0.1 and 0.5 and the expected reward marked.",
            "policies:histograms",
        ),
        FigureSpec(
            "optimal-action",
            "(bandit, point reachers) optimal action / speed vs risk level",
            "The optimal fixed action (bandit) or speed (Point Reachers) against each criterion's risk level: "
            "brute force over the family, the closed form where there is one, and the trained policies' action "
            "at the start. Training optimises a Gaussian policy with a fixed std, whose best mean sits below "
            "the deterministic optimum at some levels (docs/math.md §6).",
            "families:optimal_action",
            _has_family,
            "an env with a one-parameter family of fixed policies (bandit, point-reacher, noisy-point-reacher)",
        ),
        FigureSpec(
            "criteria",
            "the fixed policies each criterion chooses over its levels",
            "The fixed policies on the J-RMAD and J-volatility planes; marked: the policies that Mean-RMAD, "
            "RCVaR and Mean-Volatility choose at some level of their risk parameter.",
            "families:criteria",
            _has_fixed_policies,
            "an env with fixed policies (bandit, point reachers, garden, bridge)",
        ),
        FigureSpec(
            "fixed-policies",
            "(garden, bridge) exact values of the fixed policies vs level",
            "The exact Mean-RMAD, RCVaR and Mean-Volatility of each named fixed policy against the risk level.",
            "grids:fixed_policies",
            _is_tabular,
            "the tabular grid-worlds (garden, bridge)",
            of_env=True,
        ),
        FigureSpec(
            "layout",
            "(garden, bridge) the grid, its key, the fixed policies' routes",
            "The grid, its key, and each fixed policy's intended route from the start.",
            "grids:layout",
            _is_tabular,
            "the tabular grid-worlds (garden, bridge)",
            of_env=True,
        ),
        FigureSpec(
            "action-map",
            "(trading) positions on each validation day",
            "Short, flat or long: the trained deterministic policy's position on each validation day at each "
            "decision time.",
            "trading:action_map",
            _trades,
            "the trading task",
        ),
        FigureSpec(
            "fall-rates",
            "(robots) fall rate, episode length and forward velocity",
            "How often each trained deterministic policy falls (its episode terminates before the horizon) on "
            "the validation episodes, how long the episodes last and how fast it moves forward; bars: the mean "
            "over seeds, dots: the seeds. A fall is absorbing with reward 0 (docs/math.md §1.2, §5).",
            "robots:fall_rates",
            _ends_early,
            "an env whose episodes can end early (the robots: hopper-brax, walker-brax, hopper, walker, ...)",
        ),
        FigureSpec(
            "gait",
            "(robots) the gait of the most risk-neutral and most risk-averse policy, as frames",
            "The paper's Figures 9-10: one validation episode of the trained deterministic policy at the most "
            "risk-neutral and the most risk-averse level of the comparison algorithm (RMAD-TRPO at lam 0 and 0.5 "
            "on the Hopper), eight evenly spaced frames each, rendered offscreen; the report plays both episodes.",
            "robots:gait",
            _films,
            "a robot that renders (hopper-brax, walker-brax, hopper, walker, hopper-mujoco, walker-mujoco)",
        ),
    )
}
NAMES = tuple(FIGURES)
CAPTIONS = {name: spec.caption for name, spec in FIGURES.items()}


def not_for(name: str, env_name: str) -> RewardRiskError:
    """The error of a figure asked of an env it does not apply to."""
    return RewardRiskError(f"figure {name!r} is for {FIGURES[name].needs}, not {env_name}")


def figures_for(env: Env) -> tuple[str, ...]:
    """The figures `plot all` draws for a sweep on `env`."""
    return tuple(name for name, spec in FIGURES.items() if spec.applies(env))
