"""The exact optimum over fixed-policy families (SPEC 6), by brute force.

- bandit: the fixed action a in [0, 1], step 0.01 (and exactly, in closed form);
- Point Reacher (both): move towards 0 at fixed speed v in [0, 2], step 0.01, or
  by the remaining distance if it is smaller.
Each fixed policy is evaluated by Monte Carlo on `n_episodes` episodes, with
the same random numbers for every member of the family (common random
numbers), under the algorithm's objective at every risk level.
- Garden, Bridge: their three named fixed policies (issue 6), evaluated
  exactly by dynamic programming (`rewardrisk.tabular`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk import envs
from rewardrisk.algos import get_algorithm
from rewardrisk.envs.bandit import closed_form_objective
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluate import episodes_sample, rollout_episodes


@dataclasses.dataclass(frozen=True)
class Family:
    param_name: str
    grid: np.ndarray

    def actor(self, p):
        raise NotImplementedError


class FixedAction(Family):
    def actor(self, p):
        return lambda key, obs: jnp.full((1,), p)


class TowardsZero(Family):
    def actor(self, v):
        return lambda key, obs: jnp.atleast_1d(-jnp.sign(obs[0]) * jnp.minimum(v, jnp.abs(obs[0])))


FAMILIES = {
    "bandit": FixedAction("action", np.round(np.arange(0, 101) * 0.01, 2)),
    "point-reacher": TowardsZero("speed", np.round(np.arange(0, 201) * 0.01, 2)),
    "noisy-point-reacher": TowardsZero("speed", np.round(np.arange(0, 201) * 0.01, 2)),
}


EXACT = ("garden", "bridge")  # tabular envs: fixed policies evaluated exactly


def has_optimum(env_name: str) -> bool:
    return envs.ALIASES.get(env_name, env_name) in (*FAMILIES, *EXACT)


def family(env_name: str) -> Family:
    name = envs.ALIASES.get(env_name, env_name)
    if name not in FAMILIES:
        raise RewardRiskError(f"no fixed-policy family for {env_name!r}; valid: {', '.join((*FAMILIES, *EXACT))}")
    return FAMILIES[name]


def exact_policy_atoms(env_name: str) -> dict:
    """name -> exact occupancy reward distribution (r, w) of each named fixed policy."""
    from rewardrisk.tabular import occupancy_distribution

    env = envs.make(env_name)
    return {name: occupancy_distribution(env.P, env.R, env.start, pi, env.gamma, env.horizon)
            for name, pi in env.fixed_policies().items()}  # fmt: skip


def exact_policy_values(env_name, algo_name, levels) -> tuple[list[str], np.ndarray]:
    """Exact objective of each named fixed policy at every level -> (names, [L, P]), vmapped over levels."""
    algo = get_algorithm(algo_name)
    atoms = exact_policy_atoms(env_name)
    with jax.enable_x64(True):
        grid = jnp.asarray(np.asarray(levels if algo.risk_param else [0.0], np.float64))
        values = [jax.vmap(lambda lv: algo.make_objective(lv).value(jnp.asarray(r), jnp.asarray(w)))(grid)
                  for r, w in atoms.values()]  # fmt: skip
    return list(atoms), np.asarray(values).T


def fixed_policy_values(env_name, algo_name, levels, *, n_episodes=20_000, seed=0, gamma=None):
    """Monte Carlo objective of every fixed policy at every level -> [L, P]."""
    env = envs.make(env_name)
    algo = get_algorithm(algo_name)
    fam = family(env_name)
    gamma = env.gamma if gamma is None else gamma
    key = jax.random.PRNGKey(seed)
    levels = jnp.asarray(levels if algo.risk_param else [0.0], jnp.float32)

    def values_of(p):
        r, w = episodes_sample(env, rollout_episodes(env, fam.actor(p), key, n_episodes), gamma)
        return jax.vmap(lambda lv: algo.make_objective(lv).value(r, w))(levels)

    per_policy = jax.lax.map(values_of, jnp.asarray(fam.grid, jnp.float32))  # [P, L]
    return np.asarray(per_policy).T


def optimum(env_name, algo_name, levels, *, n_episodes=20_000, seed=0):
    """Per level: the best fixed policy's parameter and value (and the bandit's exact optimum)."""
    algo = get_algorithm(algo_name)
    if envs.ALIASES.get(env_name, env_name) in EXACT:
        names, values = exact_policy_values(env_name, algo_name, levels)
        rows = [{"level": level, "policy": names[int(np.argmax(values[i]))], "value": float(values[i].max()),
                 "values": dict(zip(names, values[i].tolist()))}
                for i, level in enumerate(levels if algo.risk_param else [None])]  # fmt: skip
        return {"env": env_name, "algo": algo_name, "risk_param": algo.risk_param, "param": "policy", "grid": names,
                "values": values.tolist(), "optimum": rows, "exact": True}  # fmt: skip
    fam = family(env_name)
    values = fixed_policy_values(env_name, algo_name, levels, n_episodes=n_episodes, seed=seed)
    rows = []
    for i, level in enumerate(levels if algo.risk_param else [None]):
        best = int(np.argmax(values[i]))
        row = {"level": level, fam.param_name: float(fam.grid[best]), "value": float(values[i, best])}
        if envs.ALIASES.get(env_name, env_name) == "bandit":
            row.update(bandit_exact(algo.objective, 0.0 if level is None else level))
        rows.append(row)
    return {"env": env_name, "algo": algo_name, "risk_param": algo.risk_param, "param": fam.param_name,
            "grid": fam.grid.tolist(), "values": values.tolist(), "optimum": rows}  # fmt: skip


def bandit_exact(objective: str, level: float, resolution: int = 100_001) -> dict:
    """The bandit's exact optimum over a in [0, 1] from the closed-form objective."""
    grid = np.linspace(0.0, 1.0, resolution)
    values = closed_form_objective(grid, objective, level)
    best = int(np.argmax(values))
    return {"exact_action": float(grid[best]), "exact_value": float(values[best])}


