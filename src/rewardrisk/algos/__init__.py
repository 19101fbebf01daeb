"""The paper's algorithms as objective x optimiser (SPEC 4).

An `Algorithm` says which risk objective it optimises, with which optimiser,
and how the per-step rewards become advantage channels. Optimisers know nothing
about risk beyond those channels:
  - one channel, R~ (every algorithm but RMAD-TRPO);
  - RMAD-TRPO: two channels, r and r - lam |r - J|; the search direction uses
    A^{lam,psi} = A^lam + lam psi A and the line search accepts on
    L = mean(ratio A^lam) - lam |mean(ratio A)|.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from rewardrisk import objectives as o
from rewardrisk.errors import RewardRiskError


@dataclasses.dataclass(frozen=True)
class Algorithm:
    name: str
    optimiser: str  # "ppo" | "trpo"
    objective: str  # key of objectives.OBJECTIVES
    risk_param: str | None  # "lam" | "alpha" | "beta" | None
    two_channels: bool = False

    @property
    def n_channels(self) -> int:
        return 2 if self.two_channels else 1

    def make_objective(self, level, iteration=0, curriculum_tau=None, offset=True):
        """The objective at risk level `level` (traced), iteration k of training."""
        if self.objective == "neutral":
            return o.Neutral()
        if self.objective == "mean_rmad":
            return o.MeanRMAD(lam=level)
        if self.objective == "rcvar":
            alpha = level if curriculum_tau is None else o.alpha_curriculum(iteration, level, curriculum_tau)
            return o.RCVaR(alpha=alpha, offset=offset)
        if self.objective == "mean_volatility":
            return o.MeanVolatility(beta=level)
        raise AssertionError(self.objective)

    def channel_rewards(self, objective, r, stats):
        """Per-step rewards of each advantage channel: [..., C]."""
        if self.two_channels:
            lam = objective.lam
            return jnp.stack([r, r - lam * jnp.abs(r - stats["J"])], axis=-1)
        return objective.transform(r, stats)[..., None]

    def direction_advantage(self, objective, advantages, stats):
        """The advantage whose surrogate gradient is the search direction: [...]."""
        if self.two_channels:
            return advantages[..., 1] + objective.lam * stats["psi"] * advantages[..., 0]
        return advantages[..., 0]

    def surrogate(self, objective, ratio, advantages):
        """The line-search objective L(theta) (mean over the batch)."""
        if self.two_channels:
            return jnp.mean(ratio * advantages[..., 1]) - objective.lam * jnp.abs(jnp.mean(ratio * advantages[..., 0]))
        return jnp.mean(ratio * advantages[..., 0])


ALGORITHMS = {
    a.name: a
    for a in (
        Algorithm("ppo", "ppo", "neutral", None),
        Algorithm("trpo", "trpo", "neutral", None),
        Algorithm("rmad-ppo", "ppo", "mean_rmad", "lam"),
        Algorithm("rmad-trpo", "trpo", "mean_rmad", "lam", two_channels=True),
        Algorithm("rcvar-ppo", "ppo", "rcvar", "alpha"),
        Algorithm("rcvar-trpo", "trpo", "rcvar", "alpha"),
        Algorithm("trvo", "trpo", "mean_volatility", "beta"),
        Algorithm("mvpi-ppo", "ppo", "mean_volatility", "beta"),
    )
}


def get_algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise RewardRiskError(f"unknown algorithm {name!r}; valid: {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]
