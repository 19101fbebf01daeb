"""Sweeps: every (algorithm, risk level, seed) of an experiment config, into a
results store (`experiments.store`) that loses nothing.

Each algorithm's runs (its levels x seeds) are one *group*, trained as one
vmapped program (`training.train`, through `experiments.runs.train_group`); groups can run in parallel processes
(`jobs`). On a host (gymnasium) env each run is its own unit of work instead,
and `jobs` processes train that many runs at once, each on its own envs.
Started again, a sweep keeps finished runs, resumes an unfinished
group from its checkpoint, and refuses a directory that holds another sweep
unless `force` (which starts afresh).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_
import signal
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import pandas as pd
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from rewardrisk import envs, interrupts
from rewardrisk.compute.devices import available_cores, use_cpu_devices
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation.optimum import family_measures, has_optimum
from rewardrisk.experiments.config import ExperimentConfig
from rewardrisk.experiments.ray_backend import RayOptions, run_on_ray, session, task_resources
from rewardrisk.experiments.store import ResultsStore, group_runs
from rewardrisk.experiments.units import (
    RUN_FAILURES,
    mark_unit_failed,
    pending_runs,
    store_unit,
    train_unit,
    unit_runs,
    write_optimum,
)
from rewardrisk.io import DirectoryLock, ensure_writable, remove_stale_temporaries
from rewardrisk.rl import rollout_type
from rewardrisk.training.engines import run_groups


def write_family(store: ResultsStore, config: ExperimentConfig) -> None:
    """The fixed policies' measures, and the closed-form curves where the env has them (each once)."""
    if has_optimum(store.env) and store.family() is None:
        ev = config.evaluation
        store.write_json("optimum/family.json", family_measures(store.env, ev.alphas, n_episodes=ev.optimum_episodes))
    if store.env.has_closed_form:
        store.exact_curves()


def run_group(
    root,
    config: ExperimentConfig,
    algo: str,
    report=None,
    progress: bool = False,
    run_index: int | None = None,
    echo=print,
    fail_fast: bool = False,
) -> dict:
    """Train, evaluate and store every unfinished run of one algorithm (resuming its checkpoint;
    a damaged checkpoint is set aside and the group trained afresh), or only its run number
    `run_index` (a host env's unit of work). Runs whose env fails (or meets a non-finite number) are
    marked failed with the message, unless `fail_fast`, which raises it."""
    store = ResultsStore(root)
    group, runs = unit_runs(config, algo, run_index)
    pending = pending_runs(store, config, algo, run_index)
    started = time.perf_counter()
    if pending:
        try:
            result = train_unit(
                config,
                algo,
                run_index,
                pending,
                checkpoint_dir=store.group_dir(algo),
                report=report,
                progress=progress,
                echo=echo,
            )
        except RUN_FAILURES as err:
            if fail_fast:
                raise
            mark_unit_failed(store, config, algo, run_index, pending, str(err))
            echo(f"failed: {err}")
            return {"algo": algo, "trained": 0, "failed": len(pending), "kept": len(runs) - len(pending)}
        store_unit(store, config, result)
    if report:
        report(algo, 1, 1, len(runs), phase="optimum")
    write_optimum(store, config, group)
    if report:
        report(algo, 1, 1, len(runs), phase="done")
    return {
        "algo": algo,
        "trained": len(pending),
        "kept": len(runs) - len(pending),
        "seconds": time.perf_counter() - started,
    }


BACKENDS = ("local", "ray")


def sweep(
    config: ExperimentConfig,
    out_dir,
    *,
    jobs: int = 1,
    force: bool = False,
    progress: bool = True,
    echo=print,
    backend: str = "local",
    address: str | None = None,
    max_parallel: int | None = None,
    fail_fast: bool = False,
    ray: RayOptions | None = None,
) -> pd.DataFrame:
    """Run (or resume) every run of `config` into `out_dir`; returns the index.

    The directory is checked for writing and locked (another sweep or train on it is
    refused) before any work; temporary files an interrupted sweep left are removed and
    finished runs with a damaged file are redone. After each chunk and each run is a safe
    point to stop at on SIGINT / SIGTERM (`interrupts`). `backend="ray"` runs the units as
    Ray tasks (`experiments.ray_backend`: `ray`'s options, or just `address` and `max_parallel`);
    the store is the same.
    A run whose env raises (or meets a non-finite number) is marked failed in the index with its
    message while the others go on, and the sweep then ends with a `RewardRiskError` saying how many
    failed (the same command trains them again); `fail_fast` stops at the first instead."""
    if jobs < 1:
        raise RewardRiskError(f"--jobs must be >= 1, got {jobs}")
    if backend not in BACKENDS:
        raise RewardRiskError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        options = ray or RayOptions(address=address, max_parallel=max_parallel)
        options.check()  # bad settings: one line, before Ray starts or any file is touched
        with session(options.address) as ray_module:  # Ray missing or unreachable: the same
            task_resources(ray_module, options.devices_per_task)
            return _sweep(config, out_dir, jobs, force, progress, echo, backend, options, fail_fast)
    if address is not None or max_parallel is not None or ray is not None:
        raise RewardRiskError("--address, --max-parallel and the other Ray options apply to --backend ray")
    return _sweep(config, out_dir, jobs, force, progress, echo, backend, None, fail_fast)


