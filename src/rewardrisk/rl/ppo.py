"""PPO (docs/math.md §4): clipped surrogate, epochs of shuffled minibatches.

Defaults: clip 0.2, value coefficient 0.5, Adam 3e-4 decaying linearly to 0,
10 epochs, minibatch 64, per-minibatch advantage normalisation, global
gradient-norm clip 0.5. Minibatches are fixed-size (see `minibatches`).

`PPO` is the policy update (`rl.updates`' interface, which TRPO shares).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax

from rewardrisk.rl.minibatches import Batch, minibatch_epochs
from rewardrisk.rl.networks import bias_gradients_as_products, critic
from rewardrisk.rl.updates import check_ranges, clipped_adam, flat_adam, make_policy_update


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    learning_rate: float = 3e-4
    n_epochs: int = 10
    minibatch_size: int = 64
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5

    def validate(self, where: str = "ppo") -> None:
        """Raises RewardRiskError naming the first field out of its range, as `where`.field."""
        check_ranges(
            self,
            where,
            whole=("n_epochs", "minibatch_size"),
            positive=("learning_rate", "clip", "max_grad_norm"),
            non_negative=("vf_coef", "ent_coef"),
        )


def make_optimizer(cfg: PPOConfig, n_updates: int, batch_size: int):
    n_minibatches = max(batch_size // cfg.minibatch_size, 1)
    schedule = optax.linear_schedule(cfg.learning_rate, 0.0, n_updates * cfg.n_epochs * n_minibatches)
    return clipped_adam(schedule, cfg.max_grad_norm, eps=1e-5)


def ppo_loss(params, policy, batch: Batch, cfg: PPOConfig):
    dist = policy.distribution(params["policy"], batch.obs)
    log_prob = policy.log_prob(dist, batch.action)
    ratio = jnp.exp(log_prob - batch.log_prob)
    adv = (batch.advantage - batch.advantage.mean()) / (batch.advantage.std() + 1e-8)
    if batch.weight is not None:  # weight > 0 commutes with the clip's min (docs/math.md §4.0)
        adv = adv * batch.weight
    policy_loss = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv))
    value_loss = jnp.mean(jnp.sum((critic(params["critic"], batch.obs) - batch.targets) ** 2, axis=-1))
    entropy = jnp.mean(policy.entropy(dist))
    loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
    approx_kl = jnp.mean((ratio - 1) - (log_prob - batch.log_prob))
    return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy, "kl": approx_kl}


def ppo_update(params, opt_state, optimizer, policy, batch: Batch, key, cfg: PPOConfig):
    """cfg.n_epochs epochs over shuffled minibatches; returns (params, opt_state, info)."""
    grad_fn = jax.grad(ppo_loss, has_aux=True)

    def minibatch_step(carry, idx):
        params, opt_state = carry
        mb = jax.tree.map(lambda x: x[idx], batch)
        grads, info = grad_fn(params, policy, mb, cfg)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), info

    n = batch.log_prob.shape[0]
    (params, opt_state), info = minibatch_epochs(
        minibatch_step, (params, opt_state), key, n, cfg.minibatch_size, cfg.n_epochs
    )
    return params, opt_state, jax.tree.map(jnp.mean, info)


@dataclasses.dataclass(frozen=True)
class PPO:
    """PPO as a policy update: one Adam over the policy and the critic."""

    config: PPOConfig
    policy: Any
    n_updates: int
    batch_size: int
    one_run: bool = False  # a single run's layout: Adam over one flat vector (`flat_adam`), bias products

    def _adam(self):
        return flat_adam(make_optimizer(self.config, self.n_updates, self.batch_size), self.one_run)

    def init(self, policy_params, critic_params):
        return self._adam().init({"policy": policy_params, "critic": critic_params})

    def update(self, state, policy_params, critic_params, batch: Batch, key, line_search=None):
        """Epochs of clipped steps on the batch's direction advantage (no line search)."""
        params = {"policy": policy_params, "critic": critic_params}
        with bias_gradients_as_products(self.one_run):  # faster for one run, slower vmapped
            params, state, info = ppo_update(params, state, self._adam(), self.policy, batch, key, self.config)
        return params["policy"], params["critic"], state, info


@make_policy_update.register
def _(settings: PPOConfig, policy, *, n_updates: int, batch_size: int, one_run: bool = False) -> PPO:
    return PPO(settings, policy, n_updates, batch_size, one_run)
