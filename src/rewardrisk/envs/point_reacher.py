"""Point Reacher and Noisy Point Reacher, docs/math.md §5.

Position s in [-10, 10], action a in [-2, 2], horizon 10, gamma 0.9, s_0 uniform
on [-5.1, -5] U [5, 5.1].
- Point Reacher: s' ~ Normal(s + a, a^2 + 0.01), r = -(0.1 |s'| + ((|a| - 1)_+)^2).
- Noisy: s' ~ Normal(s + a, (|a| + 0.01)^0.26), r ~ Normal(-(0.1 |s'|)^0.26, |a|^3).
s' is clipped to [-10, 10] in both.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs.base import Box, FunctionalEnv, PolicyFamily


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PointReacherParams:
    bound: float = 10.0
    start_low: float = 5.0
    start_high: float = 5.1


class PointReacher(FunctionalEnv):
    name = "point-reacher"
    action_space = Box(-2.0, 2.0, (1,))
    observation_size = 2
    observation_bounds = ((-10.0, 0.0), (10.0, 1.0))
    horizon = 10
    gamma = 0.9
    absorbing_termination = False  # episodes end only at the horizon
    default_params = PointReacherParams()
    noisy = False

    def _reset(self, key, params):
        k_side, k_pos = jax.random.split(key)
        side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        return side * jax.random.uniform(k_pos, minval=params.start_low, maxval=params.start_high)

    def _step(self, key, s, action, params):
        a = jnp.clip(action[0], -2.0, 2.0)
        k_move, k_reward = jax.random.split(key)
        if self.noisy:
            std = (jnp.abs(a) + 0.01) ** 0.13  # variance (|a| + 0.01)^0.26
        else:
            std = jnp.sqrt(a**2 + 0.01)
        s_next = jnp.clip(s + a + std * jax.random.normal(k_move), -params.bound, params.bound)
        if self.noisy:
            mean = -((0.1 * jnp.abs(s_next)) ** 0.26)
            reward = mean + jnp.abs(a) ** 1.5 * jax.random.normal(k_reward)  # variance |a|^3
        else:
            reward = -(0.1 * jnp.abs(s_next) + jnp.maximum(jnp.abs(a) - 1.0, 0.0) ** 2)
        return s_next, reward, jnp.bool_(False)

    def _observe(self, s, params):
        return s[None]

    reports_start_action = True
    evaluation_columns = ("mean_action", "optimal_action")  # the trained speed at the start, the best fixed speed

    def policy_family(self):
        """Move towards 0 at a fixed speed v, or by the remaining distance when it is shorter."""
        return PolicyFamily("speed", np.round(np.arange(0, 201) * 0.01, 2), towards_zero)


def towards_zero(v):
    return lambda key, obs: jnp.atleast_1d(-jnp.sign(obs[0]) * jnp.minimum(v, jnp.abs(obs[0])))


class NoisyPointReacher(PointReacher):
    name = "noisy-point-reacher"
    noisy = True
