"""The bandit's optimum for the *stochastic* policy that training optimises.

Training uses a Gaussian policy with fixed std e^-2 (docs/math.md §6), whose own action
noise changes the reward distribution. This evaluates, by Monte Carlo with
common random numbers, the objective of Normal(mu, e^-4) actions for mu on a
grid, and prints the best mu per level next to the deterministic optimum a*.

    .venv/bin/python experiments/acceptance/bandit_stochastic_optimum.py
"""

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs.bandit import reward_moments
from rewardrisk.evaluation.optimum import exact_optimum
from rewardrisk.rl.algorithms import get_algorithm
from rewardrisk.training import PAPER_LEVELS

N, STD = 400_000, float(np.exp(-2.0))
mus = jnp.linspace(0.0, 1.0, 201)
k1, k2 = jax.random.split(jax.random.PRNGKey(0))
za, zr = jax.random.normal(k1, (N,)), jax.random.normal(k2, (N,))


def objective_values(name, level):
    obj = get_algorithm(name).make_objective(level)

    def value(mu):
        mean, std = reward_moments(mu + STD * za)  # the env clips actions to [-1, 1]
        return obj.value(mean + std * zr, jnp.ones(N))

    return np.asarray(jax.lax.map(value, mus))


print(f"{'algo':10s} {'level':>7s} {'a* (det.)':>9s} {'mu* (stoch.)':>12s}")
for name in ["rmad-ppo", "rcvar-ppo", "trvo"]:
    algo = get_algorithm(name)
    for level in PAPER_LEVELS["bandit"][algo.risk_param]:
        values = objective_values(name, level)
        print(
            f"{name:10s} {level:7g} {exact_optimum('bandit', name, level)['exact_action']:9.3f} "
            f"{float(mus[int(np.argmax(values))]):12.3f}",
            flush=True,
        )
