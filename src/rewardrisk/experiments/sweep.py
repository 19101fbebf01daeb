"""Sweeps: every (algorithm, risk level, seed) of an experiment config, into a
results store (`experiments.store`) that loses nothing.

Each algorithm's runs (its levels x seeds) are one *group*, trained as one
vmapped program (`training.train_runs`); groups can run in parallel processes
(`jobs`). On a host (gymnasium) env each run is its own unit of work instead,
and `jobs` processes train that many runs at once, each on its own envs. Started again, a sweep keeps finished runs, resumes an unfinished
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

import jax
import numpy as np
import pandas as pd
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from rewardrisk import envs, interrupts
from rewardrisk.errors import RewardRiskError, quiet_coherence
from rewardrisk.evaluation.optimum import family_measures, has_optimum, optimum
from rewardrisk.experiments.config import AlgorithmRuns, ExperimentConfig
from rewardrisk.experiments.runs import evaluate_runs, runs_frame
from rewardrisk.experiments.store import ResultsStore, group_runs
from rewardrisk.io import DamagedFile, DirectoryLock, ensure_writable, remove_stale_temporaries, write_parquet
from rewardrisk.rl.host_rollout import ObsNorm
from rewardrisk.training import checkpoint, train_runs


def _env_kwargs(config: ExperimentConfig) -> dict:
    return config.algorithms[0].config.env_kwargs if config.algorithms else {}


def write_family(store: ResultsStore, config: ExperimentConfig) -> None:
    if has_optimum(config.env, **_env_kwargs(config)) and store.family() is None:
        ev = config.evaluation
        store.write_json("optimum/family.json", family_measures(config.env, ev.alphas, n_episodes=ev.optimum_episodes))


def write_optimum(store: ResultsStore, config: ExperimentConfig, group: AlgorithmRuns) -> None:
    if not has_optimum(config.env, **group.config.env_kwargs) or store.optimum(group.algo) is not None:
        return
    levels = list(group.levels) or [0.0]
    with quiet_coherence():
        result = optimum(config.env, group.algo, levels, n_episodes=config.evaluation.optimum_episodes)
    result.pop("values")
    store.write_json(Path("optimum") / f"{group.algo}.json", result)


def run_group(root, config: ExperimentConfig, algo: str, report=None, progress: bool = False,
              only: int | None = None, echo=print) -> dict:  # fmt: skip
    """Train, evaluate and store every unfinished run of one algorithm (resuming its checkpoint;
    a damaged checkpoint is set aside and the group trained afresh), or only its run number
    `only` (a host env's unit of work)."""
    store = ResultsStore(root)
    group = next(g for g in config.algorithms if g.algo == algo)
    runs = group_runs(group, config.seeds)
    if only is not None:
        runs = runs[only : only + 1]
    pending = [i for i, r in enumerate(runs) if not store.is_done(r)]
    started = time.perf_counter()
    if pending:
        levels = np.array([r.level if r.level is not None else 0.0 for r in runs])
        seeds = np.array([r.seed for r in runs])
        on_chunk = (lambda done, total: report(algo, done, total, len(runs))) if report else None
        train = lambda: train_runs(group.config, levels if group.levels else [], seeds, progress=progress,  # noqa: E731
                                   checkpoint_dir=store.group_dir(algo), on_chunk=on_chunk)  # fmt: skip
        with quiet_coherence():  # the config's levels were checked (and warned about) on loading
            try:
                result = train()
            except DamagedFile as err:
                echo(f"training {algo} afresh: {err}")
                for path in store.group_dir(algo).glob("training*.npz"):
                    path.unlink()
                result = train()
        interrupts.check()
        if report:
            report(algo, 1, 1, len(runs), phase="evaluating")
        ev = config.evaluation
        params = result.state.policy_params
        norms = result.state.env if isinstance(result.state.env, ObsNorm) else None
        with quiet_coherence():
            rows = evaluate_runs(group.config, params, levels, seeds, episodes=ev.episodes, alphas=ev.alphas,
                                 histogram_samples=ev.histogram_samples, n_bootstrap=ev.bootstrap,
                                 obs_norms=norms)  # fmt: skip
        for i in pending:
            run, folder = runs[i], store.run_dir(runs[i])
            store.write_json(folder.relative_to(store.root) / "config.json",
                             {"run": run.id, "algo": run.algo, "risk_param": run.risk_param, "level": run.level,
                              "seed": run.seed, "train": group.config.to_dict(),
                              "group_train_seconds": result.wall_time, "group_runs": len(runs)})  # fmt: skip
            one = {k: v[i : i + 1] for k, v in result.metrics.items()}
            write_parquet(folder / "metrics.parquet", runs_frame(one, levels[i : i + 1], seeds[i : i + 1]))
            checkpoint.save_policy(folder / "policy.npz", group.config, float(levels[i]), run.seed,
                                   jax.tree.map(lambda x: x[i], params),
                                   None if norms is None else jax.tree.map(lambda x: x[i], norms))  # fmt: skip
            store.write_json(folder.relative_to(store.root) / "evaluation.json", rows[i])
    if report:
        report(algo, 1, 1, len(runs), phase="optimum")
    write_optimum(store, config, group)
    if report:
        report(algo, 1, 1, len(runs), phase="done")
    return {"algo": algo, "trained": len(pending), "kept": len(runs) - len(pending),
            "seconds": time.perf_counter() - started}  # fmt: skip


def sweep(config: ExperimentConfig, out_dir, *, jobs: int = 1, force: bool = False, progress: bool = True,
          echo=print) -> pd.DataFrame:  # fmt: skip
    """Run (or resume) every run of `config` into `out_dir`; returns the index.

    The directory is checked for writing and locked (another sweep or train on it is
    refused) before any work; temporary files an interrupted sweep left are removed and
    finished runs with a damaged file are redone. After each chunk and each run is a safe
    point to stop at on SIGINT / SIGTERM (`interrupts`)."""
    if jobs < 1:
        raise RewardRiskError(f"--jobs must be >= 1, got {jobs}")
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
            if jobs == 1 or len(units) <= 1:
                for algo, only in units:
                    run_group(store.root, config, algo, report=bar.update, only=only, echo=echo)
                    store.write_index()
                    interrupts.check()
            else:
                _run_parallel(store, config, units, jobs, bar, echo)
        return store.write_index()


def work_units(config: ExperimentConfig, store: ResultsStore) -> list[tuple[str, int | None]]:
    """What one process trains at a time: a JAX env's group (one vmapped program), or one
    unfinished run of a host env (its own vector of envs)."""
    if not envs.is_host(config.env):
        return [(g.algo, None) for g in config.algorithms]
    return [(g.algo, i) for g in config.algorithms for i, run in enumerate(group_runs(g, config.seeds))
            if not store.is_done(run)]  # fmt: skip


def _run_parallel(store, config, units, jobs, bar, echo) -> None:
    """Units in `jobs` worker processes. On SIGINT / SIGTERM the workers are sent SIGTERM (they
    ignore Ctrl-C themselves), stop at their next safe point, and the sweep stops; a second
    signal kills them with the sweep."""
    ctx = mp.get_context("spawn")  # JAX does not survive fork
    with ctx.Manager() as manager:
        messages = manager.Queue()
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=interrupts.install_in_worker) as pool:
            pending = {pool.submit(_worker, str(store.root), config, algo, only, messages) for algo, only in units}
            interrupts.kill_at_once([*getattr(pool, "_processes", {}), manager._process.pid])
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


def _worker(root, config, algo, only, messages):
    def report(algo, done, total, n_runs, phase="training"):
        messages.put((algo, done, total, n_runs, phase))

    echo = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    return run_group(root, config, algo, report=report, only=only, echo=echo)


class _GroupProgress:
    """A rich display with one bar per group: steps per run, env-steps/s over its runs, ETA."""

    def __init__(self, enabled: bool, config: ExperimentConfig, algos):
        self.enabled, self.algos = enabled, algos
        self.total = {g.algo: g.config.total_steps for g in config.algorithms}

    def __enter__(self):
        if self.enabled:
            self._bar = Progress(TextColumn("[bold]{task.description:12s}"), BarColumn(),
                                 TextColumn("{task.fields[phase]:10s}"), TextColumn("{task.fields[rate]}"),
                                 TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                                 console=Console(stderr=True))  # fmt: skip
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
