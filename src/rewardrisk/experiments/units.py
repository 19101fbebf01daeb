"""Units of work of a sweep: what one process (or one Ray task) trains, evaluates and hands
back (`train_unit`, touching no file), and how the driver stores it (`store_unit`), so the
local and Ray backends share one results store (`experiments.store`)."""

from __future__ import annotations

import dataclasses
import math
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


def unit_runs(config: ExperimentConfig, algo: str, run_index: int | None = None, block=None):
    """An algorithm's group and the runs of one unit: all of them, run `run_index` of the group
    alone (a host env's run, trained in its own process), or the runs of `block` (indices into the
    group's runs, trained together: a cluster task's share of a JAX env's group)."""
    group = next(g for g in config.algorithms if g.algo == algo)
    runs = group_runs(group, config.seeds)
    if block is not None:
        return group, [runs[i] for i in block]
    return group, (runs if run_index is None else runs[run_index : run_index + 1])


def provenance() -> dict:
    """Where this process trains: its node (the Ray node's address and id on a cluster, else the
    host's name) and its device kind."""
    import socket
    import sys

    import jax

    node = socket.gethostname()
    ray = sys.modules.get("ray")  # imported where this runs as a Ray task
    if ray is not None and ray.is_initialized():
        node = f"{ray.util.get_node_ip_address()}/{ray.get_runtime_context().get_node_id()[:8]}"
    return {"node": node, "device": jax.devices()[0].device_kind}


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
    block=None,
    checkpoint_every: int | None = None,
    on_chunk=None,
    on_resume=None,
) -> UnitResult:
    """Train and evaluate one unit (`runs.train_group`, resuming `checkpoint_dir`'s checkpoint if given;
    a damaged one is set aside and the unit trained afresh); touches no other file. `block`: the
    group's runs it trains (`unit_runs`); `checkpoint_every`: iterations between checkpoints (and
    progress reports; default 20 pieces); `on_chunk(done, total)` after each and `on_resume(done, total)`
    when a checkpoint is resumed, both in iterations."""
    group, runs = unit_runs(config, algo, run_index, block)
    if run_index is None:  # the group's grid (or a block of it)
        levels, seeds = list(group.levels) or None, list(config.seeds)
    else:
        levels, seeds = None if runs[0].level is None else [runs[0].level], [runs[0].seed]
    hook = on_chunk

    def after_chunk(done, total, _):  # env steps per run
        if report is not None:
            report(algo, done, total, len(runs))
        if hook is not None:
            hook(done // trainer.batch_size, trainer.n_iterations)  # in iterations, as `on_resume`

    with quiet_coherence():  # the config's levels were checked (and warned about) on loading
        trainer, level_grid = make_trainer(group.config, levels, seeds)
        chunks = None if checkpoint_every is None else max(1, math.ceil(trainer.n_iterations / checkpoint_every))
        result, evaluations = train_group(
            trainer,
            level_grid,
            seeds,
            config.evaluation,
            checkpoint_dir=checkpoint_dir,
            progress=progress,
            on_chunk=after_chunk,
            on_trained=(lambda _: report(algo, 1, 1, len(runs), phase="evaluating")) if report else None,
            echo=echo,
            block=block,
            chunks=chunks,
            on_resume=on_resume,
        )
    policies = result.policies(trainer)
    where = provenance()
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
                    **where,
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


def pending_runs(
    store: ResultsStore, config: ExperimentConfig, algo: str, run_index: int | None = None, block=None
) -> list[int]:
    _, runs = unit_runs(config, algo, run_index, block)
    return [i for i, r in enumerate(runs) if not store.is_done(r)]


RUN_FAILURES = (EnvError, NonFiniteError)  # what stops a unit from outside the library: its env, its numbers


def mark_unit_failed(
    store: ResultsStore, config: ExperimentConfig, algo: str, run_index, pending, error: str, block=None
) -> None:
    _, runs = unit_runs(config, algo, run_index, block)
    for i in pending:
        store.mark_failed(runs[i], error)
