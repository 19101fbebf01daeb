"""Training: one compiled program trains every (risk level, seed) of an algorithm.

Shape (PureJaxRL's `make_train`, split into named steps):
    trainer = Trainer(config)
    state = trainer.init(key)                      # one run
    state, metrics = trainer.iteration(state, level)
        rollout -> occupancy weights -> objective statistics -> channel rewards
        -> GAE (absorbing tail, horizon) -> PPO or TRPO update
`train(config, levels, seeds)` vmaps `init` and a `lax.scan` of iterations over
the flattened grid levels x seeds, runs it in chunks (progress bar, optional
checkpoint between chunks) and returns per-iteration metrics [R, S, iters].
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk import envs as envs_
from rewardrisk import measures as m
from rewardrisk.advantages import gae, tail_value
from rewardrisk.algos import Algorithm, get_algorithm
from rewardrisk.algos.ppo import Batch, PPOConfig, make_optimizer, ppo_update
from rewardrisk.algos.trpo import TRPOConfig, fit_critic, make_critic_optimizer, trpo_policy_step
from rewardrisk.envs import Box
from rewardrisk.errors import RewardRiskError, check_alpha, check_gamma, check_lam, check_nonnegative, quiet_coherence
from rewardrisk.occupancy import occupancy_weights
from rewardrisk.policies import CategoricalPolicy, GaussianPolicy, init_critic
from rewardrisk.rollout import EnvCarry, reset_envs, rollout


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: str
    algo: str
    total_steps: int = 100_000
    batch_size: int = 1000
    n_envs: int | None = None  # default: batch / horizon (whole episodes per batch) when it divides
    gamma: float | None = None  # default: the env's
    gae_lambda: float = 0.95
    log_std_init: float = 0.0
    trainable_std: bool = True
    mean_bias: float = 0.0
    ppo: PPOConfig = PPOConfig()
    trpo: TRPOConfig = TRPOConfig()
    offset: bool = True  # RCVaR: R~ = rho - (r - rho)_- / alpha (False: without rho)
    curriculum_tau: float | None = None  # RCVaR alpha curriculum (SPEC 3)
    metric_alpha: float = 0.1  # RCVaR reported in the metrics of non-RCVaR algorithms
    env_kwargs: dict = dataclasses.field(default_factory=dict)  # keyword arguments of envs.make

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        data = dict(data)
        data["ppo"] = PPOConfig(**data.get("ppo", {}))
        data["trpo"] = TRPOConfig(**data.get("trpo", {}))
        return cls(**data)


# SPEC 6: the paper's hyper-parameters and budgets per environment.
PAPER = {
    "bandit": dict(total_steps=500_000, batch_size=400, log_std_init=-2.0, trainable_std=False, mean_bias=0.8,
                   max_kl=0.01, trpo_ent=0.0, vf_iters=10, ppo_ent=0.0),
    "noisy-point-reacher": dict(total_steps=2_000_000, batch_size=2000, gamma=0.9, log_std_init=-2.0,
                                trainable_std=False, max_kl=0.005, trpo_ent=0.0, vf_iters=10, ppo_ent=0.0),
    "point-reacher": dict(total_steps=2_000_000, batch_size=2000, gamma=0.9, log_std_init=-2.0,
                          trainable_std=False, max_kl=0.005, trpo_ent=0.0, vf_iters=10, ppo_ent=0.0),
    "bridge": dict(total_steps=300_000, batch_size=1000, gamma=0.86, max_kl=0.005, trpo_ent=0.01, vf_iters=10,
                   ppo_ent=0.01, curriculum_tau=4.0),
    "garden": dict(total_steps=400_000, batch_size=1000, gamma=0.92, max_kl=0.005, trpo_ent=0.01, vf_iters=10,
                   ppo_ent=0.01, curriculum_tau=16.0),
}  # fmt: skip

PAPER_LEVELS = {
    "bandit": {"lam": [0.0, 0.58, 0.73, 1.2, 10.0], "alpha": [0.9999, 0.75, 0.62, 0.44, 0.1],
               "beta": [0.0, 0.25, 0.6, 2.0, 10.0]},
    "noisy-point-reacher": {"lam": [0.0, 0.2, 0.26, 0.45, 1.5], "alpha": [0.9999, 0.95, 0.88, 0.78, 0.2],
                            "beta": [0.0, 0.1, 0.2, 0.8, 2.0]},
    # grid-worlds: one level each (issue 6); beta is ours (SPEC 6 gives none): inside the safe policy's range
    "bridge": {"lam": [0.5], "alpha": [0.6], "beta": [1.0]},
    "garden": {"lam": [0.55], "alpha": [0.6], "beta": [1.0]},
}  # fmt: skip


def paper_config(env: str, algo: str, **overrides) -> TrainConfig:
    """TrainConfig with SPEC 6's settings for `env`, then `overrides`."""
    env = envs_.ALIASES.get(env, env)
    p = dict(PAPER.get(env, {}))
    ppo = PPOConfig(ent_coef=p.pop("ppo_ent", 0.0))
    trpo = TRPOConfig(max_kl=p.pop("max_kl", 0.01), ent_coef=p.pop("trpo_ent", 0.0), vf_iters=p.pop("vf_iters", 10))
    return TrainConfig(env=env, algo=algo, ppo=ppo, trpo=trpo, **p).replace(**overrides)


