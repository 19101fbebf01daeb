"""Where a trained trading policy holds positions (docs/math.md §5.2): its deterministic
policy played on every validation day, the share of flat, long and short decisions, the
trades a day, and the day x time-of-day table of positions the action map draws."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs.trading import TradingEnv
from rewardrisk.rl.trained import actor

PAST_END = -2  # marks decisions after a day's last one


def day_positions(env: TradingEnv, act, key) -> jax.Array:
    """[validation days, T] the position (-1, 0, 1) of each decision, PAST_END after a day ends."""
    params = env.evaluation_params
    n = env.evaluation_episode_count(0)
    obs, state = env.evaluation_starts(key, n, params)

    def one_step(carry, key):
        obs, state, alive = carry
        k_act, k_env = jax.random.split(key)
        action = jax.vmap(act)(jax.random.split(k_act, n), obs)
        obs, state, _, terminated, truncated, _ = jax.vmap(lambda k, s, a: env.step(k, s, a, params))(
            jax.random.split(k_env, n), state, action
        )
        return (obs, state, alive & ~(terminated | truncated)), jnp.where(alive, action - 1, PAST_END)

    _, positions = jax.lax.scan(one_step, (obs, state, jnp.ones(n, bool)), jax.random.split(key, env.horizon))
    return positions.T


def position_summary(positions: np.ndarray) -> dict:
    """Shares of flat / long / short decisions and trades (position changes, the first from flat) a day."""
    positions = np.asarray(positions)
    valid = positions != PAST_END
    previous = np.concatenate([np.zeros((positions.shape[0], 1), positions.dtype), positions[:, :-1]], axis=1)
    trades = ((positions != previous) & valid).sum(1)
    n = valid.sum()
    return {
        "flat_share": float(((positions == 0) & valid).sum() / n),
        "long_share": float(((positions == 1) & valid).sum() / n),
        "short_share": float(((positions == -1) & valid).sum() / n),
        "trades_per_day": float(trades.mean()),
    }


def position_evaluations(env, policy, policy_params, seed: int = 0) -> list[dict]:
    """One dict per run (leaves of `policy_params` stacked [n_runs, ...]): the shares and trades of
    `position_summary` and the action map's table; empty dicts for envs other than the trading task."""
    n_runs = jax.tree.leaves(policy_params)[0].shape[0]
    if not isinstance(env, TradingEnv):
        return [{} for _ in range(n_runs)]
    key = jax.random.PRNGKey(seed)
    table = jax.jit(jax.vmap(lambda p: day_positions(env, actor(policy, p, True), key)))(policy_params)
    table = np.asarray(table)
    days = env.day_table()
    rows = []
    for positions in table:
        row = position_summary(positions)
        row["action_map"] = {
            "dates": days["dates"],
            "times": days["times"],
            "positions": [p[:n].tolist() for p, n in zip(positions, days["steps"])],
        }
        rows.append(row)
    return rows
