"""Units of work of a sweep: what one process (or one Ray task) trains, evaluates and hands
back (`train_unit`, touching no file), and how the driver stores it (`store_unit`), so the
local and Ray backends share one results store (`experiments.store`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from rewardrisk import envs
from rewardrisk.errors import EnvError, quiet_coherence
from rewardrisk.evaluation.optimum import has_optimum, optimum
from rewardrisk.experiments.config import AlgorithmRuns, ExperimentConfig
from rewardrisk.experiments.runs import runs_frame, train_group
from rewardrisk.experiments.store import FAILED, ResultsStore, group_runs
from rewardrisk.io import write_metrics
from rewardrisk.training import checkpoint
from rewardrisk.training.faults import NonFiniteError
from rewardrisk.training.runner import make_trainer


def write_optimum(store: ResultsStore, config: ExperimentConfig, group: AlgorithmRuns) -> None:
    env = envs.make(group.config.env, **group.config.env_kwargs)  # as this group trains on it
    if not has_optimum(env) or store.optimum(group.algo) is not None:
        return
    levels = list(group.levels) or [0.0]
    with quiet_coherence():
        result = optimum(env, group.algo, levels, n_episodes=config.evaluation.optimum_episodes)
    result.pop("values")
    store.write_json(Path("optimum") / f"{group.algo}.json", result)


@dataclasses.dataclass
class UnitResult:
    """What one unit of work (a group, or one host-env run) hands back to be stored: per pending
    run its config record, metrics, policy (numpy) and evaluation (`store_unit` writes them)."""

    algo: str
    runs: list[dict]
    train_seconds: float
    n_runs: int
    env_steps: int


def unit_runs(config: ExperimentConfig, algo: str, run_index: int | None = None):
    """An algorithm's group and the runs of one unit: all of them, or run `run_index` of the group
    alone (a host env's run, trained in its own process)."""
    group = next(g for g in config.algorithms if g.algo == algo)
    runs = group_runs(group, config.seeds)
    return group, (runs if run_index is None else runs[run_index : run_index + 1])


def train_unit(
    config: ExperimentConfig,
    algo: str,
    run_index: int | None,
    pending: list[int],
    *,
    checkpoint_dir=None,
    report=None,
    progress: bool = False,
    echo=print,
) -> UnitResult:
    """Train and evaluate one unit (`runs.train_group`, resuming `checkpoint_dir`'s checkpoint if given;
    a damaged one is set aside and the unit trained afresh); touches no other file."""
    group, runs = unit_runs(config, algo, run_index)
    if run_index is None:  # the group's grid
        levels, seeds = list(group.levels) or None, list(config.seeds)
    else:
        levels, seeds = None if runs[0].level is None else [runs[0].level], [runs[0].seed]
    on_chunk = (lambda done, total, _: report(algo, done, total, len(runs))) if report else None
    with quiet_coherence():  # the config's levels were checked (and warned about) on loading
        trainer, level_grid = make_trainer(group.config, levels, seeds)
        result, evaluations = train_group(
            trainer,
            level_grid,
            seeds,
            config.evaluation,
            checkpoint_dir=checkpoint_dir,
            progress=progress,
            on_chunk=on_chunk,
            on_trained=(lambda _: report(algo, 1, 1, len(runs), phase="evaluating")) if report else None,
            echo=echo,
        )
    policies = result.policies(trainer)
    out = []
    for i in pending:
        run, trained = runs[i], policies.run(i)
        level = result.run_levels[i]
        out.append(
            {
                "run": run,
                "level": float(level),
                "record": {
                    "run": run.id,
                    "algo": run.algo,
                    "risk_param": run.risk_param,
                    "level": run.level,
                    "seed": run.seed,
                    "train": group.config.to_dict(),
                    "group_train_seconds": result.wall_time,
                    "group_runs": len(runs),
                },
                "metrics": runs_frame(
                    {k: v[i : i + 1] for k, v in result.metrics.items()}, [level], result.run_seeds[i : i + 1]
                ),
                "policy": trained.params,
                "obs_norm": trained.obs_norm,
                "evaluation": evaluations[i].to_dict(),
            }
        )
    steps = int(np.asarray(result.metrics["env_steps"])[:, -1].sum())  # every run's last iteration
    return UnitResult(algo, out, result.wall_time, len(runs), steps)


def store_unit(store: ResultsStore, config: ExperimentConfig, result: UnitResult) -> None:
    """Write a unit's runs into the store, each run's evaluation.json last (it marks the run done)."""
    group = next(g for g in config.algorithms if g.algo == result.algo)
    for item in result.runs:
        folder = store.run_dir(item["run"])
        relative = folder.relative_to(store.root)
        store.write_json(relative / "config.json", item["record"])
        write_metrics(folder, item["metrics"])
        checkpoint.save_policy(
            folder / "policy.npz", group.config, item["level"], item["run"].seed, item["policy"], item["obs_norm"]
        )
        store.write_json(relative / "evaluation.json", item["evaluation"])
        (folder / FAILED).unlink(missing_ok=True)


def pending_runs(store: ResultsStore, config: ExperimentConfig, algo: str, run_index: int | None = None) -> list[int]:
    _, runs = unit_runs(config, algo, run_index)
    return [i for i, r in enumerate(runs) if not store.is_done(r)]


RUN_FAILURES = (EnvError, NonFiniteError)  # what stops a unit from outside the library: its env, its numbers


def mark_unit_failed(store: ResultsStore, config: ExperimentConfig, algo: str, run_index, pending, error: str) -> None:
    _, runs = unit_runs(config, algo, run_index)
    for i in pending:
        store.mark_failed(runs[i], error)
