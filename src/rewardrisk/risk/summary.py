"""Every measure of docs/math.md §2 on one batch of episodes, as a plain dict.

Used by `rewardrisk measure` and by anyone with reward data in hand:

    >>> from rewardrisk.risk.summary import measure_episodes
    >>> out = measure_episodes([[1.0, 0.0], [0.5, 0.5]], gamma=0.9, alphas=[0.5])
    >>> round(out["expected_reward"], 4)  # (1 + 0.9*0 + 0.5 + 0.9*0.5) / 3.8
    0.5132
    >>> round(out["rcvar"]["0.5"], 4)  # rho = 0.5, minus 2 * (0.9/3.8) * 0.5
    0.2632

Keys are the function names of `rewardrisk.risk.measures`; alpha-dependent entries
are dicts keyed by alpha as written by `format_alpha`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.errors import (
    RewardRiskError,
    check_alpha,
    check_finite,
    check_gamma,
    check_lam,
    check_nonnegative,
    check_positive,
)
from rewardrisk.risk import measures as m
from rewardrisk.risk.occupancy import discount_sum, episode_sample

DEFAULT_ALPHAS = (0.05, 0.1, 0.25, 0.5, 1.0)

# the public measures of `measures`, in its order: of a weighted sample (each has a raw sum form), of returns
REWARD_MEASURES = tuple(name for name in m.__all__ if hasattr(getattr(m, name), "raw"))
RETURN_MEASURES = tuple(name for name in m.__all__ if name.startswith("return_"))
PER_ALPHA = ("rvar", "rcvar", "return_var", "return_cvar")
# the order of `measure_episodes`' entries: these, then PER_ALPHA's
SCALAR_MEASURES = tuple(m for m in REWARD_MEASURES + RETURN_MEASURES if m not in PER_ALPHA)


def format_alpha(alpha: float) -> str:
    return f"{float(alpha):g}"


def episode_returns(rewards, gamma, lengths=None, horizon=None, absorbing_reward=None):
    """G_n = sum_k gamma^k r_{n,k}, with the absorbing tail paid until the horizon."""
    rewards = jnp.asarray(rewards)
    t_max = rewards.shape[-1]
    lengths = jnp.full(rewards.shape[:-1], t_max) if lengths is None else jnp.asarray(lengths)
    masked = jnp.where(jnp.arange(t_max) < lengths[..., None], rewards, 0.0)
    g = m.discounted_returns(masked, gamma)
    if absorbing_reward is not None:
        horizon = t_max if horizon is None else horizon
        g = g + absorbing_reward * discount_sum(jnp.asarray(gamma, g.dtype), lengths, horizon)
    return g


def measure_episodes(
    rewards,
    gamma: float,
    *,
    lengths=None,
    horizon: int | None = None,
    absorbing_reward: float | None = None,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    lam: float = 0.5,
    beta: float = 1.0,
    theta: float = 1.0,
) -> dict:
    """All reward- and return-based measures of an episode batch [N, T_max]."""
    rewards = checked_episodes(
        rewards,
        gamma,
        horizon=horizon,
        absorbing_reward=absorbing_reward,
        alphas=alphas,
        lam=lam,
        beta=beta,
        theta=theta,
    )
    values = _measures_program(
        jnp.asarray(rewards, jnp.result_type(float)),
        gamma,
        None if lengths is None else jnp.asarray(lengths),
        horizon,
        None if absorbing_reward is None else jnp.asarray(absorbing_reward, jnp.result_type(float)),
        jnp.asarray(alphas, jnp.result_type(float)),
        lam,
        beta,
        theta,
    )
    return measures_dict(jax.device_get(values), alphas)


def checked_episodes(
    rewards, gamma, *, horizon=None, absorbing_reward=None, alphas=(), lam=0.5, beta=1.0, theta=1.0
) -> np.ndarray:
    """`rewards` as a float array [N, T_max], once it and every parameter is known valid (else one
    `RewardRiskError` naming it)."""
    try:
        rewards = np.asarray(rewards, dtype=float)
    except (ValueError, TypeError):
        raise RewardRiskError(
            "rewards must be a rectangular [episodes, steps] array of numbers; pad ragged episodes "
            "(any value past an episode's end) and give their lengths="
        ) from None
    if rewards.ndim != 2 or rewards.size == 0:
        raise RewardRiskError(f"rewards must be a non-empty [episodes, steps] matrix, got shape {rewards.shape}")
    check_finite(rewards, "rewards")
    check_gamma(gamma)
    for a in alphas:
        check_alpha(a)
    check_lam(lam)
    check_nonnegative(beta, "beta")
    check_positive(theta, "theta")
    if absorbing_reward is not None:
        check_finite(absorbing_reward, "absorbing_reward")
    if horizon is not None and horizon < rewards.shape[1]:
        raise RewardRiskError(f"horizon must be >= the longest episode ({rewards.shape[1]} steps), got {horizon}")
    return rewards


def episode_measures(rewards, gamma, lengths, horizon, absorbing_reward, alphas, lam=0.5, beta=1.0, theta=1.0):
    """Every measure of `measure_episodes` as arrays, traceable (gamma, alphas [A] and the
    parameters may be traced; `horizon` is a shape): the per-alpha entries are [A]."""
    r, w = episode_sample(rewards, gamma, lengths=lengths, horizon=horizon, absorbing_reward=absorbing_reward)
    g = episode_returns(rewards, gamma, lengths, horizon, absorbing_reward)
    values = {
        "expected_reward": m.expected_reward(r, w),
        "rmad": m.rmad(r, w),
        "mean_rmad": m.mean_rmad(r, w, lam),
        "mean_sign_deviation": m.mean_sign_deviation(r, w),
        "volatility": m.volatility(r, w),
        "mean_volatility": m.mean_volatility(r, w, beta),
        "semi_rmad": m.semi_rmad(r, w),
        "semi_volatility": m.semi_volatility(r, w),
        "mean_sqrt_volatility": m.mean_sqrt_volatility(r, w, beta),
        "mean_sqrt_semi_volatility": m.mean_sqrt_semi_volatility(r, w, beta),
        "entropic": m.entropic(r, w, theta),
        "return_mean": m.return_mean(g),
        "return_mad": m.return_mad(g),
        "return_mean_mad": m.return_mean_mad(g, lam),
        "return_variance": m.return_variance(g),
        "return_mean_variance": m.return_mean_variance(g, beta),
        "return_semi_variance": m.return_semi_variance(g),
        "return_std": m.return_std(g),
    }
    n_alphas = alphas.shape[0]
    returns = jnp.broadcast_to(g, (n_alphas, *g.shape))
    values["rvar"] = m.rvar(r[None], w[None], alphas)
    values["rcvar"] = m.rcvar(r[None], w[None], alphas)
    values["return_var"] = m.return_var(returns, alphas)
    values["return_cvar"] = m.return_cvar(returns, alphas)
    return values


# One compiled program (op by op, each call lowered ~300 small programs: most of a short command)
_measures_program = jax.jit(episode_measures, static_argnames=("horizon",))


def measures_dict(values, alphas: Sequence[float]) -> dict:
    """`episode_measures`' arrays as `measure_episodes` returns them: floats, and a dict keyed by
    alpha for each per-alpha measure."""
    out: dict[str, Any] = {key: float(values[key]) for key in SCALAR_MEASURES}
    for key in PER_ALPHA:
        out[key] = {format_alpha(a): float(v) for a, v in zip(alphas, np.asarray(values[key]))}
    return out
