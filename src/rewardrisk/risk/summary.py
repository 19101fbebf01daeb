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

REWARD_MEASURES = (
    "expected_reward",
    "rmad",
    "mean_rmad",
    "mean_sign_deviation",
    "volatility",
    "mean_volatility",
    "rvar",
    "rcvar",
    "semi_rmad",
    "semi_volatility",
    "mean_sqrt_volatility",
    "mean_sqrt_semi_volatility",
    "entropic",
)
RETURN_MEASURES = (
    "return_mean",
    "return_mad",
    "return_mean_mad",
    "return_variance",
    "return_mean_variance",
    "return_var",
    "return_cvar",
    "return_semi_variance",
    "return_std",
)
PER_ALPHA = ("rvar", "rcvar", "return_var", "return_cvar")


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

    r, w = episode_sample(rewards, gamma, lengths=lengths, horizon=horizon, absorbing_reward=absorbing_reward)
    g = episode_returns(rewards, gamma, lengths, horizon, absorbing_reward)
    scalar = {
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
    out: dict[str, Any] = {k: float(v) for k, v in scalar.items()}
    alpha_grid = jnp.asarray(alphas, r.dtype)
    per_alpha = {
        "rvar": m.rvar(r[None], w[None], alpha_grid),
        "rcvar": m.rcvar(r[None], w[None], alpha_grid),
        "return_var": m.return_var(jnp.broadcast_to(g, (len(alphas), *g.shape)), alpha_grid),
        "return_cvar": m.return_cvar(jnp.broadcast_to(g, (len(alphas), *g.shape)), alpha_grid),
    }
    for key, values in per_alpha.items():  # one entry per alpha
        out[key] = {format_alpha(al): float(v) for al, v in zip(alphas, np.asarray(values))}
    return out
