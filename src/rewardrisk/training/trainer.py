"""One training run as pure functions (PureJaxRL's `make_train`, split into named steps).

    trainer = Trainer(config)                      # or Trainer(config, algorithm=custom_algorithm(...))
    state = trainer.init(key)
    state, metrics = trainer.iteration(state, level)
        rollout -> occupancy weights -> objective statistics -> channel rewards
        -> GAE (absorbing tail, horizon) -> policy update

Everything jit-compiles and vmaps over keys and risk levels (`training.runner`).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rewardrisk import envs
from rewardrisk.envs import Box
from rewardrisk.errors import RewardRiskError
from rewardrisk.risk.objectives import batch_measures
from rewardrisk.risk.occupancy import batch_sample, occupancy_weights
from rewardrisk.rl import Algorithm, Rollout, Segment, get_algorithm, make_rollout
from rewardrisk.rl.advantages import gae, tail_value
from rewardrisk.rl.minibatches import Batch
from rewardrisk.rl.networks import CategoricalPolicy, GaussianPolicy, init_critic
from rewardrisk.rl.updates import PolicyUpdate, make_policy_update
from rewardrisk.training.config import TrainConfig, validate_config
from rewardrisk.training.faults import fault_metrics, keep_if_faulty


class RunnerState(NamedTuple):
    policy_params: Any
    critic_params: Any
    opt_state: Any  # the policy update's (PPO: Adam over policy and critic; TRPO: the critic's Adam)
    env: Any  # the rollout's state: JAX envs' EnvCarry; host envs' observation statistics (ObsNorm) or None
    key: jax.Array
    iteration: jax.Array


def make_policy(action_space, config: TrainConfig):
    """The policy network of a config for an env's actions: Gaussian for a Box, categorical otherwise."""
    if isinstance(action_space, Box):
        return GaussianPolicy(action_space.shape[0], config.log_std_init, config.trainable_std, config.mean_bias)
    return CategoricalPolicy(action_space.n)


def default_n_envs(batch_size: int, horizon: int) -> int:
    if horizon <= batch_size and batch_size % horizon == 0:
        return batch_size // horizon
    return math.gcd(batch_size, 16) or 1


