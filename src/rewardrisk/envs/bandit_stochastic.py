"""The bandit's training policy scored exactly (docs/math.md §6): the Gaussian policy
Normal(mu, std^2) whose actions the env clips to [-1, 1], as training runs it with a fixed std.

Its reward's law is a mixture over the action noise z ~ Normal(0, 1) of Normal(x(a), sigma(a)^2),
a = clip(mu + std z, -1, 1), so every measure is an integral over z of closed-form normal terms;
`stochastic_optimum` finds mu*, the best mean action at that std: the optimum of what a run with
fixed action noise trains for (`envs.bandit.closed_form_objective` is the deterministic one).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.errors import RewardRiskError
from rewardrisk.risk import objectives as o

# Actions a = clip(mu + std z, -1, 1), z ~ Normal(0, 1): the reward's law is a mixture over z of
# Normal(x(a), sigma(a)^2), and every measure is an integral over z of closed-form normal terms,
# by the trapezoid rule on z in [-8, 8] (the mass outside is 1e-15); its error at the kinks of |a|
# at 0 and of the clip at +-1 is about h^2 = 1.6e-5 times the kink's size. Float64 throughout.
QUADRATURE_NODES = 4001


def _quadrature():
    z = jnp.linspace(-8.0, 8.0, QUADRATURE_NODES)
    w = jnp.exp(-0.5 * z * z).at[jnp.array([0, -1])].multiply(0.5)
    return z, w / jnp.sum(w)


def _phi(u):
    return jnp.exp(-0.5 * u * u) / math.sqrt(2.0 * math.pi)


@functools.partial(jax.jit, static_argnames=("with_rcvar",))
def _stochastic_measures(mean_action, std, noise_floor, alpha, with_rcvar: bool):
    """J, RMAD, volatility, semi-volatility and RCVaR_alpha of Normal(mu, std^2) for each mu [m]:
    Y = r - c ~ Normal(d, s^2) per component has E|Y| = s 2 phi(d/s) + d (2 Phi(d/s) - 1),
    E[Y^2] = d^2 + s^2, E[Y^2; Y < 0] = (d^2 + s^2) Phi(-d/s) - d s phi(d/s) and
    E[(-Y)_+] = s phi(d/s) - d Phi(-d/s); RCVaR's quantile rho of the mixture by bisection."""
    z, w = _quadrature()
    a = jnp.clip(mean_action[:, None] + std * z, -1.0, 1.0)
    x = 1.0 - jnp.abs(a)
    sigma = jnp.sqrt(2.0) * (x**2 + noise_floor)
    Phi = jax.scipy.special.ndtr
    J = jnp.sum(w * x, axis=-1)
    d = x - J[:, None]
    u = d / sigma
    out = {
        "J": J,
        "rmad": jnp.sum(w * (sigma * 2.0 * _phi(u) + d * (2.0 * Phi(u) - 1.0)), axis=-1),
        "volatility": jnp.sum(w * (d * d + sigma * sigma), axis=-1),
        "semi_volatility": jnp.sum(w * ((d * d + sigma * sigma) * Phi(-u) - d * sigma * _phi(u)), axis=-1),
    }
    if with_rcvar:

        def bisect(_, bounds):
            low, high = bounds
            mid = 0.5 * (low + high)
            below = jnp.sum(w * Phi((mid[:, None] - x) / sigma), axis=-1) < alpha
            return jnp.where(below, mid, low), jnp.where(below, high, mid)

        bounds = (jnp.min(x - 9.0 * sigma, axis=-1), jnp.max(x + 9.0 * sigma, axis=-1))
        low, high = jax.lax.fori_loop(0, 45, bisect, bounds)  # 45 halvings of a bracket of width < 27: 8e-13
        rho = 0.5 * (low + high)
        e = x - rho[:, None]
        shortfall = jnp.sum(w * (sigma * _phi(e / sigma) - e * Phi(-e / sigma)), axis=-1)  # E[(rho - r)_+]
        out["rcvar"] = rho - shortfall / alpha
    return out


def stochastic_measures(mean_action, std, noise_floor: float = 1e-5, alpha=None) -> dict:
    """J, RMAD, volatility, semi-volatility (and RCVaR at `alpha`, if given) of the stochastic policy
    Normal(mean_action, std^2) on the bandit, whose env clips the actions: float64 arrays shaped
    like `mean_action`."""
    mu = np.asarray(mean_action, np.float64)
    with_rcvar = alpha is not None and float(alpha) < 1.0
    with jax.enable_x64(True):
        out = _stochastic_measures(
            jnp.asarray(mu.reshape(-1)), float(std), float(noise_floor), float(alpha or 1.0), with_rcvar
        )
        out = {k: np.asarray(v).reshape(mu.shape) for k, v in out.items()}
    if alpha is not None and not with_rcvar:
        out["rcvar"] = out["J"]
    return out


CLOSED_FORMS = (o.Neutral, o.MeanRMAD, o.RCVaR, o.MeanVolatility, o.MeanSqrtVolatility, o.MeanSqrtSemiVolatility)


def stochastic_objective(mean_action, std, objective: o.Objective, noise_floor: float = 1e-5) -> np.ndarray:
    """The objective of the stochastic policy Normal(mean_action, std^2), exact up to the quadrature;
    `closed_form_objective` is its std -> 0 limit. Risk levels must be concrete numbers."""
    if not isinstance(objective, CLOSED_FORMS):
        raise RewardRiskError(f"the bandit has no closed form for the objective {objective.name!r}")
    level = {k: float(v) for k, v in objective.params.items()}
    m = stochastic_measures(mean_action, std, noise_floor, level.get("alpha"))
    if isinstance(objective, o.MeanRMAD):
        return m["J"] - level["lam"] * m["rmad"]
    if isinstance(objective, o.RCVaR):
        return m["rcvar"]
    if isinstance(objective, o.MeanVolatility):
        return m["J"] - level["beta"] * m["volatility"]
    if isinstance(objective, o.MeanSqrtVolatility):
        return m["J"] - level["beta"] * np.sqrt(m["volatility"])
    if isinstance(objective, o.MeanSqrtSemiVolatility):
        return m["J"] - level["beta"] * np.sqrt(m["semi_volatility"])
    return m["J"]  # risk-neutral


PLATEAU = 1e-9  # values this close to the best count as the best: the least such mu is mu*


def stochastic_optimum(std, objective: o.Objective, noise_floor: float = 1e-5) -> tuple[float, float]:
    """(mu*, its objective): the best mean action of the policy Normal(mu, std^2), on mu in
    [0, 1 + 8 std] in steps of 0.02, then within a step of the best in steps of 0.0002. The
    objective is even in mu, so mu >= 0; where it is flat (every action clipped to 1, or a kink at
    0), mu* is the least mu within `PLATEAU` of the best."""

    def best(grid):
        values = stochastic_objective(grid, std, objective, noise_floor)
        i = int(np.flatnonzero(values >= values.max() - PLATEAU)[0])
        return float(grid[i]), float(values[i])

    coarse, _ = best(np.arange(0.0, 1.0 + 8.0 * float(std) + 0.02, 0.02))
    return best(np.clip(coarse + np.arange(-100, 101) * 2e-4, 0.0, None))
