"""Training many runs at once: every (risk level, seed) of an algorithm in one compiled program.

`train(config, levels, seeds)` vmaps `Trainer.init` and a `lax.scan` of
iterations over the flattened grid levels x seeds, runs it in chunks (progress
bar, optional checkpoint between chunks) and returns per-iteration metrics
[R, S, iterations]; `train_runs` takes any list of (level, seed) runs.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from rewardrisk import interrupts
from rewardrisk.errors import RewardRiskError, quiet_coherence
from rewardrisk.rl import Algorithm
from rewardrisk.training import checkpoint
from rewardrisk.training.config import TrainConfig
from rewardrisk.training.engines import make_engine
from rewardrisk.training.progress import StepsProgress, chunk_length
from rewardrisk.training.trainer import RunnerState, Trainer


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

    def obs_norms(self):
        """Host envs with observation normalisation: the runs' statistics [R * S, ...]; else None."""
        return self.state.env if self.config.normalize_obs else None


def train(
    config: TrainConfig,
    levels: Sequence[float] | None = None,
    seeds: Sequence[int] = (0,),
    *,
    progress: bool = True,
    chunks: int = 20,
    checkpoint_dir: str | Path | None = None,
    algorithm: Algorithm | None = None,
    env=None,
    on_resume=None,
    devices: int | None = None,
) -> TrainResult:
    """Train `config.algo` (or `algorithm`, e.g. a `custom_algorithm`) at every risk level x seed
    in one vmapped program (JAX envs; on a host env, one run after another), spread over
    `devices` of the local devices (default all; `training.devices`)."""
    trainer = Trainer(config, algorithm, env)
    with quiet_coherence():  # train_runs warns, once per level
        levels = trainer.algo.check_levels(levels)
    seeds = np.asarray(seeds, np.int64)
    if seeds.size == 0:
        raise RewardRiskError("seeds must not be empty")
    runs = train_runs(
        config,
        np.repeat(levels, len(seeds)),
        np.tile(seeds, len(levels)),
        progress=progress,
        chunks=chunks,
        checkpoint_dir=checkpoint_dir,
        algorithm=algorithm,
        env=env,
        on_resume=on_resume,
        devices=devices,
    )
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

    def obs_norms(self):
        """Host envs with observation normalisation: the runs' statistics [n, ...]; else None."""
        return self.state.env if self.config.normalize_obs else None


def train_runs(
    config: TrainConfig,
    run_levels: Sequence[float],
    run_seeds: Sequence[int],
    *,
    progress: bool = True,
    chunks: int = 20,
    checkpoint_dir: str | Path | None = None,
    on_chunk=None,
    algorithm: Algorithm | None = None,
    env=None,
    init_params=None,
    on_resume=None,
    devices: int | None = None,
) -> RunsResult:
    """Train any list of (level, seed) runs of one algorithm in one vmapped program.

    Runs in `chunks` pieces; after each, saves a checkpoint (if `checkpoint_dir`)
    and calls `on_chunk(steps_done_per_run, steps_total_per_run)`. Resumes from
    a checkpoint of the same config and runs. `env` (a functional or host env)
    stands in for `config.env`, e.g. a user's own gymnasium env. `init_params`
    (policy params, critic params, observation statistics or None) warm-starts
    every run from one trained agent instead of a fresh initialisation.
    `on_resume(iterations_done, iterations_total)` is called when a checkpoint is resumed.
    After each chunk's checkpoint is a safe point to stop at (`interrupts.check`).
    One loop for both rollout paths (`training.engines`): on a JAX env the runs are cut into
    one block per device (`devices` of the local ones, default all), each block trained by the
    same compiled program at once, every run's numbers those of the one-device program; on a
    host (gymnasium) env the runs train one after another, each on its own vector of envs.
    """
    run_seeds = np.asarray(run_seeds, np.int64)
    trainer = Trainer(config, algorithm, env, flat_optimizer=run_seeds.size == 1)  # one run: few, small arrays
    if run_seeds.size == 0:
        raise RewardRiskError("seeds must not be empty")
    if trainer.algo.risk_param:
        trainer.algo.check_levels(np.unique(np.asarray(run_levels, float)))
        run_levels = np.asarray(run_levels, float)
    else:
        run_levels = np.zeros(len(run_seeds))
    if len(run_levels) != len(run_seeds):
        raise RewardRiskError(f"{len(run_levels)} levels for {len(run_seeds)} seeds; give one level per run")
    engine = make_engine(trainer, devices)
    total, batch = trainer.n_iterations, trainer.batch_size
    chunk = chunk_length(total, chunks)
    groups = engine.groups(len(run_seeds))
    states, metrics = [], []
    start = time.perf_counter()
    label = f"{trainer.algo.name} on {trainer.env.name}"
    with StepsProgress(progress, label, len(groups) * total * batch, len(groups[0])) as bar:
        for runs in groups:
            levels, seeds = run_levels[runs], run_seeds[runs]
            file = engine.checkpoint_file(levels, seeds)
            state, done, history = None, 0, []
            if checkpoint_dir is not None:
                resumed = checkpoint.load_training(checkpoint_dir, config, levels, seeds, trainer.algo.name, file)
                if resumed is not None:
                    state, done, history = checkpoint.restore_state(engine.init(seeds, compiled=False), resumed)
                    if on_resume is not None:
                        on_resume(done, total)
            if state is None:
                state = engine.init(seeds)
                if init_params is not None:
                    state = engine.warm_start(state, init_params, len(seeds))
            bar.advance(done * batch)
            if done < total:
                group = engine.start(state, levels, seeds, done)
                try:
                    while done < total:
                        history.append(group.run(chunk, lambda n: bar.advance(n * batch)))
                        done += chunk
                        if checkpoint_dir is not None:
                            checkpoint.save_training(
                                checkpoint_dir,
                                config,
                                levels,
                                seeds,
                                group.state(),
                                done,
                                history,
                                trainer.algo.name,
                                file,
                            )
                        if on_chunk is not None:
                            on_chunk(done * batch, total * batch)
                        interrupts.check()
                    state = group.state()
                finally:
                    group.close()
            states.append(state)
            metrics.append({k: np.concatenate([h[k] for h in history], axis=1) for k in history[0]})
    wall = time.perf_counter() - start
    joined = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    return RunsResult(config, np.asarray(run_levels, float), run_seeds, joined, engine.combine(states), wall)