class Trainer:
    """The pure functions of one training run; see the module docstring.

    Args:
      config: the run's settings.
      algorithm: another algorithm than `config.algo` (e.g. `rl.custom_algorithm`).
      env: an env object (or a gymnasium env) instead of `config.env`'s.
      one_run: the layout of programs that train a single run: Adam over one flat vector
        (`rl.updates.flat_adam`) and PPO's bias gradients as products
        (`rl.networks.bias_gradients_as_products`); `training.runner.make_trainer` decides.

    `init(key)` gives a `RunnerState`; `iteration(state, level)` one rollout and update,
    returning the new state and the iteration's metrics; `run(state, level, n)` n of them
    in one `lax.scan` (a compiled rollout only).
    """

    def __init__(self, config: TrainConfig, algorithm: Algorithm | None = None, env=None, *, one_run: bool = False):
        self.one_run, self.algorithm_given = one_run, algorithm is not None
        env = envs.as_env(env) if env is not None else None  # a user's gymnasium env or constructor
        self.env = env if env is not None else envs.make(config.env, **config.env_kwargs)  # built once
        validate_config(config, self.env)
        self.config = config
        self.algorithm: Algorithm = algorithm or get_algorithm(config.algo)
        self.policy = make_policy(self.env.action_space, config)
        self.gamma = self.env.gamma if config.gamma is None else config.gamma
        if self.env.infinite_horizon and self.gamma != self.env.gamma:
            raise RewardRiskError(  # its episodes are cut where the env's gamma^k vanishes
                f"gamma: {self.env.name} has no time limit and was built for gamma={self.env.gamma}; "
                f"build it with gamma={self.gamma} (Agent(..., gamma=) does), or give it a horizon"
            )
        one = self.env.single_instance  # a user's instance that cannot be copied: one env
        self.n_envs = config.n_envs or (1 if one else default_n_envs(config.batch_size, self.env.horizon))
        self.n_steps = config.batch_size // self.n_envs
        self.batch_size = self.n_steps * self.n_envs
        self.n_iterations = max(config.total_steps // self.batch_size, 1)
        self.rollout: Rollout = make_rollout(
            self.env,
            self.policy,
            self.n_envs,
            self.gamma,
            asynchronous=config.vectorization == "async",
            normalize_obs=config.normalize_obs,
        )
        settings = config.update if config.update is not None else self.algorithm.settings_type()
        if not isinstance(settings, self.algorithm.settings_type):
            raise RewardRiskError(
                f"update: {self.algorithm.name} takes {self.algorithm.settings_type.__name__} settings, "
                f"got {type(settings).__name__}"
            )
        self.policy_update: PolicyUpdate = make_policy_update(
            settings, self.policy, n_updates=self.n_iterations, batch_size=self.batch_size, one_run=one_run
        )

    def init(self, key) -> RunnerState:
        k_pi, k_v, k_env, key = jax.random.split(key, 4)
        pi = self.policy.init(k_pi, self.env.observation_size)
        vf = init_critic(k_v, self.env.observation_size, self.algorithm.n_channels)
        carry = self.rollout.init_state(k_env)
        return RunnerState(pi, vf, self.policy_update.init(pi, vf), carry, key, jnp.zeros((), jnp.int32))

    def curriculum_tau(self, level):
        """RCVaR's curriculum half-life at target alpha `level`: fixed, or scale (1 - alpha) (§3.3)."""
        if self.config.curriculum_tau is not None:
            return self.config.curriculum_tau
        if self.config.curriculum_scale is not None:
            return self.config.curriculum_scale * (1.0 - jnp.asarray(level))
        return None

    def objective(self, level, iteration):
        return self.algorithm.make_objective(
            level,
            iteration=iteration,
            curriculum_tau=self.curriculum_tau(level),
            offset=self.config.offset,
            line_search=self.config.rmad_line_search,
        )

    def target_objective(self, level):
        """The objective at the run's target level, RCVaR's curriculum aside; for its value, which
        neither RCVaR's offset nor RMAD-TRPO's line search changes."""
        return self.algorithm.make_objective(level)

    def weighted_sample(self, trans):
        """The batch's rewards and occupancy weights, absorbing tails included (docs/math.md §1.2).

        With absorbing termination, each step that terminated its episode at time k
        is followed by T - k - 1 unsimulated tail steps paying `trans.tail_reward`:
        one pseudo-sample per step (weight 0 unless it terminated) after the steps.
        """
        if not self.env.absorbing_termination:
            return trans.reward.reshape(-1), occupancy_weights(trans.time.reshape(-1), self.gamma), None
        return batch_sample(trans.reward, trans.time, trans.terminated, trans.tail_reward, self.env.horizon, self.gamma)

    def advantages(self, objective, trans, last_value, r, w, tail_length, cut=None, cut_value=None):
        stats = objective.stats(r, w)
        channels = objective.channel_rewards(trans.reward, stats)
        if tail_length is None:
            tails = jnp.zeros_like(channels)
        else:
            tails = tail_value(objective.channel_rewards(trans.tail_reward, stats), self.gamma, tail_length[..., None])
        adv, targets = gae(
            channels,
            trans.value,
            last_value,
            trans.terminated,
            trans.truncated,
            tails,
            self.gamma,
            self.config.gae_lambda,
            cut,
            cut_value,
        )
        return adv, targets, stats

    def iteration(self, state: RunnerState, level, update=None):
        """One segment from the rollout, then `update` (default `self.update`; the host path passes
        it jitted, the `lax.scan` path traces it into one program with the rollout)."""
        key, k_roll, k_update = jax.random.split(state.key, 3)
        segment, env_state = self.rollout.collect(
            state.env, state.policy_params, state.critic_params, k_roll, self.n_steps
        )
        new_state, metrics = (update or self.update)(state._replace(env=env_state, key=key), segment, level, k_update)
        return new_state._replace(env=env_state), metrics

    def update(self, state: RunnerState, segment: Segment, level, key):
        """Everything after the rollout, shared by both rollout paths: occupancy weights,
        objective statistics, channel rewards, GAE, the policy update.
        `state.key` is already the next iteration's; `key` drives this update."""
        trans = segment.transitions
        objective = self.objective(level, state.iteration)
        r, w, tail_length = self.weighted_sample(trans)
        adv, targets, stats = self.advantages(
            objective, trans, segment.last_value, r, w, tail_length, segment.cut, segment.cut_value
        )
        as_batch = lambda x: x.reshape((self.batch_size,) + x.shape[2:])  # noqa: E731
        batch = Batch(
            obs=as_batch(trans.obs),
            action=as_batch(trans.action),
            log_prob=as_batch(trans.log_prob),
            advantage=as_batch(objective.direction_advantage(adv, stats)),
            advantages=as_batch(adv),
            targets=as_batch(targets),
            weight=self.surrogate_weights(w),
        )
        pi, vf, opt_state, info = self.policy_update.update(
            state.opt_state,
            state.policy_params,
            state.critic_params,
            batch,
            key,
            line_search=lambda ratio, advantages: objective.surrogate(ratio, advantages, stats),
        )
        faults = fault_metrics(trans, info, (pi, vf))  # a non-finite number: this update is not taken
        pi, vf, opt_state = keep_if_faulty(
            faults, (state.policy_params, state.critic_params, state.opt_state), (pi, vf, opt_state)
        )
        new_state = RunnerState(pi, vf, opt_state, state.env, state.key, state.iteration + 1)
        return new_state, self.metrics(state, level, objective, trans, r, w, info) | faults

    def surrogate_weights(self, w):
        """The surrogates' per-step weights: None (a plain batch mean), or with "occupancy" each
        step's gamma^k occupancy weight, scaled to mean 1 over the batch's steps (docs/math.md §4.0)."""
        if self.config.surrogate_weights == "uniform":
            return None
        steps = w[: self.batch_size]  # the steps' weights (any tail pseudo-samples follow them)
        return steps / jnp.mean(steps)

    def metrics(self, state, level, objective, trans, r, w, info):
        """The batch's measures; "objective" (and "rcvar", "alpha") at this iteration's level, which a
        curriculum moves, and "target_objective" at the run's target level (docs/math.md §3.3)."""
        n_done = jnp.sum(trans.terminated | trans.truncated)
        target = None if self.curriculum_tau(level) is None else self.target_objective(level)
        return {
            "env_steps": (state.iteration + 1) * self.batch_size,
            **batch_measures(objective, r, w, target=target, metric_alpha=self.config.metric_alpha),
            "episode_return": jnp.where(n_done > 0, jnp.sum(trans.episode_return) / jnp.maximum(n_done, 1), jnp.nan),
            "kl": info["kl"],
            "policy_loss": info["policy_loss"],
            "value_loss": info["value_loss"],
            "entropy": info["entropy"],
        }

    def run(self, state, level, n_iterations: int):
        """n_iterations of `iteration` in one `lax.scan` (a compiled rollout only)."""
        return jax.lax.scan(lambda s, _: self.iteration(s, level), state, None, length=n_iterations)


def warm_start(state: RunnerState, init_params, n_runs: int | None = None) -> RunnerState:
    """`state` with its policy and critic parameters (and observation statistics, if
    given) replaced by `init_params`, broadcast to n_runs runs when n_runs is given."""
    policy_params, critic_params, obs_norm = init_params
    stack = (lambda x: jnp.broadcast_to(x, (n_runs,) + jnp.shape(x))) if n_runs is not None else (lambda x: x)  # noqa: E731
    state = state._replace(
        policy_params=jax.tree.map(stack, policy_params), critic_params=jax.tree.map(stack, critic_params)
    )
    return state._replace(env=obs_norm) if obs_norm is not None else state
