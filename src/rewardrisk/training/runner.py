"""Training many runs at once: every (risk level, seed) of an algorithm in one compiled program.

`train(config, levels, seeds)` vmaps `Trainer.init` and a `lax.scan` of
iterations over the flattened grid levels x seeds, runs it in chunks (progress
bar, optional checkpoint between chunks) and returns per-iteration metrics
[R, S, iterations]; `train_runs` takes any list of (level, seed) runs.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from rewardrisk.errors import RewardRiskError, quiet_coherence
from rewardrisk.rl import Algorithm
from rewardrisk.training import checkpoint
from rewardrisk.training.config import TrainConfig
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
    algorithm: Algorithm | None = None,
) -> TrainResult:
    """Train `config.algo` (or `algorithm`, e.g. a `custom_algorithm`) at every risk level x seed
    in one vmapped program."""
    trainer = Trainer(config, algorithm)
    with quiet_coherence():  # train_runs warns, once per level
        levels = trainer.algo.check_levels(levels)
    seeds = np.asarray(seeds, np.int64)
    if seeds.size == 0:
        raise RewardRiskError("seeds must not be empty")
    runs = train_runs(config, np.repeat(levels, len(seeds)), np.tile(seeds, len(levels)), progress=progress,
                      chunks=chunks, checkpoint_dir=checkpoint_dir, algorithm=algorithm)  # fmt: skip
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
    algorithm: Algorithm | None = None,
) -> RunsResult:
    """Train any list of (level, seed) runs of one algorithm in one vmapped program.

    Runs in `chunks` pieces; after each, saves a checkpoint (if `checkpoint_dir`)
    and calls `on_chunk(steps_done_per_run, steps_total_per_run)`. Resumes from
    a checkpoint of the same config and runs.
    """
    trainer = Trainer(config, algorithm)
    run_seeds = np.asarray(run_seeds, np.int64)
    if run_seeds.size == 0:
        raise RewardRiskError("seeds must not be empty")
    if trainer.algo.risk_param:
        trainer.algo.check_levels(np.unique(np.asarray(run_levels, float)))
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
        resumed = checkpoint.load_training(checkpoint_dir, config, run_levels, run_seeds, trainer.algo.name)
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
                checkpoint.save_training(checkpoint_dir, config, run_levels, run_seeds, state, done, history,
                                         trainer.algo.name)  # fmt: skip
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
        n = self.n_runs
        self._bar = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
            TextColumn("x{task.fields[runs]} runs"),
            TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
            console=Console(stderr=True),  # stdout is for results (`--json` prints one document there)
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
