"""Units of work of a sweep: what one process (or one Ray task) trains, evaluates and hands
back (`train_unit`, touching no file), and how the driver stores it (`store_unit`), so the
local and Ray backends share one results store (`experiments.store`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from rewardrisk import envs, interrupts
from rewardrisk.errors import EnvError, quiet_coherence
from rewardrisk.evaluation.optimum import has_optimum, optimum
from rewardrisk.experiments.config import AlgorithmRuns, ExperimentConfig
from rewardrisk.experiments.runs import evaluate_runs, runs_frame
from rewardrisk.experiments.store import FAILED, ResultsStore, group_runs
from rewardrisk.io import DamagedFile, write_metrics
from rewardrisk.training import checkpoint, train_runs
from rewardrisk.training.faults import NonFiniteError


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


def unit_runs(config: ExperimentConfig, algo: str, only: int | None = None):
    group = next(g for g in config.algorithms if g.algo == algo)
    runs = group_runs(group, config.seeds)
    return group, (runs if only is None else runs[only : only + 1])


def train_unit(
    config: ExperimentConfig,
    algo: str,
    only: int | None,
    pending: list[int],
    *,
    checkpoint_dir=None,
    report=None,
    progress: bool = False,
    echo=print,
) -> UnitResult:
    """Train and evaluate one unit (resuming `checkpoint_dir`'s checkpoint if given; a damaged one
    is set aside and the unit trained afresh); touches no other file."""
    group, runs = unit_runs(config, algo, only)
    levels = np.array([r.level if r.level is not None else 0.0 for r in runs])
    seeds = np.array([r.seed for r in runs])
    on_chunk = (lambda done, total, _: report(algo, done, total, len(runs))) if report else None
    train = lambda: train_runs(  # noqa: E731
        group.config,
        levels if group.levels else [],
        seeds,
        progress=progress,  # noqa: E731
        checkpoint_dir=checkpoint_dir,
        on_chunk=on_chunk,
    )
    with quiet_coherence():  # the config's levels were checked (and warned about) on loading
        try:
            result = train()
        except DamagedFile as err:
            echo(f"training {algo} afresh: {err}")
            for path in Path(checkpoint_dir).glob("training*.npz"):
                path.unlink()
            result = train()
    interrupts.check()
    if report:
        report(algo, 1, 1, len(runs), phase="evaluating")
    ev = config.evaluation
    params = jax.tree.map(np.asarray, result.state.policy_params)
    norms = result.obs_norms()
    with quiet_coherence():
        rows = evaluate_runs(
            group.config,
            params,
            levels,
            seeds,
            episodes=ev.episodes,
            alphas=ev.alphas,
            histogram_samples=ev.histogram_samples,
            n_bootstrap=ev.bootstrap,
            obs_norms=norms,
        )
    out = []
    for i in pending:
        run = runs[i]
        out.append(
            {
                "run": run,
                "level": float(levels[i]),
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
                    {k: v[i : i + 1] for k, v in result.metrics.items()}, levels[i : i + 1], seeds[i : i + 1]
                ),
                "policy": jax.tree.map(lambda x: np.asarray(x[i]), params),
                "obs_norm": None if norms is None else jax.tree.map(lambda x: np.asarray(x[i]), norms),
                "evaluation": rows[i].to_dict(),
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


def pending_runs(store: ResultsStore, config: ExperimentConfig, algo: str, only: int | None = None) -> list[int]:
    _, runs = unit_runs(config, algo, only)
    return [i for i, r in enumerate(runs) if not store.is_done(r)]


RUN_FAILURES = (EnvError, NonFiniteError)  # what stops a unit from outside the library: its env, its numbers


def mark_unit_failed(store: ResultsStore, config: ExperimentConfig, algo: str, only, pending, error: str) -> None:
    _, runs = unit_runs(config, algo, only)
    for i in pending:
        store.mark_failed(runs[i], error)
