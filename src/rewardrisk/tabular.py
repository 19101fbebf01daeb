"""Exact evaluation of fixed policies in finite MDPs with a known model.

For transition P[s, a, s'], reward R[s, a, s'], an initial distribution and a
policy pi[s, a] (or pi[t, s, a]), dynamic programming over (state, time) gives
the probability of every (t, s, a, s') in the first T steps. The occupancy
distribution of the reward (SPEC 1) puts weight gamma^t * Pr(t, s, a, s') on
R[s, a, s'] (normalised), so every reward-based measure of SPEC 2 is exact:
`occupancy_distribution` returns its atoms as a weighted sample (r, w) that
`rewardrisk.measures` takes as it is. Any tabular env with such tables works
(the grid-worlds expose `P`, `R`, `start`).
"""

from __future__ import annotations

import functools

import numpy as np

from rewardrisk.errors import RewardRiskError


def state_distributions(P, start, policy, horizon: int) -> np.ndarray:
    """Pr(s_t = s) for t < horizon -> [T, S]."""
    P, policy = np.asarray(P, float), np.asarray(policy, float)
    d = np.zeros((horizon, P.shape[0]))
    d[0] = start
    for t in range(horizon - 1):
        pi = policy[t] if policy.ndim == 3 else policy
        d[t + 1] = np.einsum("s,sa,sax->x", d[t], pi, P)
    return d


def occupancy_distribution(P, R, start, policy, gamma: float, horizon: int, decimals: int = 12):
    """The exact occupancy distribution of the reward: atoms (r, w), w summing to 1.

    Equal rewards (to `decimals` places) are merged into one atom.
    """
    P, R, policy = np.asarray(P, float), np.asarray(R, float), np.asarray(policy, float)
    if not np.allclose(P.sum(-1), 1.0):
        raise RewardRiskError("transition probabilities must sum to 1 over next states")
    if not np.allclose(policy.sum(-1), 1.0):
        raise RewardRiskError("policy probabilities must sum to 1 over actions")
    d = state_distributions(P, start, policy, horizon)
    rewards, weights = [], []
    for t in range(horizon):
        pi = policy[t] if policy.ndim == 3 else policy
        flow = d[t][:, None, None] * pi[:, :, None] * P  # Pr(s, a, s') at step t
        mask = flow > 0
        rewards.append(R[mask])
        weights.append(gamma**t * flow[mask])
    r, w = np.concatenate(rewards), np.concatenate(weights)
    keys, inverse = np.unique(np.round(r, decimals), return_inverse=True)
    merged = np.bincount(inverse, weights=w)
    return keys, merged / merged.sum()


def exact_measures(r, w, *, lam=0.5, alphas=(0.1, 0.5, 1.0), beta=1.0) -> dict:
    """J, RMAD, volatility, Mean-RMAD(lam), Mean-Volatility(beta), RCVaR(alpha) of atoms (r, w)."""
    import jax

    from rewardrisk import measures as m

    with jax.enable_x64(True):
        r_, w_ = np.asarray(r, np.float64), np.asarray(w, np.float64)
        out = {"J": float(m.expected_reward(r_, w_)), "rmad": float(m.rmad(r_, w_)),
               "volatility": float(m.volatility(r_, w_)), "mean_rmad": float(m.mean_rmad(r_, w_, lam)),
               "mean_volatility": float(m.mean_volatility(r_, w_, beta)),
               "rcvar": {f"{a:g}": float(m.rcvar(r_, w_, a)) for a in alphas}}  # fmt: skip
    return out


def policy_table(env, policy, params, deterministic: bool = True) -> np.ndarray:
    """A trained policy of a grid-world as a table pi[t, s, a] (observations: one-hot cell + time left)."""
    import jax
    import jax.numpy as jnp

    S, T = env.n_states, env.horizon
    cells = jnp.eye(S, dtype=jnp.float32)
    obs = jnp.concatenate([jnp.repeat(cells[None], T, 0),
                           jnp.broadcast_to(((T - jnp.arange(T)) / T)[:, None, None], (T, S, 1))], -1)  # fmt: skip
    probs = np.asarray(jax.nn.softmax(policy.distribution(params, obs.reshape(T * S, -1)), axis=-1), float)
    probs = probs.reshape(T, S, -1)
    if deterministic:
        probs = np.eye(probs.shape[-1])[probs.argmax(-1)]
    return probs


def outcome(env, policy_tab) -> dict:
    """Where a policy ends: probabilities of the goal and of a -1 cell (grass/ravine) at the horizon."""
    d = state_distributions(env.P, env.start, policy_tab, env.horizon)
    last = np.einsum("s,sa,sax->x", d[-1], policy_tab[-1] if np.ndim(policy_tab) == 3 else policy_tab, env.P)
    cells = [env.cell(s) for s in range(env.n_states)]
    bad = np.array([env.absorbing(c) and env.char(c) != "G" for c in cells])
    goal = np.array([env.char(c) == "G" for c in cells])
    return {"goal_rate": float(last[goal].sum()), "bad_rate": float(last[bad].sum())}


def signature(env, policy_tab) -> dict:
    """What a policy's behaviour looks like from outside: J, RMAD (exact), goal and -1 rates."""
    from rewardrisk import measures as m

    r, w = occupancy_distribution(env.P, env.R, env.start, policy_tab, env.gamma, env.horizon)
    ends = outcome(env, policy_tab)
    return {"J": float(m.expected_reward(r, w)), "rmad": float(m.rmad(r, w)), "goal_rate": ends["goal_rate"],
            "bad_rate": ends["bad_rate"]}  # fmt: skip


@functools.lru_cache(maxsize=None)
def _fixed_signatures(env_name: str) -> dict:
    """The fixed policies' signatures, once per env (classify compares every trained policy to them)."""
    from rewardrisk import envs

    env = envs.make(env_name)
    return {name: signature(env, pi) for name, pi in env.fixed_policies().items()}


def classify(env, policy_tab, max_distance: float = 0.25) -> dict:
    """Which fixed policy a policy behaves like.

    "stall" when it rarely reaches the goal (< 5 %) and rarely ends in a -1 cell (< 50 %);
    otherwise the fixed policy nearest in (J, RMAD, fall/quit rate), or "other" when none is
    within `max_distance`. `bad_rate`: the probability of being in a -1 cell at the horizon.
    """
    mine = signature(env, policy_tab)
    keys = ("J", "rmad", "bad_rate")
    distances = {name: float(np.sqrt(sum((mine[k] - ref[k]) ** 2 for k in keys)))
                 for name, ref in _fixed_signatures(env.name).items()}  # fmt: skip
    nearest = min(distances, key=distances.get)
    if mine["goal_rate"] < 0.05 and mine["bad_rate"] < 0.5:
        behaviour = "stall"
    else:
        behaviour = nearest if distances[nearest] <= max_distance else "other"
    return {"behaviour": behaviour, "nearest": nearest, "distance": distances[nearest], "distances": distances,
            "goal_rate": mine["goal_rate"], "bad_rate": mine["bad_rate"]}  # fmt: skip
