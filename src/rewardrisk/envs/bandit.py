"""Continuous bandit ("mab"), SPEC 5: higher mean means higher risk.

Action a in [-1, 1]; reward ~ Normal(1 - |a|, variance 2 ((1 - |a|)^2 + 1e-5)^2);
one-step episodes with a constant observation.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from rewardrisk.envs.base import Box, FunctionalEnv


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BanditParams:
    noise_floor: float = 1e-5


def reward_moments(action, noise_floor=1e-5):
    """Mean and standard deviation of the reward of action a."""
    x = 1.0 - jnp.abs(jnp.clip(action, -1.0, 1.0))
    return x, jnp.sqrt(2.0) * (x**2 + noise_floor)


class Bandit(FunctionalEnv):
    name = "bandit"
    action_space = Box(-1.0, 1.0, (1,))
    observation_size = 2
    observation_bounds = ((0.0, 0.0), (1.0, 1.0))
    horizon = 1
    gamma = 0.99  # irrelevant with one-step episodes
    default_params = BanditParams()

    def _reset(self, key, params):
        return jnp.zeros(())

    def _step(self, key, inner, action, params):
        mean, std = reward_moments(action[0], params.noise_floor)
        reward = mean + std * jax.random.normal(key)
        return inner, reward, jnp.bool_(False)

    def _observe(self, inner, params):
        return jnp.ones(1)


def closed_form_objective(action, objective: str, level: float, noise_floor: float = 1e-5) -> np.ndarray:
    """Exact objective of the fixed action a (SPEC 6): the reward is Normal(mu, sigma^2).

    objective: "neutral", "mean_rmad" (lam), "rcvar" (alpha), "mean_volatility" (beta).
    """
    x = 1.0 - np.abs(np.clip(np.asarray(action, float), -1, 1))
    sigma = np.sqrt(2.0) * (x**2 + noise_floor)
    if objective == "neutral":
        return x
    if objective == "mean_rmad":  # E|Z - mu| = sigma sqrt(2/pi)
        return x - level * sigma * np.sqrt(2.0 / np.pi)
    if objective == "rcvar":  # CVaR of a normal: mu - sigma phi(z_alpha) / alpha
        if level >= 1.0:
            return x
        return x - sigma * stats.norm.pdf(stats.norm.ppf(level)) / level
    if objective == "mean_volatility":
        return x - level * sigma**2
    raise ValueError(f"no closed form for objective {objective!r}")