def family_measures(env_name, alphas, *, n_episodes=20_000, seed=0, gamma=None) -> dict:
    """J, RMAD, volatility and RCVaR on `alphas` of every fixed policy of the family
    (the frontier the trained policies are drawn against)."""
    from rewardrisk import measures as m

    if envs.ALIASES.get(env_name, env_name) in EXACT:
        from rewardrisk.tabular import exact_measures

        atoms = exact_policy_atoms(env_name)
        ms = {k: exact_measures(r, w, alphas=alphas) for k, (r, w) in atoms.items()}
        return {"param": "policy", "grid": list(ms), "J": [v["J"] for v in ms.values()],
                "rmad": [v["rmad"] for v in ms.values()], "volatility": [v["volatility"] for v in ms.values()],
                "alphas": [float(a) for a in alphas], "exact": True,
                "rcvar": [[v["rcvar"][f"{a:g}"] for v in ms.values()] for a in alphas]}  # fmt: skip
    env = envs.make(env_name)
    fam = family(env_name)
    gamma = env.gamma if gamma is None else gamma
    key = jax.random.PRNGKey(seed)
    alphas = jnp.asarray(alphas, jnp.float32)

    def measures_of(p):
        r, w = episodes_sample(env, rollout_episodes(env, fam.actor(p), key, n_episodes), gamma)
        rcvar = jax.vmap(lambda a: m.rcvar(r, w, a))(alphas)
        return m.expected_reward(r, w), m.rmad(r, w), m.volatility(r, w), rcvar

    J, rmad, vol, rcvar = jax.lax.map(measures_of, jnp.asarray(fam.grid, jnp.float32))
    return {"param": fam.param_name, "grid": fam.grid.tolist(), "J": np.asarray(J).tolist(),
            "rmad": np.asarray(rmad).tolist(), "volatility": np.asarray(vol).tolist(),
            "alphas": np.asarray(alphas).tolist(), "rcvar": np.asarray(rcvar).T.tolist()}  # fmt: skip
