"""Exact scores of trained policies, wherever the environment can give them (docs/math.md §6).

- `closed_form`: an env whose observation never changes (the bandit) scores the
  deterministic policy's one action in closed form;
- `tabular_model`: the greedy policy's table is evaluated by dynamic programming
  and its behaviour classified against the named fixed policies.
Both also give the exact J, RMAD and volatility (`exact_J`, `exact_rmad`,
`exact_volatility`): the frontier places trained policies there, not at their
Monte Carlo estimates, whose noise (a standard error of 0.045 in J at the bandit's
riskiest action over 1000 episodes) would otherwise lift or sink them off the exact curve.
Other envs return nothing here; their runs are scored on validation episodes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.compute import programs
from rewardrisk.evaluation import tabular
from rewardrisk.risk.objectives import OBJECTIVES


def exact_evaluations(env, policy, policy_params, objectives) -> list[dict]:
    """One dict per run (leaves of `policy_params` stacked [n_runs, ...]), empty where nothing is exact."""
    n_runs = len(objectives)
    rows: list[dict] = [{} for _ in range(n_runs)]
    if env.has_closed_form:

        def mean_and_std(stacked_params):  # at the one observation the env ever shows, in one compiled call
            obs = env.observe(env.reset(jax.random.PRNGKey(0))[1])
            dist = jax.vmap(lambda p: policy.distribution(p, obs))(stacked_params)
            return dist[0][:, 0], jnp.exp(dist[1][:, 0])  # a Gaussian policy's (mean, log_std)

        program = programs.CachedProgram(mean_and_std, programs.key_of(env, policy), "closed-form-actions")
        means, stds = (np.asarray(x, np.float64) for x in program(policy_params))
        for row, mean, std, objective in zip(rows, means, stds, objectives):
            action = float(np.clip(mean, env.action_space.low, env.action_space.high))
            row["exact_objective"] = float(env.closed_form(action, objective))
            row.update({f"exact_{k}": float(v) for k, v in env.closed_form_measures(action).items()})
            row.update(stochastic_evaluation(env, float(mean), float(std), objective))
    model = env.tabular_model()
    if model is not None:
        for i, (row, objective) in enumerate(zip(rows, objectives)):
            row.update(tabular_evaluation(env, model, policy, jax.tree.map(lambda x: x[i], policy_params), objective))
    return rows


@functools.lru_cache(maxsize=256)
def _stochastic_optimum(env, std: float, objective_name: str, params: tuple) -> tuple[float, float]:
    objective = OBJECTIVES[objective_name](**dict(params))
    return env.stochastic_optimum(std, objective)


def stochastic_evaluation(env, mean: float, std: float, objective) -> dict:
    """What the training policy, Normal(mean, std^2), is against the best of its kind: mu*, the
    mean action that maximises the objective at the same std (the optimum the run optimises when its
    std is fixed), the objective there, and the stochastic gap of the trained mean to it, exact
    (docs/math.md §6). mu* is computed once per std and level."""
    params = tuple(sorted((k, float(v)) for k, v in objective.params.items()))
    optimal_mean, optimum = _stochastic_optimum(env, std, objective.name, params)
    trained = float(env.stochastic_closed_form(abs(mean), std, objective))
    return {
        "stochastic_optimal_action": optimal_mean,
        "stochastic_optimum": optimum,
        "stochastic_exact_objective": trained,
        "stochastic_gap": optimum - trained,
    }


def tabular_evaluation(env, model, policy, params, objective) -> dict:
    table = tabular.policy_table(model, policy, params, deterministic=True)
    r, w = tabular.model_distribution(model, table)
    with jax.enable_x64(True):
        exact = float(objective.value(np.asarray(r), np.asarray(w)))
    measures = tabular.exact_measures(r, w, alphas=())
    kind = tabular.classify(env, table)
    stochastic = tabular.classify(env, tabular.policy_table(model, policy, params, deterministic=False))
    return {
        "exact_objective": exact,
        "exact_J": measures["J"],
        "exact_rmad": measures["rmad"],
        "exact_volatility": measures["volatility"],
        "behaviour": kind["behaviour"],
        "nearest_policy": kind["nearest"],
        "signature_distance": kind["distance"],
        "goal_rate": kind["goal_rate"],
        "bad_rate": kind["bad_rate"],
        "stochastic_behaviour": stochastic["behaviour"],
        "stochastic_bad_rate": stochastic["bad_rate"],
    }
