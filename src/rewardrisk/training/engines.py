"""How a group of runs trains for a chunk of iterations, on each rollout path.

The driver loop (`runner.train`) is the same for both: it cuts the runs into
groups, initialises or resumes each group, and between chunks checkpoints, reports
progress and stops at an interrupt. An engine supplies what differs:

- `CompiledRuns` (a compiled rollout): every run in one group, trained by one
  vmapped program of `lax.scan` iterations, cut into one block per device.
- `HostRuns` (a host rollout): one group per run, each on its own vector of
  gymnasium envs; the update is compiled once for all of them (the risk level is
  a traced argument). A run checkpoints to `training-level<L>-seed<S>.npz`;
  resuming is exact in the learner's state, while the envs restart their episodes
  (a simulator's internal state is not saved), seeded from the run's seed and the
  iteration reached.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.compute import programs
from rewardrisk.compute.devices import MIN_WIDTH, join_runs, split_runs, training_devices
from rewardrisk.compute.programs import CachedProgram
from rewardrisk.errors import EnvError
from rewardrisk.training import checkpoint
from rewardrisk.training.faults import FAULT_CODE
from rewardrisk.training.trainer import RunnerState, Trainer, warm_start

Metrics = dict[str, np.ndarray]  # each [runs of the group, iterations]


class GroupTraining(Protocol):
    """A group of runs between its start and its end."""

    def run(self, n_iterations: int, advance: Callable[[int], None]) -> Metrics: ...

    def state(self) -> RunnerState: ...

    def close(self) -> None: ...


class Engine(Protocol):
    trainer: Trainer

    def groups(self, n_runs: int) -> list[np.ndarray]: ...

    def checkpoint_file(self, levels: np.ndarray, seeds: np.ndarray) -> str: ...

    def init(self, seeds: np.ndarray, *, compiled: bool = True) -> RunnerState: ...

    def warm_start(self, state: RunnerState, init_params, n_runs: int) -> RunnerState: ...

    def start(self, state: RunnerState, levels: np.ndarray, seeds: np.ndarray, done: int) -> GroupTraining: ...

    def combine(self, states: list[RunnerState]) -> RunnerState: ...


def program_key(trainer: Trainer) -> str | None:
    """What a trainer's programs are a function of, as plain data (`compute.programs.describe`): its
    config, its layout and its env object; None where it runs code given as an object (an
    algorithm, or an env of a user's class), whose programs are then never kept on disk."""
    if trainer.algorithm_given:
        return None
    return programs.key_of(trainer.config, trainer.one_run, trainer.env)


def run_groups(compiled: bool, n_runs: int) -> list[np.ndarray]:
    """Which of `n_runs` runs train together: on a compiled rollout all of them (one vmapped
    program), on a host rollout each alone (its own vector of envs). Sweeps cut their work so."""
    return [np.arange(n_runs)] if compiled else [np.array([i]) for i in range(n_runs)]


def make_engine(trainer: Trainer, devices: int | None = None) -> Engine:
    return CompiledRuns(trainer, devices) if trainer.rollout.compiled else HostRuns(trainer)


# --- the compiled path ---------------------------------------------------------------------------


class CompiledRuns:
    def __init__(self, trainer: Trainer, devices: int | None):
        self.trainer, self.devices = trainer, devices
        self._chunks: dict[tuple[int, bool], Callable] = {}
        self.program_key = program_key(trainer)
        self._init = CachedProgram(jax.vmap(trainer.init), self.program_key, "init")  # one per engine

    def groups(self, n_runs: int) -> list[np.ndarray]:
        return run_groups(True, n_runs)

    def checkpoint_file(self, levels, seeds) -> str:
        return checkpoint.TRAINING_FILE

    def init(self, seeds, *, compiled: bool = True) -> RunnerState:
        """Fresh states [runs, ...]; `compiled=False` builds the template a checkpoint restores into."""
        init = self._init if compiled else jax.vmap(self.trainer.init)
        return init(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds)))

    def warm_start(self, state, init_params, n_runs) -> RunnerState:
        return warm_start(state, init_params, n_runs)

    def start(self, state, levels, seeds, done) -> _CompiledGroup:
        return _CompiledGroup(self, state, np.asarray(levels, np.float32), len(seeds))

    def combine(self, states) -> RunnerState:
        (state,) = states
        return state

    def chunk_program(self, n_iterations: int, single: bool = False) -> Callable:
        """The program of `n_iterations` of a block of runs (`chunk_function`)."""
        if (n_iterations, single) not in self._chunks:
            trainer = self.trainer
            key = None if self.program_key is None else f"{self.program_key}|iterations={n_iterations}"
            name = "chunk-single" if single else "chunk"
            self._chunks[n_iterations, single] = CachedProgram(chunk_function(trainer, n_iterations, single), key, name)
        return self._chunks[n_iterations, single]