class RunnerState(NamedTuple):
    policy_params: Any
    critic_params: Any
    opt_state: Any  # PPO: Adam over policy and critic; TRPO: the critic's Adam
    env: EnvCarry
    key: jax.Array
    iteration: jax.Array


def make_policy(env, config: TrainConfig):
    if isinstance(env.action_space, Box):
        return GaussianPolicy(env.action_space.shape[0], config.log_std_init, config.trainable_std, config.mean_bias)
    return CategoricalPolicy(env.action_space.n)


class Trainer:
    """The pure functions of one training run; see the module docstring."""

    def __init__(self, config: TrainConfig):
        validate_config(config)
        self.config = config
        self.env = envs_.make(config.env, **config.env_kwargs)
        self.algo: Algorithm = get_algorithm(config.algo)
        self.policy = make_policy(self.env, config)
        self.gamma = self.env.gamma if config.gamma is None else config.gamma
        self.n_envs = config.n_envs or default_n_envs(config.batch_size, self.env.horizon)
        self.n_steps = config.batch_size // self.n_envs
        self.batch_size = self.n_steps * self.n_envs
        self.n_iterations = max(config.total_steps // self.batch_size, 1)
        if self.algo.optimiser == "ppo":
            self.optimizer = make_optimizer(config.ppo, self.n_iterations, self.batch_size)
        else:
            self.optimizer = make_critic_optimizer(config.trpo)

    def init(self, key) -> RunnerState:
        k_pi, k_v, k_env, key = jax.random.split(key, 4)
        pi = self.policy.init(k_pi, self.env.observation_size)
        vf = init_critic(k_v, self.env.observation_size, self.algo.n_channels)
        opt_state = self.optimizer.init({"policy": pi, "critic": vf} if self.algo.optimiser == "ppo" else vf)
        carry = reset_envs(self.env, k_env, self.n_envs)
        return RunnerState(pi, vf, opt_state, carry, key, jnp.zeros((), jnp.int32))

    def objective(self, level, iteration):
        return self.algo.make_objective(level, iteration, self.config.curriculum_tau, self.config.offset)

    def weighted_sample(self, trans):
        """The batch's rewards and occupancy weights, absorbing tails included (SPEC 1).

        With absorbing termination, each step that terminated its episode at time k
        is followed by T - k - 1 unsimulated tail steps paying `trans.tail_reward`:
        one pseudo-sample per step (weight 0 unless it terminated) after the steps.
        """
        r, k = trans.reward.reshape(-1), trans.time.reshape(-1)
        if not self.env.absorbing_termination:
            return r, occupancy_weights(k, self.gamma), None
        tail_length = jnp.where(trans.terminated, self.env.horizon - trans.time - 1, 0)
        w = occupancy_weights(k, self.gamma, absorbing_tail=tail_length.reshape(-1))
        return jnp.concatenate([r, trans.tail_reward.reshape(-1)]), w, tail_length

    def advantages(self, objective, trans, last_value, r, w, tail_length):
        stats = objective.stats(r, w)
        channels = self.algo.channel_rewards(objective, trans.reward, stats)
        if tail_length is None:
            tails = jnp.zeros_like(channels)
        else:
            tail_rewards = self.algo.channel_rewards(objective, trans.tail_reward, stats)
            tails = tail_value(tail_rewards, self.gamma, tail_length[..., None])
        adv, targets = gae(channels, trans.value, last_value, trans.terminated, trans.truncated, tails,
                           self.gamma, self.config.gae_lambda)
        return adv, targets, stats

    def iteration(self, state: RunnerState, level):
        key, k_roll, k_update = jax.random.split(state.key, 3)
        objective = self.objective(level, state.iteration)
        trans, env_carry, last_value = rollout(self.env, self.policy, state.policy_params, state.critic_params,
                                               state.env, k_roll, self.n_steps, self.gamma)
        r, w, tail_length = self.weighted_sample(trans)
        adv, targets, stats = self.advantages(objective, trans, last_value, r, w, tail_length)
        flat = lambda x: x.reshape((self.batch_size,) + x.shape[2:])  # noqa: E731
        batch = Batch(obs=flat(trans.obs), action=flat(trans.action), log_prob=flat(trans.log_prob),
                      advantage=flat(self.algo.direction_advantage(objective, adv, stats)),
                      advantages=flat(adv), targets=flat(targets))
        if self.algo.optimiser == "ppo":
            params = {"policy": state.policy_params, "critic": state.critic_params}
            params, opt_state, info = ppo_update(params, state.opt_state, self.optimizer, self.policy, batch,
                                                 k_update, self.config.ppo)
            pi, vf = params["policy"], params["critic"]
        else:
            k_vf, _ = jax.random.split(k_update)
            pi, info = trpo_policy_step(self.policy, state.policy_params, batch, self.config.trpo,
                                        lambda ratio, a: self.algo.surrogate(objective, ratio, a))
            vf, opt_state, value_loss = fit_critic(state.critic_params, state.opt_state, self.optimizer, batch.obs,
                                                   batch.targets, k_vf, self.config.trpo)
            info = {**info, "value_loss": value_loss}
        new_state = RunnerState(pi, vf, opt_state, env_carry, key, state.iteration + 1)
        return new_state, self.metrics(state, objective, trans, r, w, info)

    def metrics(self, state, objective, trans, r, w, info):
        alpha = getattr(objective, "alpha", self.config.metric_alpha)
        n_done = jnp.sum(trans.terminated | trans.truncated)
        return {
            "env_steps": (state.iteration + 1) * self.batch_size,
            "J": m.expected_reward(r, w),
            "rmad": m.rmad(r, w),
            "volatility": m.volatility(r, w),
            "rcvar": m.rcvar(r, w, alpha),
            "alpha": jnp.asarray(alpha, jnp.float32),
            "objective": objective.value(r, w),
            "episode_return": jnp.where(n_done > 0, jnp.sum(trans.episode_return) / jnp.maximum(n_done, 1), jnp.nan),
            "kl": info["kl"],
            "policy_loss": info["policy_loss"],
            "value_loss": info["value_loss"],
            "entropy": info["entropy"],
        }

    def run(self, state, level, n_iterations: int):
        return jax.lax.scan(lambda s, _: self.iteration(s, level), state, None, length=n_iterations)


def default_n_envs(batch_size: int, horizon: int) -> int:
    if horizon <= batch_size and batch_size % horizon == 0:
        return batch_size // horizon
    return math.gcd(batch_size, 16) or 1


# Below: validation and the driving loop (files, progress), outside the mutation run (docs/mutation.md).
# pragma: no mutate block
def validate_config(config: TrainConfig) -> None:
    envs_.make(config.env, **config.env_kwargs)
    get_algorithm(config.algo)
    for name in ("total_steps", "batch_size"):
        if getattr(config, name) < 1:
            raise RewardRiskError(f"{name} must be >= 1, got {getattr(config, name)}")
    if config.n_envs is not None and not 1 <= config.n_envs <= config.batch_size:
        raise RewardRiskError(f"n_envs must lie in [1, batch_size={config.batch_size}], got {config.n_envs}")
    if config.gamma is not None:
        check_gamma(config.gamma)
    if config.curriculum_tau is not None and config.curriculum_tau <= 0:
        raise RewardRiskError(f"curriculum_tau must be > 0, got {config.curriculum_tau}")
    check_alpha(config.metric_alpha, "metric_alpha")


def check_levels(algo: Algorithm, levels) -> np.ndarray:
    """The risk levels an algorithm is run at; refuse what it does not take."""
    if algo.risk_param is None:
        if levels is not None and len(levels) > 0:
            raise RewardRiskError(f"algorithm {algo.name} is risk-neutral and takes no risk parameter")
        return np.zeros(1)
    if levels is None or len(levels) == 0:
        raise RewardRiskError(f"algorithm {algo.name} needs --{algo.risk_param} (one or more values)")
    levels = np.asarray(levels, float)
    {"lam": check_lam, "alpha": check_alpha, "beta": lambda b: check_nonnegative(b, "beta")}[algo.risk_param](levels)
    return levels


@dataclasses.dataclass
class TrainResult:
    config: TrainConfig
    levels: np.ndarray  # [R]
    seeds: np.ndarray  # [S]
    metrics: dict[str, np.ndarray]  # each [R, S, iterations]
    state: RunnerState  # leaves [R * S, ...]
    wall_time: float

    def policy_params(self, level_index: int, seed_index: int):
        i = level_index * len(self.seeds) + seed_index
        return jax.tree.map(lambda x: x[i], self.state.policy_params)


def _chunk_length(n_iterations: int, target_chunks: int) -> int:
    """The largest divisor of n_iterations not above n_iterations / target_chunks (one compile)."""
    want = max(n_iterations // max(target_chunks, 1), 1)
    return max(d for d in range(1, want + 1) if n_iterations % d == 0)


def train(
    config: TrainConfig,
    levels: Sequence[float] | None = None,
    seeds: Sequence[int] = (0,),
    *,
    progress: bool = True,
    chunks: int = 20,
    checkpoint_dir: str | Path | None = None,
) -> TrainResult:
    """Train `config.algo` at every risk level x seed in one vmapped program."""
    trainer = Trainer(config)
    with quiet_coherence():  # train_runs warns, once per level
        levels = check_levels(trainer.algo, levels)
    seeds = np.asarray(seeds, np.int64)
    if seeds.size == 0:
        raise RewardRiskError("seeds must not be empty")
    runs = train_runs(config, np.repeat(levels, len(seeds)), np.tile(seeds, len(levels)), progress=progress,
                      chunks=chunks, checkpoint_dir=checkpoint_dir)  # fmt: skip
    metrics = {k: v.reshape(len(levels), len(seeds), -1) for k, v in runs.metrics.items()}
    return TrainResult(config, levels, seeds, metrics, runs.state, runs.wall_time)


@dataclasses.dataclass
class RunsResult:
    """`train_runs`' answer: run i trained at level run_levels[i] with seed run_seeds[i]."""

    config: TrainConfig
    run_levels: np.ndarray  # [n]
    run_seeds: np.ndarray  # [n]
    metrics: dict[str, np.ndarray]  # each [n, iterations]
    state: RunnerState  # leaves [n, ...]
    wall_time: float


def train_runs(
    config: TrainConfig,
    run_levels: Sequence[float],
    run_seeds: Sequence[int],
    *,
    progress: bool = True,
    chunks: int = 20,
    checkpoint_dir: str | Path | None = None,
    on_chunk=None,
) -> RunsResult:
    """Train any list of (level, seed) runs of one algorithm in one vmapped program.

    Runs in `chunks` pieces; after each, saves a checkpoint (if `checkpoint_dir`)
    and calls `on_chunk(steps_done_per_run, steps_total_per_run)`. Resumes from
    a checkpoint of the same config and runs.
    """
    from rewardrisk import checkpoint

    trainer = Trainer(config)
    run_seeds = np.asarray(run_seeds, np.int64)
    if run_seeds.size == 0:
        raise RewardRiskError("seeds must not be empty")
    if trainer.algo.risk_param:
        check_levels(trainer.algo, np.unique(np.asarray(run_levels, float)))
        run_levels = np.asarray(run_levels, float)
    else:
        run_levels = np.zeros(len(run_seeds))
    if len(run_levels) != len(run_seeds):
        raise RewardRiskError(f"{len(run_levels)} levels for {len(run_seeds)} seeds; give one level per run")
    levels_arr = jnp.asarray(run_levels, jnp.float32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(run_seeds))
    n_runs, total = len(run_seeds), trainer.n_iterations
    chunk = _chunk_length(total, chunks)
    run_chunk = jax.jit(jax.vmap(lambda s, lv: trainer.run(s, lv, chunk)))

    state, done, history = None, 0, []
    if checkpoint_dir is not None:
        resumed = checkpoint.load_training(checkpoint_dir, config, run_levels, run_seeds)
        if resumed is not None:
            template = jax.vmap(trainer.init)(keys)
            state, done, history = checkpoint.restore_state(template, resumed)
    if state is None:
        state = jax.jit(jax.vmap(trainer.init))(keys)

    start = time.perf_counter()
    with _progress(progress, f"{config.algo} on {config.env}", total * trainer.batch_size, n_runs) as bar:
        bar.advance(done * trainer.batch_size)
        while done < total:
            state, metrics = run_chunk(state, levels_arr)
            history.append(jax.tree.map(np.asarray, metrics))
            done += chunk
            bar.advance(chunk * trainer.batch_size)
            if checkpoint_dir is not None:
                checkpoint.save_training(checkpoint_dir, config, run_levels, run_seeds, state, done, history)
            if on_chunk is not None:
                on_chunk(done * trainer.batch_size, total * trainer.batch_size)
    wall = time.perf_counter() - start
    metrics = {k: np.concatenate([h[k] for h in history], axis=1) for k in history[0]}
    return RunsResult(config, np.asarray(run_levels, float), run_seeds, metrics, state, wall)


class _progress:
    """A rich bar of env steps per run, with aggregate env-steps/s over all runs."""

    def __init__(self, enabled, label, total_steps, n_runs):
        self.enabled, self.label, self.total, self.n_runs = enabled, label, total_steps, n_runs

    def __enter__(self):
        if not self.enabled:
            return self
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        n = self.n_runs
        self._bar = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
            TextColumn("x{task.fields[runs]} runs"),
            TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        )  # fmt: skip
        self._bar.start()
        self._task = self._bar.add_task(self.label, total=self.total, runs=n, rate="")
        self._t0 = time.perf_counter()
        return self

    def advance(self, steps):
        if not self.enabled or steps == 0:
            return
        self._bar.advance(self._task, steps)
        task = self._bar.tasks[0]
        elapsed = time.perf_counter() - self._t0
        rate = task.completed * self.n_runs / max(elapsed, 1e-9)
        self._bar.update(self._task, rate=f"{rate:,.0f} env-steps/s")

    def __exit__(self, *exc):
        if self.enabled:
            self._bar.stop()
        return False