def _sweep(config, out_dir, jobs, force, progress, echo, backend, options, fail_fast) -> pd.DataFrame:
    ensure_writable(out_dir)
    with DirectoryLock(out_dir):
        store = ResultsStore(out_dir)
        store.open(config, force=force)
        remove_stale_temporaries(store.root)
        for run, why in store.damaged_runs().items():
            echo(f"redoing {run.id}: {why}")
            store.discard(run)
        all_runs = [r for g in config.algorithms for r in group_runs(g, config.seeds)]
        finished = sum(store.is_done(r) for r in all_runs)
        if finished:
            echo(f"resuming {out_dir}: {finished} of {len(all_runs)} runs finished and kept")
        write_family(store, config)
        store.write_index()
        algos = [g.algo for g in config.algorithms]
        units = work_units(config, store)
        with _GroupProgress(progress, config, algos) as bar:
            if backend == "ray":
                run_on_ray(
                    store,
                    config,
                    units,
                    options=options,
                    bar=bar,
                    echo=echo,
                    fail_fast=fail_fast,
                )
                for group in config.algorithms:  # units with nothing left to train still get their optimum
                    write_optimum(store, config, group)
            elif jobs == 1 or len(units) <= 1:
                for algo, run_index in units:
                    run_group(
                        store.root, config, algo, report=bar.update, run_index=run_index, echo=echo, fail_fast=fail_fast
                    )
                    store.write_index()
                    interrupts.check()
            else:
                _run_parallel(store, config, units, jobs, bar, echo, fail_fast)
        index = store.write_index()
    failed = index[index.status == "failed"]
    if len(failed):
        raise RewardRiskError(
            f"{len(failed)} of {len(index)} runs failed ({failed.run.iloc[0]}: {failed.error.iloc[0]}); each is marked "
            f"failed in {Path(out_dir) / 'index.csv'} with its error, the others are stored; the same command trains "
            "the failed ones again"
        )
    return index


def work_units(config: ExperimentConfig, store: ResultsStore) -> list[tuple[str, int | None]]:
    """What one process trains at a time: a JAX env's group (one vmapped program), or one
    unfinished run of a host env (its own vector of envs)."""
    compiled = rollout_type(envs.env_type(config.env)).compiled
    units: list[tuple[str, int | None]] = []
    for group in config.algorithms:
        runs = group_runs(group, config.seeds)
        for members in run_groups(compiled, len(runs)):
            if compiled:
                units.append((group.algo, None))
            elif not store.is_done(runs[members[0]]):
                units.append((group.algo, int(members[0])))
    return units


def _run_parallel(store, config, units, jobs, bar, echo, fail_fast) -> None:
    """Units in `jobs` worker processes. On SIGINT / SIGTERM the workers are sent SIGTERM (they
    ignore Ctrl-C themselves), stop at their next safe point, and the sweep stops; a second
    signal kills them with the sweep."""
    ctx = mp.get_context("spawn")  # JAX does not survive fork
    with ctx.Manager() as manager:
        messages = manager.Queue()
        per_worker = max(1, available_cores() // jobs)  # the cores shared out: each worker's own devices
        with ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=_start_worker, initargs=(per_worker,)
        ) as pool:
            pending = {
                pool.submit(_worker, str(store.root), config, algo, run_index, messages, fail_fast)
                for algo, run_index in units
            }
            manager_pid = manager._process.pid  # type: ignore[attr-defined]  # killed with the workers at a second ^C
            interrupts.kill_at_once([*getattr(pool, "_processes", {}), manager_pid])
            told = False
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                while True:
                    try:
                        bar.update(*messages.get_nowait())
                    except queue_.Empty:
                        break
                stop = interrupts.requested()
                if stop and not told:
                    told = True
                    for future in pending:
                        future.cancel()
                    for process in list(getattr(pool, "_processes", {}).values()):
                        if process.is_alive():
                            os.kill(process.pid, signal.SIGTERM)  # a safe stop, like the parent's
                for future in done:
                    if future.cancelled():
                        continue
                    try:
                        future.result()  # re-raise a worker's error here
                    except interrupts.Interrupted:
                        pass
                    store.write_index()
                if told:
                    pending = {f for f in pending if not f.cancelled()}
            interrupts.check()


def _start_worker(devices: int) -> None:
    interrupts.install_in_worker()
    use_cpu_devices(devices)


def _worker(root, config, algo, run_index, messages, fail_fast):
    def report(algo, done, total, n_runs, phase="training"):
        messages.put((algo, done, total, n_runs, phase))

    echo = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    return run_group(root, config, algo, report=report, run_index=run_index, echo=echo, fail_fast=fail_fast)


class _GroupProgress:
    """A rich display with one bar per group: steps per run, env-steps/s over its runs, ETA."""

    def __init__(self, enabled: bool, config: ExperimentConfig, algos):
        self.enabled, self.algos = enabled, algos
        self.total = {g.algo: g.config.total_steps for g in config.algorithms}

    def __enter__(self):
        if self.enabled:
            self._bar = Progress(
                TextColumn("[bold]{task.description:12s}"),
                BarColumn(),
                TextColumn("{task.fields[phase]:10s}"),
                TextColumn("{task.fields[rate]}"),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=Console(stderr=True),
            )
            self._bar.start()
            self._tasks = {a: self._bar.add_task(a, total=self.total[a], phase="waiting", rate="") for a in self.algos}
            self._start: dict[str, tuple[float, int]] = {}
        return self

    def update(self, algo, done, total, n_runs, phase="training"):
        if not self.enabled:
            return
        now = time.perf_counter()
        t0, done0 = self._start.setdefault(algo, (now, done))
        fields = {"phase": phase}
        if phase == "training" and now > t0 and done > done0:
            fields["rate"] = f"{(done - done0) * n_runs / (now - t0):,.0f} env-steps/s"
        self._bar.update(self._tasks[algo], total=total, completed=done, **fields)

    def __exit__(self, *exc):
        if self.enabled:
            self._bar.stop()
        return False
