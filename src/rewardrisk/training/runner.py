"""Training runs: every (risk level, seed) of an algorithm, through one driver loop for both paths.

`train(config, levels, seeds)` trains the grid levels x seeds and returns `TrainedRuns`:
per-iteration metrics and final states, one per run, level-major. The loop runs in chunks
(progress bar, optional checkpoint between chunks, a safe point to stop at); what differs
between a JAX env (one vmapped program of `lax.scan` iterations over all runs) and a host env
(run by run) is its engine (`training.engines`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from rewardrisk import interrupts
from rewardrisk.errors import EnvError, RewardRiskError
from rewardrisk.rl import Algorithm
from rewardrisk.rl.trained import TrainedPolicy
from rewardrisk.training import checkpoint, faults
from rewardrisk.training.config import TrainConfig
from rewardrisk.training.engines import make_engine
from rewardrisk.training.progress import StepsProgress, chunk_length
from rewardrisk.training.trainer import RunnerState, Trainer


@dataclasses.dataclass
class TrainedRuns:
    """Runs trained on a grid of risk levels x seeds, level-major: run i trained at
    `run_levels[i]` with seed `run_seeds[i]` (level i // S, seed i % S of the grid), or a block
    of the grid's runs (`block`: their indices in the grid, in order)."""

    config: TrainConfig
    levels: np.ndarray  # [R] the grid's levels (a risk-neutral algorithm: one level, 0)
    seeds: np.ndarray  # [S] the grid's seeds
    metrics: dict[str, np.ndarray]  # each [runs, iterations]
    state: RunnerState  # leaves [runs, ...]
    wall_time: float
    block: np.ndarray | None = None  # the grid's runs trained, by index (None: all of them)

    def _grid_runs(self, per_run: np.ndarray) -> np.ndarray:
        return (per_run if self.block is None else per_run[self.block])[: self.n_runs]

    @property
    def run_levels(self) -> np.ndarray:
        """Each run's level [runs] (runs stopped before they started are not among them)."""
        return self._grid_runs(np.repeat(self.levels, len(self.seeds)))

    @property
    def run_seeds(self) -> np.ndarray:
        return self._grid_runs(np.tile(self.seeds, len(self.levels)))

    @property
    def n_runs(self) -> int:
        return int(next(iter(self.metrics.values())).shape[0])

    def grid_metrics(self) -> dict[str, np.ndarray]:
        """The metrics on the grid, each [levels, seeds, iterations] (of a whole grid's runs)."""
        if self.block is not None:
            raise RewardRiskError("a block of a grid's runs has no metrics on the grid")
        return {k: v.reshape(len(self.levels), len(self.seeds), -1) for k, v in self.metrics.items()}

    def policy_params(self, level_index: int, seed_index: int):
        i = level_index * len(self.seeds) + seed_index
        return jax.tree.map(lambda x: x[i], self.state.policy_params)

    def obs_norms(self):
        """Host envs with observation normalisation: the runs' statistics [runs, ...]; else None."""
        return self.state.env if self.config.normalize_obs else None

    def policies(self, trainer: Trainer) -> TrainedPolicy:
        """Every run's trained policy, stacked [runs, ...] (`rl.trained`)."""
        params = jax.tree.map(np.asarray, self.state.policy_params)
        return TrainedPolicy.of(trainer.env, trainer.policy, params, self.obs_norms())


def train(
    config: TrainConfig,
    levels: Sequence[float] | np.ndarray | None = None,
    seeds: Sequence[int] | np.ndarray = (0,),
    *,
    progress: bool = True,
    chunks: int = 20,
    checkpoint_dir: str | Path | None = None,
    on_chunk=None,
    algorithm: Algorithm | None = None,
    env=None,
    trainer: Trainer | None = None,
    init_params=None,
    on_resume=None,
    devices: int | None = None,
    block: Sequence[int] | np.ndarray | None = None,
) -> TrainedRuns:
    """Train `config.algo` at every risk level x seed: the one driver loop of both rollout paths.

    The runs train in groups (`training.engines`): on a JAX env one group, cut into one block per
    device, each block trained by the same compiled program at once (every run's numbers are those
    of the one-device program); on a host (gymnasium) env one group per run, each on its own vector
    of envs. Each group trains in `chunks` pieces; after each piece it checkpoints (if
    `checkpoint_dir`), reports progress, calls `on_chunk` and stops at an interrupt
    (`interrupts.check`), a safe point. A checkpoint of the same config and runs is resumed.

    Args:
      config: the runs' settings (`paper_config` gives the paper's).
      levels: the risk levels of the algorithm's parameter (None for a risk-neutral algorithm).
      seeds: the seeds; every level trains with each.
      progress: show a progress bar (stderr).
      chunks: pieces the training is cut into, for progress, checkpoints and interrupts.
      checkpoint_dir: where to checkpoint after each chunk and resume from (None: no checkpoints).
      on_chunk: `on_chunk(steps_done_per_run, steps_total_per_run, chunk_metrics)` after each chunk,
        `chunk_metrics` the chunk's metrics [group's runs, iterations]; when it returns False the
        training stops there, its last checkpoint kept (the result then holds the iterations done,
        and only the runs trained so far: a host env trains one run after another).
      algorithm: another algorithm than `config.algo` (e.g. `rl.custom_algorithm`).
      env: an env object (or a gymnasium env) instead of `config.env`'s.
      trainer: the runs' `Trainer`, built by the caller (`make_trainer`) when it needs it too.
      init_params: (policy params, critic params, observation statistics or None): every run
        starts from this trained agent instead of a fresh initialisation.
      on_resume: `on_resume(iterations_done, iterations_total)` when a checkpoint is resumed.
      devices: how many of the local devices to use (default all; `compute.devices`).
      block: train only these runs of the grid (their indices, level-major), e.g. one task's share
        of a group on a cluster: each computes what it computes in the whole grid's training.

    Returns:
      `TrainedRuns`: per-iteration metrics [runs, iterations] and the final states [runs, ...].
    """
    seed_grid = np.asarray(seeds, np.int64).reshape(-1)
    if seed_grid.size == 0:
        raise RewardRiskError("seeds must not be empty")
    if trainer is None:
        trainer, level_grid = make_trainer(config, levels, seed_grid, algorithm=algorithm, env=env)
    else:  # the caller's, whose `make_trainer` checked the levels
        risk = trainer.algorithm.risk_param
        if risk and (levels is None or np.size(levels) == 0):
            raise RewardRiskError(f"algorithm {trainer.algorithm.name} needs --{risk} (one or more values)")
        level_grid = np.asarray(levels, float).reshape(-1) if risk else np.zeros(1)
        if trainer.one_run != (level_grid.size * seed_grid.size == 1):  # its layout is a function of the count
            raise RewardRiskError(
                f"trainer: built for {'one run' if trainer.one_run else 'several runs'}, given "
                f"{level_grid.size * seed_grid.size}; make_trainer(config, levels, seeds) builds the one for them"
            )
    run_levels, run_seeds = np.repeat(level_grid, len(seed_grid)), np.tile(seed_grid, len(level_grid))
    chosen = None if block is None else grid_block(block, len(run_seeds))
    if chosen is not None:
        if not trainer.rollout.compiled:
            raise RewardRiskError("block: a host env's runs train one by one; give one run's level and seed")
        run_levels, run_seeds = run_levels[chosen], run_seeds[chosen]
    engine = make_engine(trainer, devices)
    total, batch = trainer.n_iterations, trainer.batch_size
    chunk = chunk_length(total, chunks)
    groups = engine.groups(len(run_seeds))
    states, metrics = [], []
    start = time.perf_counter()
    label = f"{trainer.algorithm.name} on {trainer.env.name}"
    with StepsProgress(progress, label, len(groups) * total * batch, len(groups[0])) as bar:
        for runs in groups:
            state, history, stopped = _train_group(
                engine,
                config,
                run_levels[runs],
                run_seeds[runs],
                chunk,
                bar,
                checkpoint_dir,
                on_chunk,
                init_params,
                on_resume,
            )
            states.append(state)
            metrics.append({k: np.concatenate([h[k] for h in history], axis=1) for k in history[0]})
            if stopped:
                break
    wall = time.perf_counter() - start
    joined = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    return TrainedRuns(config, level_grid, seed_grid, joined, engine.combine(states), wall, chosen)


def grid_block(block, n_runs: int) -> np.ndarray:
    """`block` checked: distinct indices of a grid's `n_runs` runs, in increasing order."""
    chosen = np.asarray(block, np.int64).reshape(-1)
    if chosen.size == 0 or chosen.min() < 0 or chosen.max() >= n_runs or np.any(np.diff(chosen) <= 0):
        raise RewardRiskError(f"block must be increasing run indices in [0, {n_runs}), got {chosen.tolist()}")
    return chosen


def make_trainer(
    config: TrainConfig, levels, seeds, *, algorithm: Algorithm | None = None, env=None
) -> tuple[Trainer, np.ndarray]:
    """The one `Trainer` of a grid of runs, and the grid's levels, checked once (a risk-neutral
    algorithm's: one level, 0). A training of one run gets the layout of a program of one run
    (`Trainer`'s `one_run`)."""
    n_seeds = int(np.size(seeds))
    if n_seeds == 0:
        raise RewardRiskError("seeds must not be empty")
    n_levels = 1 if levels is None else max(int(np.size(levels)), 1)
    trainer = Trainer(config, algorithm, env, one_run=n_levels * n_seeds == 1)
    return trainer, trainer.algorithm.check_levels(levels)


def _train_group(engine, config, levels, seeds, chunk, bar, checkpoint_dir, on_chunk, init_params, on_resume):
    """One group of runs from its start (or its checkpoint) to its end, or until `on_chunk` says stop
    -> (state, history of chunks, whether it was stopped)."""
    trainer = engine.trainer
    total, batch, name = trainer.n_iterations, trainer.batch_size, trainer.algorithm.name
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
        name, trainer.env.name, levels, seeds, bool(trainer.algorithm.risk_param), checkpoint_dir is not None, done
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
