"""Train runs, evaluate each trained policy, write files (docs/math.md §6).

`rewardrisk train --out DIR` writes (all atomically):
  metrics.parquet   per (level, seed, iteration) training metrics (and the same as metrics.csv)
  evaluation.json   per (level, seed) the deterministic policy's evaluation
  policies/*.npz    one checkpoint per (level, seed), loadable by checkpoint.load_policy
  training.npz      the whole runner state, to resume an interrupted training
A sweep (`rewardrisk.experiments.sweep`) trains each of its units (a JAX env's group of runs, a
host env's run) through the same `train_group` and writes each run with `runs_frame`.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from rewardrisk import interrupts
from rewardrisk.errors import EnvError, RewardRiskError, quiet_coherence
from rewardrisk.evaluation import EvaluationSettings, evaluate
from rewardrisk.evaluation.records import Evaluation
from rewardrisk.io import (
    DamagedFile,
    DirectoryLock,
    atomic_write_text,
    ensure_writable,
    read_json,
    remove_stale_temporaries,
    write_metrics,
)
from rewardrisk.rl import get_algorithm
from rewardrisk.training import Trainer, checkpoint, paper_config, train
from rewardrisk.training.config import same_config
from rewardrisk.training.runner import TrainedRuns, make_trainer
from rewardrisk.training.tensorboard import write_curve


def runs_frame(metrics: dict[str, np.ndarray], run_levels, run_seeds) -> pd.DataFrame:
    """Long format of [n_runs, iterations] metrics: one row per (level, seed, iteration)."""
    n_runs, n_iter = metrics["J"].shape
    frame = pd.DataFrame({k: np.asarray(v).reshape(-1) for k, v in metrics.items()})
    frame.insert(0, "iteration", np.tile(np.arange(n_iter), n_runs))
    frame.insert(0, "seed", np.repeat(np.asarray(run_seeds, np.int64), n_iter))
    frame.insert(0, "level", np.repeat(np.asarray(run_levels, float), n_iter))
    return frame


def train_group(
    trainer: Trainer,
    levels: np.ndarray,
    seeds,
    settings: EvaluationSettings,
    *,
    checkpoint_dir=None,
    progress: bool = True,
    on_chunk=None,
    on_resume=None,
    on_trained=None,
    echo=None,
    block=None,
    chunks: int | None = None,
) -> tuple[TrainedRuns, list[Evaluation]]:
    """A group of runs (levels x seeds, checked by `make_trainer`, which built `trainer`) trained,
    resuming `checkpoint_dir`'s checkpoint, then evaluated: the one path of `rewardrisk train`
    and of a sweep's units. `on_trained(result)` runs between the two (what is trained is kept
    before its evaluation starts). With `echo`, a damaged checkpoint is set aside and the group
    trained afresh (a sweep's); without, it is an error naming the file. `block`: only these runs
    of the grid (a cluster task's share, `training.train`)."""

    def run():
        return train(
            trainer.config,
            levels if trainer.algorithm.risk_param else None,
            seeds,
            progress=progress,
            checkpoint_dir=checkpoint_dir,
            on_chunk=on_chunk,
            on_resume=on_resume,
            trainer=trainer,
            block=block,
            chunks=20 if chunks is None else chunks,
        )

    try:
        result = run()
    except DamagedFile as err:
        if echo is None:
            raise RewardRiskError(f"{err} (or run with --force)") from None
        echo(f"training {trainer.algorithm.name} afresh: {err}")
        for path in Path(checkpoint_dir).glob("training*.npz"):
            path.unlink()
        result = run()
    interrupts.check()
    if on_trained is not None:
        on_trained(result)
    return result, evaluate_runs(trainer, result, settings)


def evaluate_runs(trainer: Trainer, result: TrainedRuns, settings: EvaluationSettings) -> list[Evaluation]:
    """Every run's trained policy evaluated (`evaluation.evaluate`), each against its objective."""
    algo = trainer.algorithm
    levels = result.run_levels
    objectives = [algo.make_objective(float(level)) for level in levels]
    in_group = () if result.block is None else [algo.make_objective(float(level)) for level in result.levels]
    group_alphas = [float(getattr(o, "alpha", trainer.config.metric_alpha)) for o in in_group]
    try:
        with quiet_coherence():  # training warned about these levels
            return evaluate(
                result.policies(trainer),
                trainer.env,
                objectives,
                trainer.gamma,
                levels=[float(level) if algo.risk_param else None for level in levels],
                seeds=result.run_seeds,
                settings=settings,
                metric_alpha=trainer.config.metric_alpha,
                key_indices=result.block,
                group_alphas=group_alphas,
            )
    except EnvError as err:  # a user's env that fails on its validation episodes
        raise EnvError(f"{err}, evaluating {algo.name}'s trained policies (training finished and kept)") from None


TRAIN_OUTPUTS = ("training.npz", "metrics.parquet", "metrics.csv", "evaluation.json", "policies")


def train_and_evaluate(
    env: str,
    algo: str,
    levels: Sequence[float] | None,
    seeds: Sequence[int],
    out_dir,
    *,
    overrides: dict | None = None,
    eval_episodes: int | None = None,
    progress: bool = True,
    force: bool = False,
    echo=None,
    tensorboard=None,
) -> list[dict]:
    """`rewardrisk train`: one group of runs (`train_group`, as a sweep trains each of its groups),
    resuming `out_dir`'s checkpoint, then the files of the module docstring. The directory is
    checked and locked before any work; a finished training with the same settings is read back,
    not redone; `force` starts afresh. `eval_episodes`: validation episodes per policy (None: the
    env's, `EvaluationSettings`). `echo(line)` reports resuming and rounding; with `tensorboard`,
    every run's learning curve goes there as event files (`<algo>_level<level>_seed<seed>`,
    `training.tensorboard`)."""
    echo = echo or (lambda line: None)
    out = Path(out_dir)
    config = paper_config(env, algo, **(overrides or {}))
    seeds = [int(s) for s in seeds]
    trainer, level_grid = make_trainer(config, levels, seeds)  # everything checked before anything is written
    settings = EvaluationSettings(episodes=eval_episodes).validate("--eval-episodes")
    episodes = settings.episodes_for(trainer.env)
    budget = trainer.n_iterations * trainer.batch_size
    if budget != config.total_steps:
        plural = "s" if trainer.n_iterations > 1 else ""
        echo(
            f"note: {config.total_steps:,} steps a run rounded to {budget:,} ({trainer.n_iterations} iteration{plural} "
            f"of {trainer.batch_size:,} steps: {trainer.n_envs} envs x {trainer.n_steps})"
        )
    ensure_writable(out)
    with DirectoryLock(out):
        n_runs = len(level_grid) * len(seeds)
        echo(f"train {algo} on {config.env}: {n_runs} run{'s' if n_runs > 1 else ''} x {budget:,} steps -> {out}")
        remove_stale_temporaries(out)
        if force:
            _clear_training(out)
        previous = _finished_evaluation(out, config, level_grid, seeds, episodes)
        if previous is not None:
            echo(f"already finished: {out / 'evaluation.json'} read back (--force trains afresh)")
            if tensorboard is not None:
                write_tensorboard(out, tensorboard, algo)
            return previous

        def resumed(done, total):
            echo(
                f"resuming from iteration {done} of {total}"
                if done < total
                else f"training already finished ({total} iterations); evaluating"
            )

        result, evaluations = train_group(
            trainer,
            level_grid,
            seeds,
            settings,
            checkpoint_dir=out,
            progress=progress,
            on_resume=resumed,
            on_trained=lambda trained: _write_runs(out, trainer, trained),  # kept, whatever the evaluation meets
        )
        rows = _write_evaluation(out, trainer.config, result, evaluations, episodes)
        if tensorboard is not None:
            write_tensorboard(out, tensorboard, algo)
        return rows


def write_tensorboard(out: Path, directory, algo: str) -> None:
    """Each run of a finished `train` (its metrics.parquet) as TensorBoard event files."""
    frame = pd.read_parquet(out / "metrics.parquet")
    seconds = float(read_json(out / "evaluation.json").get("train_seconds", float("nan")))
    risk = get_algorithm(algo).risk_param
    for (level, seed), run in frame.groupby(["level", "seed"], sort=False):
        name = f"{algo}_level{float(level):g}_seed{int(seed)}" if risk else f"{algo}_seed{int(seed)}"
        write_curve(Path(directory) / name, run, float(level) if risk else None, seconds)


def _clear_training(out: Path) -> None:
    for name in TRAIN_OUTPUTS:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    for path in out.glob("training-level*-seed*.npz"):  # host envs: one checkpoint per run
        path.unlink()


def _finished_evaluation(out: Path, config, levels, seeds, eval_episodes) -> list[dict] | None:
    """The stored evaluation, if it is of exactly this training (config, levels, seeds, episodes)."""
    path = out / "evaluation.json"
    if not path.is_file():
        return None
    try:
        stored = read_json(path)
        same = (
            same_config(stored["config"], config)
            and stored["seeds"] == list(seeds)
            and np.allclose(stored["levels"], levels)
            and stored.get("eval_episodes") == eval_episodes
        )
        return stored["runs"] if same else None
    except (DamagedFile, KeyError, TypeError, ValueError):
        return None  # damaged or foreign: evaluated again, and rewritten


def _write_runs(out: Path, trainer: Trainer, result: TrainedRuns) -> None:
    """The trained runs' metrics and policies."""
    config, algo = trainer.config, trainer.algorithm.name
    write_metrics(out, runs_frame(result.metrics, result.run_levels, result.run_seeds))
    policies = result.policies(trainer)
    for i, (level, seed) in enumerate(zip(result.run_levels, result.run_seeds)):
        run = policies.run(i)
        name = f"{algo}_level{level:g}_seed{seed}.npz"
        checkpoint.save_policy(out / "policies" / name, config, float(level), int(seed), run.params, run.obs_norm)


def _write_evaluation(out: Path, config, result: TrainedRuns, evaluations, episodes: int) -> list[dict]:
    rows = [e.to_dict() for e in evaluations]
    for row in rows:  # the CLI's JSON stays short: curves and histograms are in the sweep's files
        for key in ("rcvar_curve", "histogram", "measures", "action_map"):
            row.pop(key, None)
    atomic_write_text(
        out / "evaluation.json",
        json.dumps(
            {
                "config": config.to_dict(),
                "levels": result.levels.tolist(),
                "seeds": result.seeds.tolist(),
                "eval_episodes": episodes,
                "train_seconds": result.wall_time,
                "runs": rows,
            },
            indent=2,
        ),
    )
    return rows
