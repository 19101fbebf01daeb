"""Continuous bandit ("mab"), docs/math.md §5: higher mean means higher risk.

Action a in [-1, 1]; reward ~ Normal(1 - |a|, variance 2 ((1 - |a|)^2 + 1e-5)^2);
one-step episodes with a constant observation.
"""

from __future__ import annotations

import dataclasses
import math
from statistics import NormalDist

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs.bandit_stochastic import stochastic_objective, stochastic_optimum
from rewardrisk.envs.base import Box, FunctionalEnv, PolicyFamily
from rewardrisk.errors import RewardRiskError
from rewardrisk.risk import objectives as o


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
    absorbing_termination = False  # episodes end only at the horizon
    default_params = BanditParams()

    def _reset(self, key, params):
        return jnp.zeros(())

    def _step(self, key, inner, action, params):
        mean, std = reward_moments(action[0], params.noise_floor)
        reward = mean + std * jax.random.normal(key)
        return inner, reward, jnp.bool_(False)

    def _observe(self, inner, params):
        return jnp.ones(1)

    reports_start_action = True
    evaluation_columns = (
        "mean_action",
        "optimal_action",
        "stochastic_optimal_action",
        "stochastic_optimum",
        "stochastic_gap",
    )
    has_closed_form = True

    def policy_family(self):
        return PolicyFamily("action", np.round(np.arange(0, 101) * 0.01, 2), fixed_action)

    def closed_form(self, action, objective):
        return closed_form_objective(action, objective, self.default_params.noise_floor)

    def closed_form_measures(self, action) -> dict:
        return closed_form_measures(action, self.default_params.noise_floor)

    def stochastic_closed_form(self, mean_action, std, objective) -> np.ndarray:
        return stochastic_objective(mean_action, std, objective, self.default_params.noise_floor)

    def stochastic_optimum(self, std, objective) -> tuple[float, float]:
        return stochastic_optimum(std, objective, self.default_params.noise_floor)


def fixed_action(a):
    return lambda key, obs: jnp.full((1,), a)


def _normal_moments(action, noise_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """`reward_moments` in float64 numpy, for the closed forms."""
    x = 1.0 - np.abs(np.clip(np.asarray(action, float), -1, 1))
    return x, np.sqrt(2.0) * (x**2 + noise_floor)


def closed_form_measures(action, noise_floor: float = 1e-5) -> dict:
    """Exact J, RMAD and volatility of the fixed action a: the reward is Normal(x, sigma^2)."""
    x, sigma = _normal_moments(action, noise_floor)
    return {"J": x, "rmad": sigma * np.sqrt(2.0 / np.pi), "volatility": sigma**2}


def closed_form_objective(action, objective: o.Objective, noise_floor: float = 1e-5) -> np.ndarray:
    """Exact objective of the fixed action a (docs/math.md §6): the reward is Normal(x, sigma^2),
    x = 1 - |a|, sigma = sqrt(2) (x^2 + noise_floor). Risk levels must be concrete numbers."""
    x, sigma = _normal_moments(action, noise_floor)
    level = {k: float(v) for k, v in objective.params.items()}
    if isinstance(objective, o.Neutral):
        return x
    if isinstance(objective, o.MeanRMAD):  # E|Z - mu| = sigma sqrt(2/pi)
        return x - level["lam"] * sigma * np.sqrt(2.0 / np.pi)
    if isinstance(objective, o.RCVaR):  # CVaR of a normal: mu - sigma phi(z_alpha) / alpha
        alpha = level["alpha"]
        if alpha >= 1.0:
            return x
        z = NormalDist().inv_cdf(alpha)
        return x - sigma * math.exp(-0.5 * z * z) / math.sqrt(2 * math.pi) / alpha
    if isinstance(objective, o.MeanVolatility):
        return x - level["beta"] * sigma**2
    if isinstance(objective, o.MeanSqrtVolatility):
        return x - level["beta"] * sigma
    if isinstance(objective, o.MeanSqrtSemiVolatility):  # E[((Z - mu)_-)^2] = sigma^2 / 2
        return x - level["beta"] * sigma / np.sqrt(2.0)
    raise RewardRiskError(f"the bandit has no closed form for the objective {objective.name!r}")
