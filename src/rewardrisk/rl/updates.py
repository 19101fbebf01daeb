"""The policy update interface PPO and TRPO share (optax's `GradientTransformation` is the model:
an `init` and an `update`, nothing about risk), and the flat-vector Adam both may use.

    step = make_policy_update(PPOConfig(), policy, n_updates=100, batch_size=1000)   # or TRPOConfig()
    state = step.init(policy_params, critic_params)
    policy_params, critic_params, state, info = step.update(state, policy_params, critic_params, batch, key,
                                                            line_search=L)

`line_search(ratio, advantages) -> L` is the batch's line-search objective (the risk objective's
surrogate, docs/math.md §4): TRPO accepts a step by it; PPO's clipped step needs none and ignores it,
as most optax transforms ignore `params`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import optax
from optax._src.numerics import safe_increment

from rewardrisk.errors import RewardRiskError
from rewardrisk.rl.minibatches import Batch


class PolicyUpdate(Protocol):
    def init(self, policy_params, critic_params) -> Any: ...

    def update(
        self, state, policy_params, critic_params, batch: Batch, key, line_search: Callable | None = None
    ) -> tuple[Any, Any, Any, dict]: ...


@functools.singledispatch
def make_policy_update(settings, policy, *, n_updates: int, batch_size: int, one_run: bool = False) -> PolicyUpdate:
    """The policy update its settings' type names (`PPOConfig` -> `PPO`, `TRPOConfig` -> `TRPO`);
    `n_updates` and `batch_size` size schedules that need them (PPO's decaying learning rate)."""
    raise RewardRiskError(f"no policy update for settings of type {type(settings).__name__}")


def flat_adam(optimizer, flat: bool):
    """`optimizer` over the parameters raveled into one vector when `flat`: the same update up to the
    order of the gradient-norm sum, in a few array operations instead of a few per parameter array.
    That is faster when one run has a device to itself (its small arrays cost per operation, not per
    element) and slower when many vmapped runs share one (the raveling copies)."""
    return optax.flatten(optimizer) if flat else optimizer


def clipped_adam(learning_rate, max_norm: float, eps: float, b1: float = 0.9, b2: float = 0.999):
    """`optax.chain(optax.clip_by_global_norm(max_norm), optax.adam(learning_rate, b1, b2, eps))`
    with its state (checkpoints load in either), and the same update up to rounding, in fewer passes.

    optax materialises every clipped gradient, g / norm * max_norm, before Adam's moments read it:
    a pass over every parameter, and on XLA:CPU a kernel for each array. Here the clip is one scalar
    factor that each array's moment updates apply as they go."""
    reference = optax.chain(optax.clip_by_global_norm(max_norm), optax.adam(learning_rate, b1, b2, eps))

    def update(grads, state, params=None):
        clip_state, (adam, rate_state) = state  # rate_state counts steps for a schedule only
        norm = optax.tree.norm(grads)
        factor = jnp.where(norm < max_norm, 1.0, max_norm / norm)
        count = safe_increment(adam.count)
        mu_scale, nu_scale = 1 / (1 - b1**count), 1 / (1 - b2**count)  # Adam's bias corrections
        scheduled = callable(learning_rate)
        rate = learning_rate(rate_state.count) if scheduled else learning_rate

        clipped = lambda g: g * factor.astype(g.dtype)  # noqa: E731
        mu = jax.tree.map(lambda g, m: (1 - b1) * clipped(g) + b1 * m, grads, adam.mu)
        nu = jax.tree.map(lambda g, v: (1 - b2) * clipped(g) ** 2 + b2 * v, grads, adam.nu)

        def step(m, v):
            m_hat, v_hat = m * mu_scale.astype(m.dtype), v * nu_scale.astype(v.dtype)
            return -jnp.asarray(rate, m.dtype) * (m_hat / (jnp.sqrt(v_hat) + eps))

        updates = jax.tree.map(step, mu, nu)
        adam = adam._replace(count=count, mu=mu, nu=nu)
        if scheduled:
            rate_state = rate_state._replace(count=safe_increment(rate_state.count))
        return updates, (clip_state, (adam, rate_state))

    return optax.GradientTransformation(reference.init, update)


def check_ranges(settings, where: str, *, whole=(), positive=(), non_negative=()) -> None:
    """A policy update's settings (PPO's, TRPO's) in range, in this order: `whole` count something (whole
    numbers >= 1), `positive` are step sizes, radii and bounds (> 0), `non_negative` are weights (>= 0)."""
    for field in whole:
        value = getattr(settings, field)
        if not isinstance(value, int) or value < 1:
            raise RewardRiskError(f"{where}.{field} must be a whole number >= 1, got {value!r}")
    for field in positive:
        if not getattr(settings, field) > 0:  # NaN too
            raise RewardRiskError(f"{where}.{field} must be > 0, got {getattr(settings, field)!r}")
    for field in non_negative:
        if not getattr(settings, field) >= 0:
            raise RewardRiskError(f"{where}.{field} must be >= 0, got {getattr(settings, field)!r}")