def chunk_function(trainer: Trainer, n_iterations: int, single: bool = False) -> Callable:
    """`n_iterations` of every run of a block (states and levels [runs, ...]), vmapped; with `single`
    (a training of one run), that run trained on its own. XLA:CPU does not fold away the transposes
    in a vmapped gradient's weight products, even over one run, and they cost a single run about
    8 % (docs/benchmarks.md section 6). Blocks of one from a training of several runs stay
    vmapped, so that every run's numbers are those of the one-device program."""
    many = jax.vmap(lambda s, lv: trainer.run(s, lv, n_iterations))

    def one(state, levels):
        run_state, level = jax.tree.map(lambda x: x[0], (state, levels))
        return jax.tree.map(lambda x: x[None], trainer.run(run_state, level, n_iterations))

    return one if single else many


class _CompiledGroup:
    """The runs cut into one block per device, each trained by the same program, all dispatched
    before any is awaited; every run's numbers are those of the one-device program."""

    def __init__(self, engine: CompiledRuns, state, levels: np.ndarray, n_runs: int):
        self.engine, self.n_runs = engine, n_runs
        placed = training_devices(n_runs, engine.devices)
        width = 1 if engine.trainer.one_run else MIN_WIDTH  # a block of one of several runs: beside a copy
        self.states = [jax.device_put(b, d) for b, d in zip(split_runs(state, len(placed), width), placed)]
        self.levels = [jax.device_put(b, d) for b, d in zip(split_runs(levels, len(placed), width), placed)]

    def run(self, n_iterations, advance) -> Metrics:
        # a training of one run runs alone; a block of one of several runs' stays vmapped, as in the whole
        program = self.engine.chunk_program(n_iterations, single=self.engine.trainer.one_run)
        states, metrics = zip(*[program(s, lv) for s, lv in zip(self.states, self.levels)])
        self.states = list(states)
        joined = join_runs(metrics, self.n_runs)
        advance(n_iterations)
        return joined

    def state(self) -> RunnerState:
        return jax.tree.map(jnp.asarray, join_runs(self.states, self.n_runs))

    def close(self) -> None:
        pass


# --- the host path -------------------------------------------------------------------------------


def run_checkpoint_file(level: float, seed: int) -> str:
    return f"training-level{float(level):g}-seed{int(seed)}.npz"


def env_seed(seed: int, iteration: int) -> int:
    """The envs' seed of a run started (or resumed) at `iteration`."""
    return int(np.random.SeedSequence([int(seed), int(iteration)]).generate_state(1)[0])


class HostRuns:
    def __init__(self, trainer: Trainer):
        self.trainer = trainer
        self.update = jax.jit(trainer.update)

    def groups(self, n_runs: int) -> list[np.ndarray]:
        return run_groups(False, n_runs)

    def checkpoint_file(self, levels, seeds) -> str:
        return run_checkpoint_file(levels[0], seeds[0])

    def init(self, seeds, *, compiled: bool = True) -> RunnerState:
        return self.trainer.init(jax.random.PRNGKey(int(seeds[0])))

    def warm_start(self, state, init_params, n_runs) -> RunnerState:
        return warm_start(state, init_params)

    def start(self, state, levels, seeds, done) -> _HostRun:
        return _HostRun(self, state, float(levels[0]), int(seeds[0]), done)

    def combine(self, states) -> RunnerState:
        return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *states)


class _HostRun:
    def __init__(self, engine: HostRuns, state: RunnerState, level: float, seed: int, done: int):
        self.trainer, self.update = engine.trainer, engine.update
        self.rollout = self.trainer.rollout
        self._state = state._replace(env=self.rollout.open(env_seed(seed, done), state.env))
        self.level = jnp.asarray(level, jnp.float32)

    def run(self, n_iterations, advance) -> Metrics:
        chunk: list[dict[str, Any]] = []
        for i in range(n_iterations):
            try:
                self._state, metrics = self.trainer.iteration(self._state, self.level, self.update)
            except EnvError as err:
                err.iteration = i
                raise
            chunk.append(jax.device_get(metrics))
            if chunk[-1][FAULT_CODE]:  # a non-finite number: the runner stops here
                break
            advance(1)
        return {k: np.stack([np.asarray(m[k]) for m in chunk])[None] for k in chunk[0]}

    def state(self) -> RunnerState:
        return self._state

    def close(self) -> None:
        self.rollout.close()
