"""TRPO (docs/math.md §4), read top to bottom.

1. g = gradient of the surrogate mean(ratio * A_dir) (+ entropy bonus) at theta_old;
2. x = F^{-1} g by conjugate gradient (15 iterations, damping 0.1), F the
   Fisher matrix of the mean KL, applied as Fisher-vector products; on a random
   1/`fvp_subsample` of the batch's states when that is > 1 (the TRPO of OpenAI
   baselines uses a fifth: F is an average over states, which a fifth of them
   estimates well, at a fifth of the cost of CG's 16 products). Random, not
   every k-th: a batch is laid out t * n_envs + e, so a stride would pick the
   same envs whenever n_envs shares a factor with it;
3. full step sqrt(2 max_kl / x^T F x) x;
4. backtracking line search over step fractions 0.8^i: accept the first
   candidate whose line-search objective L improves on L(theta_old) and whose
   mean KL <= max_kl, else keep theta_old;
5. the critic by Adam (1e-3), vf_iters epochs of minibatches of 64.
The direction's advantage and L come from the objective (RMAD-TRPO has its own).
`TRPO` wraps the steps in the policy update interface that PPO shares.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from rewardrisk.errors import RewardRiskError
from rewardrisk.rl.minibatches import Batch, minibatch_epochs, shuffled_indices
from rewardrisk.rl.networks import critic
from rewardrisk.rl.updates import check_ranges, flat_adam, make_policy_update


@dataclasses.dataclass(frozen=True)
class TRPOConfig:
    max_kl: float = 0.01
    cg_iters: int = 15
    cg_damping: float = 0.1
    line_search_steps: int = 10
    line_search_shrink: float = 0.8
    ent_coef: float = 0.0
    vf_iters: int = 10
    vf_lr: float = 1e-3
    minibatch_size: int = 64
    fvp_subsample: int = 1  # Fisher-vector products on a random 1/k of the states (the line search's KL: all)

    def validate(self, where: str = "trpo") -> None:
        """Raises RewardRiskError naming the first field out of its range, as `where`.field."""
        check_ranges(
            self,
            where,
            whole=("cg_iters", "line_search_steps", "vf_iters", "minibatch_size", "fvp_subsample"),
            positive=("max_kl", "vf_lr"),
            non_negative=("cg_damping", "ent_coef"),
        )
        if not 0 < self.line_search_shrink < 1:
            raise RewardRiskError(f"{where}.line_search_shrink must lie in (0, 1), got {self.line_search_shrink!r}")


def conjugate_gradient(matvec: Callable, b, iters: int):
    """Solve A x = b for symmetric positive-definite A given as a matvec."""

    def body(carry, _):
        x, r, p, rr = carry
        ap = matvec(p)
        step = rr / (jnp.dot(p, ap) + 1e-12)
        x, r = x + step * p, r - step * ap
        rr_new = jnp.dot(r, r)
        p = r + (rr_new / (rr + 1e-12)) * p
        return (x, r, p, rr_new), None

    x0 = jnp.zeros_like(b)
    (x, *_), _ = jax.lax.scan(body, (x0, b, b, jnp.dot(b, b)), None, length=iters)
    return x


def make_critic_optimizer(cfg: TRPOConfig):
    return optax.adam(cfg.vf_lr)


def fisher_indices(key, n: int, every: int):
    """The states F is averaged on: ceil(n / every) distinct ones drawn at random with `key`, or every
    `every`-th when `key` is None (fixed, for checks by hand)."""
    count = -(-n // every)
    if key is None:
        return jnp.arange(0, n, every)
    return jnp.sort(shuffled_indices(key, n)[:count])


def trpo_policy_step(policy, policy_params, batch: Batch, cfg: TRPOConfig, line_search_objective: Callable, key=None):
    """Steps 1-4. line_search_objective(ratio, advantages [N, C]) -> scalar L; `key` draws the
    Fisher-vector products' states (`fisher_indices`)."""
    flat, unravel = ravel_pytree(policy_params)
    old_dist = jax.lax.stop_gradient(policy.distribution(policy_params, batch.obs))
    adv = (batch.advantage - batch.advantage.mean()) / (batch.advantage.std() + 1e-8)
    line_search_advantages = batch.advantages
    if batch.weight is not None:  # the gamma^t-weighted surrogates (docs/math.md §4.0)
        adv = adv * batch.weight
        line_search_advantages = batch.advantages * batch.weight[:, None]

    def ratio_and_dist(theta):
        dist = policy.distribution(unravel(theta), batch.obs)
        return jnp.exp(policy.log_prob(dist, batch.action) - batch.log_prob), dist

    def entropy_bonus(dist):
        return cfg.ent_coef * jnp.mean(policy.entropy(dist))

    def direction_surrogate(theta):
        ratio, dist = ratio_and_dist(theta)
        return jnp.mean(ratio * adv) + entropy_bonus(dist)

    def mean_kl(theta, obs=batch.obs, old=old_dist):
        return jnp.mean(policy.kl(old, policy.distribution(unravel(theta), obs)))

    if cfg.fvp_subsample > 1:
        idx = fisher_indices(key, batch.obs.shape[0], cfg.fvp_subsample)
        fisher_obs, fisher_old = batch.obs[idx], jax.tree.map(lambda x: x[idx], old_dist)
    else:
        fisher_obs, fisher_old = batch.obs, old_dist

    def fisher_vector(v):
        fisher_kl = lambda theta: mean_kl(theta, fisher_obs, fisher_old)  # noqa: E731
        return jax.jvp(jax.grad(fisher_kl), (flat,), (v,))[1] + cfg.cg_damping * v

    g = jax.grad(direction_surrogate)(flat)
    x = conjugate_gradient(fisher_vector, g, cfg.cg_iters)
    full_step = jnp.sqrt(2.0 * cfg.max_kl / (jnp.dot(x, fisher_vector(x)) + 1e-12)) * x

    def objective_and_kl(theta):
        ratio, dist = ratio_and_dist(theta)
        return line_search_objective(ratio, line_search_advantages) + entropy_bonus(dist), mean_kl(theta)

    old_objective, _ = objective_and_kl(flat)
    fractions = jnp.asarray(cfg.line_search_shrink, flat.dtype) ** jnp.arange(cfg.line_search_steps)

    def untried(carry):
        tried, accepted, _, _ = carry
        return (tried < cfg.line_search_steps) & ~accepted

    def try_next(carry):  # one candidate at a time: the first accepted is usually the first or second
        tried, _, _, _ = carry
        objective, kl = objective_and_kl(flat + fractions[tried] * full_step)
        return tried + 1, (objective > old_objective) & (kl <= cfg.max_kl), objective, kl

    kl_type = jax.eval_shape(mean_kl, flat).dtype  # under x64 not always the objective's
    start = (jnp.zeros((), jnp.int32), jnp.zeros((), bool), old_objective, jnp.zeros((), kl_type))
    tried, accepted, objective, kl = jax.lax.while_loop(untried, try_next, start)
    fraction = fractions[tried - 1]
    new_flat = jnp.where(accepted, flat + fraction * full_step, flat)
    info = {
        "kl": jnp.where(accepted, kl, 0.0),
        "policy_loss": -jnp.where(accepted, objective, old_objective),
        "step_accepted": accepted.astype(jnp.float32),
        "step_fraction": jnp.where(accepted, fraction, 0.0),
        "entropy": jnp.mean(policy.entropy(old_dist)),
    }
    return unravel(new_flat), info


