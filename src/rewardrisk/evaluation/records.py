"""A trained run's evaluation as a typed record, and the evaluators an env's capabilities add.

Every run gets the measures of docs/math.md §2 on its validation episodes (`Evaluation`'s
fields). What else is evaluated depends on the env. Each capability has an evaluator that adds
its own entries to `Evaluation.extras`:

- `exact`: a closed form or a tabular model gives the exact score (`evaluation.exact`);
- `positions`: the trading task, where the policy holds positions on the validation days;
- `start_action`: the bandit's action, a Point Reacher's speed as it sets off (`mean_action`);
- `episode_ends`: envs whose episodes can end early (the robots): falls, lengths, step metrics.

`Evaluation.to_dict()` is the evaluation.json layout: the fields, then the extras, flat.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.compute import programs
from rewardrisk.evaluation.episodes import Episodes
from rewardrisk.evaluation.exact import exact_evaluations
from rewardrisk.evaluation.trading import position_evaluations
from rewardrisk.rl.trained import actor


@dataclasses.dataclass
class Evaluation:
    """One trained run's deterministic policy on its validation episodes (and the stochastic one's objective)."""

    level: float | None  # None: a risk-neutral algorithm
    seed: int
    objective: float  # the run's own objective, estimated
    objective_ci: list[float]  # its 95% bootstrap interval
    J: float
    rmad: float
    volatility: float
    rcvar_alpha: float  # the algorithm's alpha (RCVaR algorithms) or the config's metric_alpha
    rcvar: float
    return_mean: float
    stochastic_objective: float  # the objective of the stochastic (training) policy
    rcvar_curve: dict[str, float]  # RCVaR at every evaluated alpha
    histogram: dict[str, list[float]]  # occupancy-sampled rewards: edges and density
    measures: dict[str, Any]  # every measure of docs/math.md §2, with intervals
    extras: dict[str, Any] = dataclasses.field(default_factory=dict)  # the env's evaluators'

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extras"}
        return out | self.extras


@dataclasses.dataclass(frozen=True)
class Context:
    """What an evaluator may read: the runs' policies (leaves stacked [n_runs, ...]) and episodes."""

    env: Any
    policy: Any
    policy_params: Any
    objectives: list
    episodes: Episodes  # the deterministic policy's, stacked [n_runs, ...]
    seed: int


def exact(ctx: Context) -> list[dict]:
    return exact_evaluations(ctx.env, ctx.policy, ctx.policy_params, ctx.objectives)


def positions(ctx: Context) -> list[dict]:
    return position_evaluations(ctx.env, ctx.policy, ctx.policy_params)


def start_actions(env, policy, policy_params, seed: int, n_starts: int = 256) -> list[float]:
    """Per run, the deterministic policy's mean |action| at `n_starts` start states: the bandit's one
    action (its observation never changes), a Point Reacher's speed as it sets off (from farther than
    2 from 0, where a fixed-speed policy moves at its full speed)."""

    def mean_actions(stacked_params):  # the starts drawn inside the program: one compiled call
        obs, _ = env.evaluation_starts(jax.random.PRNGKey(seed), n_starts)

        def mean_action(params):
            actions = jax.vmap(lambda x: actor(policy, params, True)(None, x))(obs)
            return jnp.mean(jnp.abs(env.clip_action(actions)))  # as the env takes them

        return jax.vmap(mean_action)(stacked_params)

    program = programs.CachedProgram(mean_actions, programs.key_of(env, policy, seed, n_starts), "start-actions")
    return [float(v) for v in np.asarray(program(policy_params))]


def start_action(ctx: Context) -> list[dict]:
    return [{"mean_action": a} for a in start_actions(ctx.env, ctx.policy, ctx.policy_params, ctx.seed)]


def episode_ends(ctx: Context) -> list[dict]:
    """How often each run's episodes terminate, how long they last, and the env's step metrics."""
    rows = []
    for i in range(len(ctx.objectives)):
        run = jax.tree.map(lambda x: np.asarray(x[i]), ctx.episodes)
        row = {"termination_rate": float(np.mean(run.terminated)), "episode_length": float(np.mean(run.lengths))}
        rows.append(row | run.step_means())  # e.g. a robot's mean forward velocity
    return rows


def _exact_capable(env) -> bool:
    return env.has_closed_form or env.tabular_model() is not None


# (applies to env, evaluator), in the order their entries appear in an evaluation
EVALUATORS: tuple[tuple[Callable[[Any], bool], Callable[[Context], list[dict]]], ...] = (
    (_exact_capable, exact),
    (lambda env: env.holds_positions, positions),
    (lambda env: env.reports_start_action, start_action),
    (lambda env: env.ends_early, episode_ends),
)


def env_extras(ctx: Context) -> list[dict]:
    """Every evaluator `ctx.env` has, merged per run."""
    rows: list[dict] = [{} for _ in ctx.objectives]
    for applies, evaluator in EVALUATORS:
        if applies(ctx.env):
            for row, extra in zip(rows, evaluator(ctx)):
                row.update(extra)
    return rows
