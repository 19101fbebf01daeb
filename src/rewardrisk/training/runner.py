"""Training runs: every (risk level, seed) of an algorithm, through one driver loop for both paths.

`train(config, levels, seeds)` trains the grid levels x seeds and returns per-iteration
metrics [R, S, iterations]; `train_runs` takes any list of (level, seed) runs. The loop
runs in chunks (progress bar, optional checkpoint between chunks, a safe point to stop at);
what differs between a JAX env (one vmapped program of `lax.scan` iterations over all runs)
and a host env (run by run) is its engine (`training.engines`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from rewardrisk import interrupts
from rewardrisk.errors import EnvError, RewardRiskError, quiet_coherence
from rewardrisk.rl import Algorithm
from rewardrisk.training import checkpoint, faults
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
    levels: Sequence[float] | np.ndarray | None = None,
    seeds: Sequence[int] | np.ndarray = (0,),
    *,
    progress: bool = True,
    chunks: int = 20,
    checkpoint_dir: str | Path | None = None,
    algorithm: Algorithm | None = None,
    env=None,
    on_resume=None,
    devices: int | None = None,
) -> TrainResult:
    """Train `config.algo` at every risk level x seed: on a JAX env in one vmapped program spread
    over the devices, on a host env one run after another (`train_runs`).

    Args:
      config: the runs' settings (`paper_config` gives the paper's).
      levels: the risk levels of the algorithm's parameter (None for a risk-neutral algorithm).
      seeds: the seeds; every level trains with each.
      progress: show a progress bar (stderr).
      chunks: pieces the training is cut into, for progress, checkpoints and interrupts.
      checkpoint_dir: where to checkpoint after each chunk and resume from (None: no checkpoints).
      algorithm: another algorithm than `config.algo` (e.g. `rl.custom_algorithm`).
      env: an env object (or a gymnasium env) instead of `config.env`'s.
      on_resume: `on_resume(iterations_done, iterations_total)` when a checkpoint is resumed.
      devices: how many of the local devices to use (default all; `training.devices`).

    Returns:
      A `TrainResult`: per-iteration metrics [levels, seeds, iterations] and the final states.
    """
    trainer = Trainer(config, algorithm, env)
    with quiet_coherence():  # train_runs warns, once per level
        level_grid = trainer.algo.check_levels(levels)
    seed_grid = np.asarray(seeds, np.int64)
    if seed_grid.size == 0:
        raise RewardRiskError("seeds must not be empty")
    runs = train_runs(
        config,
        np.repeat(level_grid, len(seed_grid)),
        np.tile(seed_grid, len(level_grid)),
        progress=progress,
        chunks=chunks,
        checkpoint_dir=checkpoint_dir,
        algorithm=algorithm,
        env=trainer.env,  # built once
        on_resume=on_resume,
        devices=devices,
    )
    metrics = {k: v.reshape(len(level_grid), len(seed_grid), -1) for k, v in runs.metrics.items()}
    return TrainResult(config, level_grid, seed_grid, metrics, runs.state, runs.wall_time)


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
    run_levels: Sequence[float] | np.ndarray,
    run_seeds: Sequence[int] | np.ndarray,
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
    """Train any list of (level, seed) runs of one algorithm: the one driver loop of both rollout paths.

    The runs train in groups (`training.engines`): on a JAX env one group, cut into one block per
    device, each block trained by the same compiled program at once (every run's numbers are those
    of the one-device program); on a host (gymnasium) env one group per run, each on its own vector
    of envs. Each group trains in `chunks` pieces; after each piece it checkpoints (if
    `checkpoint_dir`), reports progress, calls `on_chunk` and stops at an interrupt
    (`interrupts.check`), a safe point. A checkpoint of the same config and runs is resumed.

    Args:
      config: the runs' settings.
      run_levels: run i's risk level (ignored by a risk-neutral algorithm).
      run_seeds: run i's seed.
      progress, chunks, checkpoint_dir, algorithm, env, on_resume, devices: as for `train`.
      on_chunk: `on_chunk(steps_done_per_run, steps_total_per_run, chunk_metrics)` after each chunk,
        `chunk_metrics` the chunk's metrics [group's runs, iterations]; when it returns False the
        training stops there, its last checkpoint kept (the result then holds the iterations done,
        and only the runs trained so far: a host env trains one run after another).
      init_params: (policy params, critic params, observation statistics or None): every run
        starts from this trained agent instead of a fresh initialisation.

    Returns:
      A `RunsResult`: metrics [n_runs, iterations] and the final states stacked [n_runs, ...].
    """
    seeds = np.asarray(run_seeds, np.int64)
    trainer = Trainer(config, algorithm, env, flat_optimizer=seeds.size == 1)  # one run: few, small arrays
    if seeds.size == 0:
        raise RewardRiskError("seeds must not be empty")
    if trainer.algo.risk_param:
        trainer.algo.check_levels(np.unique(np.asarray(run_levels, float)))
        levels = np.asarray(run_levels, float)
    else:
        levels = np.zeros(len(seeds))
    if len(levels) != len(seeds):
        raise RewardRiskError(f"{len(levels)} levels for {len(seeds)} seeds; give one level per run")
    engine = make_engine(trainer, devices)
    total, batch = trainer.n_iterations, trainer.batch_size
    chunk = chunk_length(total, chunks)
    groups = engine.groups(len(seeds))
    states, metrics = [], []
    start = time.perf_counter()
    label = f"{trainer.algo.name} on {trainer.env.name}"
    trained: list[int] = []
    with StepsProgress(progress, label, len(groups) * total * batch, len(groups[0])) as bar:
        for runs in groups:
            state, history, stopped = _train_group(
                engine, config, levels[runs], seeds[runs], chunk, bar, checkpoint_dir, on_chunk, init_params, on_resume
            )
            states.append(state)
            metrics.append({k: np.concatenate([h[k] for h in history], axis=1) for k in history[0]})
            trained.extend(runs)
            if stopped:
                break
    wall = time.perf_counter() - start
    joined = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    return RunsResult(config, levels[trained], seeds[trained], joined, engine.combine(states), wall)


def _train_group(engine, config, levels, seeds, chunk, bar, checkpoint_dir, on_chunk, init_params, on_resume):
    """One group of runs from its start (or its checkpoint) to its end, or until `on_chunk` says stop
    -> (state, history of chunks, whether it was stopped)."""
    trainer = engine.trainer
    total, batch, name = trainer.n_iterations, trainer.batch_size, trainer.algo.name
    file = engine.checkpoint_file(levels, seeds)
    state, done, history = None, 0, []
    if checkpoint_dir is not None:
        resumed = checkpoint.load_training(checkpoint_dir, config, levels, seeds, name, file)
        if resumed is not None:
            state, done, history = checkpoint.restore_state(engine.init(seeds, compiled=False), resumed)
            if on_resume is not None:
                on_resume(done, total)
    if state is None:
        state = engine.init(seeds)
        if init_params is not None:
            state = engine.warm_start(state, init_params, len(seeds))
    bar.advance(done * batch)
    if done >= total:
        return state, history, False
    run = faults.RunContext(
        name, trainer.env.name, levels, seeds, bool(trainer.algo.risk_param), checkpoint_dir is not None, done
    )
    try:
        group = engine.start(state, levels, seeds, done)
    except EnvError as err:
        raise faults.env_failure(err, run) from None
    try:
        while done < total:
            try:
                metrics = group.run(chunk, lambda n: bar.advance(n * batch))
            except EnvError as err:
                raise faults.env_failure(err, run) from None
            faults.check_chunk(metrics, run)  # before anything of the chunk is kept
            history.append(faults.drop_fault_keys(metrics))
            done += chunk
            run.done = done
            if checkpoint_dir is not None:
                checkpoint.save_training(
                    checkpoint_dir, config, levels, seeds, group.state(), done, history, name, file
                )
            if on_chunk is not None and on_chunk(done * batch, total * batch, history[-1]) is False:
                return group.state(), history, True
            interrupts.check()
        return group.state(), history, False
    finally:
        group.close()