def fit_critic(critic_params, opt_state, optimizer, obs, targets, key, cfg: TRPOConfig):
    """Step 5: vf_iters epochs of Adam on the squared error, minibatches of 64."""

    def loss(params, idx):
        return jnp.mean(jnp.sum((critic(params, obs[idx]) - targets[idx]) ** 2, axis=-1))

    def minibatch_step(carry, idx):
        params, opt_state = carry
        value, grads = jax.value_and_grad(loss)(params, idx)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), value

    (critic_params, opt_state), losses = minibatch_epochs(
        minibatch_step, (critic_params, opt_state), key, obs.shape[0], cfg.minibatch_size, cfg.vf_iters
    )
    return critic_params, opt_state, jnp.mean(losses)


@dataclasses.dataclass(frozen=True)
class TRPO:
    """TRPO as a policy update: a natural-gradient policy step, then Adam on the critic."""

    config: TRPOConfig
    policy: Any
    one_run: bool = False  # a single run's layout: the critic's Adam over one flat vector (`updates.flat_adam`)

    def _adam(self):
        return flat_adam(make_critic_optimizer(self.config), self.one_run)

    def init(self, policy_params, critic_params):
        return self._adam().init(critic_params)

    def update(self, state, policy_params, critic_params, batch: Batch, key, line_search=None):
        """`line_search(ratio, advantages)`: the objective a step must improve (required)."""
        if line_search is None:
            raise TypeError("TRPO.update needs the batch's line-search objective")
        k_critic, k_fisher = jax.random.split(key)
        policy_params, info = trpo_policy_step(self.policy, policy_params, batch, self.config, line_search, k_fisher)
        critic_params, state, value_loss = fit_critic(
            critic_params, state, self._adam(), batch.obs, batch.targets, k_critic, self.config
        )
        return policy_params, critic_params, state, {**info, "value_loss": value_loss}


@make_policy_update.register
def _(settings: TRPOConfig, policy, *, n_updates: int, batch_size: int, one_run: bool = False) -> TRPO:
    return TRPO(settings, policy, one_run)  # the step size comes from max_kl, not a schedule
