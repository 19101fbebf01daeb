"""The optimum over an environment's fixed policies (docs/math.md §6), from its capabilities.

- a `policy_family()` (bandit: a fixed action in [0, 1]; Point Reachers: a fixed
  speed towards 0): every member is evaluated by Monte Carlo on `n_episodes`
  episodes with the same random numbers (common random numbers), under the
  algorithm's objective at every risk level; an env with a `closed_form` (the
  bandit) also gets its exact optimum;
- a `tabular_model()` (Garden, Bridge): its named fixed policies, evaluated
  exactly by dynamic programming (`evaluation.tabular`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk import envs
from rewardrisk.errors import RewardRiskError, quiet_coherence
from rewardrisk.evaluation.episodes import episodes_sample, rollout_episodes
from rewardrisk.evaluation.tabular import exact_measures, model_distribution
from rewardrisk.risk import measures as m
from rewardrisk.risk import objectives as o
from rewardrisk.rl import get_algorithm


def has_optimum(env) -> bool:
    """Whether `env` (an env, or a name) has fixed policies to find the optimum among."""
    env = envs.as_env(env)
    return env.policy_family() is not None or env.tabular_model() is not None


def family(env):
    fam = env.policy_family()
    if fam is None:
        raise RewardRiskError(f"{env.name} has no fixed-policy family to search")
    return fam


def exact_policy_atoms(env) -> dict:
    """name -> exact occupancy reward distribution (r, w) of each named fixed policy of `env` (or a name)."""
    model = envs.as_env(env).tabular_model()
    if model is None:
        raise RewardRiskError(f"{envs.as_env(env).name} has no tabular model")
    return {name: model_distribution(model, pi) for name, pi in model.policies.items()}


def _levels(algo, levels):
    return levels if algo.risk_param else [0.0]


def exact_policy_values(env, algo_name, levels) -> tuple[list[str], np.ndarray]:
    """Exact objective of each named fixed policy at every level -> (names, [L, P]), vmapped over levels."""
    algo = get_algorithm(algo_name)
    atoms = exact_policy_atoms(env)
    with jax.enable_x64(True):
        grid = jnp.asarray(np.asarray(_levels(algo, levels), np.float64))
        values = [
            jax.vmap(lambda lv: algo.make_objective(lv).value(jnp.asarray(r), jnp.asarray(w)))(grid)
            for r, w in atoms.values()
        ]
    return list(atoms), np.asarray(values).T


def fixed_policy_values(env, algo_name, levels, *, n_episodes=20_000, seed=0, gamma=None):
    """Monte Carlo objective of every member of the env's fixed-policy family at every level -> [L, P]."""
    env = envs.as_env(env)
    algo = get_algorithm(algo_name)
    fam = family(env)
    gamma = env.gamma if gamma is None else gamma
    key = jax.random.PRNGKey(seed)
    levels = jnp.asarray(_levels(algo, levels), jnp.float32)

    def values_of(p):
        r, w = episodes_sample(env, rollout_episodes(env, fam.actor(p), key, n_episodes), gamma)
        return jax.vmap(lambda lv: algo.make_objective(lv).value(r, w))(levels)

    per_policy = jax.lax.map(values_of, jnp.asarray(fam.grid, jnp.float32))  # [P, L]
    return np.asarray(per_policy).T


def optimum(env, algo_name, levels, *, n_episodes=20_000, seed=0):
    """Per level: the best fixed policy's parameter and value (and the exact optimum where there is one);
    `env` is an env, or a name built with its defaults."""
    env = envs.as_env(env)
    algo = get_algorithm(algo_name)
    out_levels = levels if algo.risk_param else [None]
    head = {"env": env.name, "algo": algo_name, "risk_param": algo.risk_param}
    if env.tabular_model() is not None:
        names, values = exact_policy_values(env, algo_name, levels)
        rows = [
            {
                "level": level,
                "policy": names[int(np.argmax(values[i]))],
                "value": float(values[i].max()),
                "values": dict(zip(names, values[i].tolist())),
            }
            for i, level in enumerate(out_levels)
        ]
        return {**head, "param": "policy", "grid": names, "values": values.tolist(), "optimum": rows, "exact": True}
    fam = family(env)
    values = fixed_policy_values(env, algo_name, levels, n_episodes=n_episodes, seed=seed)
    rows = []
    for i, level in enumerate(out_levels):
        best = int(np.argmax(values[i]))
        row = {"level": level, fam.param_name: float(fam.grid[best]), "value": float(values[i, best])}
        if env.has_closed_form:
            row.update(closed_form_optimum(env, algo.make_objective(0.0 if level is None else level)))
        rows.append(row)
    return {**head, "param": fam.param_name, "grid": fam.grid.tolist(), "values": values.tolist(), "optimum": rows}


def closed_form_optimum(env, objective, resolution: int = 100_001) -> dict:
    """The exact optimum over the family's range, from the env's closed-form objective."""
    fam = family(env)
    grid = np.linspace(float(fam.grid.min()), float(fam.grid.max()), resolution)
    values = env.closed_form(grid, objective)
    best = int(np.argmax(values))
    return {"exact_action": float(grid[best]), "exact_value": float(values[best])}


