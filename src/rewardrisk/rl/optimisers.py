"""The optimiser interface PPO and TRPO share (optax's `GradientTransformation` is the model:
an `init` and an `update`, nothing about risk), and the flat-vector Adam both may use.

    opt = make_optimiser(PPOConfig(), policy, n_updates=100, batch_size=1000)   # or TRPOConfig()
    state = opt.init(policy_params, critic_params)
    policy_params, critic_params, state, info = opt.update(state, policy_params, critic_params, batch, key,
                                                           line_search=L)

`line_search(ratio, advantages) -> L` is the batch's line-search objective (the risk objective's
surrogate, docs/math.md §4): TRPO accepts a step by it; PPO's clipped step needs none and ignores it,
as most optax transforms ignore `params`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, Protocol

import optax

from rewardrisk.errors import RewardRiskError
from rewardrisk.rl.minibatches import Batch


class Optimiser(Protocol):
    def init(self, policy_params, critic_params) -> Any: ...

    def update(
        self, state, policy_params, critic_params, batch: Batch, key, line_search: Callable | None = None
    ) -> tuple[Any, Any, Any, dict]: ...


@functools.singledispatch
def make_optimiser(settings, policy, *, n_updates: int, batch_size: int, flat: bool = False) -> Optimiser:
    """The optimiser its settings' type names (`PPOConfig` -> `PPO`, `TRPOConfig` -> `TRPO`);
    `n_updates` and `batch_size` size schedules that need them (PPO's decaying learning rate)."""
    raise RewardRiskError(f"no optimiser for settings of type {type(settings).__name__}")


def flat_adam(optimizer, flat: bool):
    """`optimizer` over the parameters raveled into one vector when `flat`: the same update up to the
    order of the gradient-norm sum, in a few array operations instead of a few per parameter array.
    That is faster when one run has a device to itself (its small arrays cost per operation, not per
    element) and slower when many vmapped runs share one (the raveling copies)."""
    return optax.flatten(optimizer) if flat else optimizer
