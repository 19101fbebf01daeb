"""Exact evaluation of fixed policies in finite MDPs with a known model.

For transition P[s, a, s'], reward R[s, a, s'], an initial distribution and a
policy pi[s, a] (or pi[t, s, a]), dynamic programming over (state, time) gives
the probability of every (t, s, a, s') in the first T steps. The occupancy
distribution of the reward (docs/math.md §1) puts weight gamma^t * Pr(t, s, a, s') on
R[s, a, s'] (normalised), so every reward-based measure of docs/math.md §2 is exact:
`occupancy_distribution` returns its atoms as a weighted sample (r, w) that
`rewardrisk.risk.measures` takes as it is. Any tabular env with such tables works
(the grid-worlds expose `P`, `R`, `start`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs import TabularModel
from rewardrisk.errors import RewardRiskError
from rewardrisk.risk import measures as m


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
    with jax.enable_x64(True):
        r_, w_ = np.asarray(r, np.float64), np.asarray(w, np.float64)
        out = {
            "J": float(m.expected_reward(r_, w_)),
            "rmad": float(m.rmad(r_, w_)),
            "volatility": float(m.volatility(r_, w_)),
            "mean_rmad": float(m.mean_rmad(r_, w_, lam)),
            "mean_volatility": float(m.mean_volatility(r_, w_, beta)),
            "rcvar": {f"{a:g}": float(m.rcvar(r_, w_, a)) for a in alphas},
        }
    return out


def model_distribution(model: TabularModel, policy_tab):
    """`occupancy_distribution` of a policy table in a tabular model."""
    return occupancy_distribution(model.P, model.R, model.start, policy_tab, model.gamma, model.horizon)


def policy_table(model: TabularModel, policy, params, deterministic: bool = True) -> np.ndarray:
    """A trained policy as a table pi[t, s, a], from the model's observation of each (t, s)."""
    T, S, _ = model.observations.shape
    logits = policy.distribution(params, jnp.asarray(model.observations.reshape(T * S, -1)))
    probs = np.asarray(jax.nn.softmax(logits, axis=-1), float).reshape(T, S, -1)
    if deterministic:
        probs = np.eye(probs.shape[-1])[probs.argmax(-1)]
    return probs


def outcome(model: TabularModel, policy_tab) -> dict:
    """Where a policy ends: probabilities of the goal and of a bad cell (grass/ravine) at the horizon."""
    d = state_distributions(model.P, model.start, policy_tab, model.horizon)
    last = np.einsum("s,sa,sax->x", d[-1], policy_tab[-1] if np.ndim(policy_tab) == 3 else policy_tab, model.P)
    return {"goal_rate": float(last[model.goal].sum()), "bad_rate": float(last[model.bad].sum())}


def signature(model: TabularModel, policy_tab) -> dict:
    """What a policy's behaviour looks like from outside: J, RMAD (exact), goal and bad-end rates."""
    r, w = model_distribution(model, policy_tab)
    ends = outcome(model, policy_tab)
    return {
        "J": float(m.expected_reward(r, w)),
        "rmad": float(m.rmad(r, w)),
        "goal_rate": ends["goal_rate"],
        "bad_rate": ends["bad_rate"],
    }


_SIGNATURES: dict[int, tuple[object, dict]] = {}


def _fixed_signatures(env) -> dict:
    """The fixed policies' signatures, once per env object (classify compares every trained policy
    to them); of the env as built, its keyword arguments included."""
    cached = _SIGNATURES.get(id(env))
    if cached is None or cached[0] is not env:
        model = env.tabular_model()
        cached = _SIGNATURES[id(env)] = (env, {name: signature(model, pi) for name, pi in model.policies.items()})
    return cached[1]


def classify(env, policy_tab, max_distance: float = 0.25) -> dict:
    """Which fixed policy a policy of the tabular `env` behaves like.

    "stall" when it rarely reaches the goal (< 5 %) and rarely ends in a bad cell (< 50 %);
    otherwise the fixed policy nearest in (J, RMAD, fall/quit rate), or "other" when none is
    within `max_distance`. `bad_rate`: the probability of being in a bad cell at the horizon.
    """
    mine = signature(env.tabular_model(), policy_tab)
    keys = ("J", "rmad", "bad_rate")
    distances = {
        name: float(np.sqrt(sum((mine[k] - ref[k]) ** 2 for k in keys))) for name, ref in _fixed_signatures(env).items()
    }
    nearest = min(distances, key=lambda name: distances[name])
    if mine["goal_rate"] < 0.05 and mine["bad_rate"] < 0.5:
        behaviour = "stall"
    else:
        behaviour = nearest if distances[nearest] <= max_distance else "other"
    return {
        "behaviour": behaviour,
        "nearest": nearest,
        "distance": distances[nearest],
        "distances": distances,
        "goal_rate": mine["goal_rate"],
        "bad_rate": mine["bad_rate"],
    }