def exact_optimum(env, algo_name: str, level) -> dict:
    """{exact_action, exact_value}: the closed-form optimum of an algorithm's objective at one level."""
    objective = get_algorithm(algo_name).make_objective(0.0 if level is None else level)
    return closed_form_optimum(envs.as_env(env), objective)


def family_measures(env, alphas, *, n_episodes=20_000, seed=0, gamma=None) -> dict:
    """J, RMAD, volatility and RCVaR on `alphas` of every fixed policy of `env` (or a name)
    (the frontier the trained policies are drawn against)."""
    env = envs.as_env(env)
    if env.tabular_model() is not None:
        ms = {k: exact_measures(r, w, alphas=alphas) for k, (r, w) in exact_policy_atoms(env).items()}
        return {
            "param": "policy",
            "grid": list(ms),
            "J": [v["J"] for v in ms.values()],
            "rmad": [v["rmad"] for v in ms.values()],
            "volatility": [v["volatility"] for v in ms.values()],
            "alphas": [float(a) for a in alphas],
            "exact": True,
            "rcvar": [[v["rcvar"][f"{a:g}"] for v in ms.values()] for a in alphas],
        }
    fam = family(env)
    gamma = env.gamma if gamma is None else gamma
    key = jax.random.PRNGKey(seed)
    alphas = jnp.asarray(alphas, jnp.float32)

    def measures_of(p):
        r, w = episodes_sample(env, rollout_episodes(env, fam.actor(p), key, n_episodes), gamma)
        rcvar = jax.vmap(lambda a: m.rcvar(r, w, a))(alphas)
        return m.expected_reward(r, w), m.rmad(r, w), m.volatility(r, w), rcvar

    J, rmad, vol, rcvar = jax.lax.map(measures_of, jnp.asarray(fam.grid, jnp.float32))
    return {
        "param": fam.param_name,
        "grid": fam.grid.tolist(),
        "J": np.asarray(J).tolist(),
        "rmad": np.asarray(rmad).tolist(),
        "volatility": np.asarray(vol).tolist(),
        "alphas": np.asarray(alphas).tolist(),
        "rcvar": np.asarray(rcvar).T.tolist(),
    }


EXACT_FAMILY_ALPHAS = tuple(np.linspace(0.02, 1.0, 50).tolist())  # RCVaR of the exact family, for the criteria


def exact_family(env, alphas=EXACT_FAMILY_ALPHAS, points: int = 401) -> dict:
    """The family's exact J, RMAD, volatility (and RCVaR on `alphas`) on a fine grid, from the closed form."""
    fam = family(env)
    grid = np.linspace(float(fam.grid.min()), float(fam.grid.max()), points)
    measures = {k: np.asarray(v).tolist() for k, v in env.closed_form_measures(grid).items()}
    rcvar = [np.asarray(env.closed_form(grid, o.RCVaR(alpha=float(a)))).tolist() for a in alphas]  # type: ignore[call-arg]
    return {"param": fam.param_name, "grid": grid.tolist(), **measures, "alphas": list(alphas), "rcvar": rcvar}


def curve_levels(risk_param: str | None, levels) -> np.ndarray:
    """The risk levels an optimal-action curve is drawn at: alpha on (0, 1]; lam and beta fine up to
    2 and coarser up to the largest of `levels`; `levels` themselves among them."""
    if risk_param == "alpha":
        return np.linspace(0.01, 1.0, 100)
    top = max(levels)
    return np.union1d(np.union1d(np.linspace(0.0, min(top, 2.0), 81), np.linspace(0.0, top, 41)), levels)


def exact_curves(env, algorithms: dict[str, list]) -> dict:
    """What the figures draw from the closed form, computed once: the family (`exact_family`) and,
    per objective of `algorithms` (name -> risk levels), its exact optimal action at `curve_levels`.

    Returns:
      {"family": ..., "optimal_action": {objective name: {"levels": [...], "action": [...]}}}.
    """
    by_objective: dict[str, tuple] = {}  # objective -> (an algorithm of it, the levels of all of them)
    for name, levels in algorithms.items():
        spec = get_algorithm(name)
        if spec.risk_param and levels:
            first, before = by_objective.get(spec.objective_name, (spec, []))
            by_objective[spec.objective_name] = (first, [*before, *levels])
    curves: dict[str, dict] = {}
    for objective_name, (spec, levels) in by_objective.items():
        grid = curve_levels(spec.risk_param, levels)
        with quiet_coherence():  # lam > 1/2 is the point of some of these levels
            actions = [
                closed_form_optimum(env, spec.make_objective(float(lv)), resolution=20_001)["exact_action"]
                for lv in grid
            ]
        curves[objective_name] = {"levels": grid.tolist(), "action": actions}
    return {"family": exact_family(env), "optimal_action": curves}
