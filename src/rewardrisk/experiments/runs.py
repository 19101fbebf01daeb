"""Train runs, evaluate each trained policy, write files (docs/math.md §6).

`rewardrisk train --out DIR` writes (all atomically):
  metrics.parquet   per (level, seed, iteration) training metrics (and the same as metrics.csv)
  evaluation.json   per (level, seed) the deterministic policy's evaluation
  policies/*.npz    one checkpoint per (level, seed), loadable by checkpoint.load_policy
  training.npz      the whole runner state, to resume an interrupted training
Sweeps (`rewardrisk.experiments.sweep`) reuse `evaluate_runs` and `runs_frame` per run.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from rewardrisk import interrupts
from rewardrisk.errors import EnvError, RewardRiskError, quiet_coherence
from rewardrisk.evaluation import run_evaluations
from rewardrisk.evaluation.episodes import occupancy_samples
from rewardrisk.evaluation.measured import EpisodeBatch, at_alphas, measure_runs
from rewardrisk.evaluation.records import Context, Evaluation, env_extras
from rewardrisk.io import (
    DamagedFile,
    DirectoryLock,
    atomic_write_text,
    ensure_writable,
    read_json,
    remove_stale_temporaries,
    write_metrics,
)
from rewardrisk.risk.summary import format_alpha
from rewardrisk.rl import get_algorithm
from rewardrisk.training import Trainer, checkpoint, paper_config, train
from rewardrisk.training.config import same_config
from rewardrisk.training.tensorboard import write_curve

EVAL_ALPHAS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
HISTOGRAM_BINS = 40


def runs_frame(metrics: dict[str, np.ndarray], run_levels, run_seeds) -> pd.DataFrame:
    """Long format of [n_runs, iterations] metrics: one row per (level, seed, iteration)."""
    n_runs, n_iter = metrics["J"].shape
    frame = pd.DataFrame({k: np.asarray(v).reshape(-1) for k, v in metrics.items()})
    frame.insert(0, "iteration", np.tile(np.arange(n_iter), n_runs))
    frame.insert(0, "seed", np.repeat(np.asarray(run_seeds, np.int64), n_iter))
    frame.insert(0, "level", np.repeat(np.asarray(run_levels, float), n_iter))
    return frame


def evaluate_runs(
    config,
    policy_params,
    run_levels,
    run_seeds,
    *,
    episodes: int = 2000,
    alphas: Sequence[float] = EVAL_ALPHAS,
    histogram_samples: int = 20_000,
    seed: int = 12345,
    n_bootstrap: int = 200,
    obs_norms=None,
    env=None,
) -> list[Evaluation]:
    """Every run's trained policy (leaves of `policy_params` stacked [n_runs, ...]).

    The deterministic policy (mean / most likely action) gets every measure of
    docs/math.md §2 with bootstrap intervals, RCVaR on `alphas`, and a histogram of
    `histogram_samples` rewards drawn from its episodes' occupancy measure, the sample those
    measures are taken on (`evaluation.episodes.occupancy_samples`, §5); the stochastic one its objective; and the env's
    capabilities add their own entries (`evaluation.records`: an exact score, positions, ...). Host (gymnasium) envs are
    evaluated run by run on the host (`evaluation.run_evaluations`), with each run's
    observation statistics `obs_norms` (stacked like the parameters) if it has them.
    """
    trainer = Trainer(config, env=env)
    env, algo, policy = trainer.env, trainer.algo, trainer.policy
    try:
        det, sto = run_evaluations(env, policy, policy_params, obs_norms, episodes, seed)
    except EnvError as err:  # a user's env that fails on its validation episodes
        raise EnvError(f"{err}, evaluating {algo.name}'s trained policies (training finished and kept)") from None
    objectives = [algo.make_objective(float(level)) for level in run_levels]
    extras = env_extras(Context(env, policy, policy_params, objectives, det, seed))  # the env's capabilities
    run_alphas = [float(getattr(objective, "alpha", config.metric_alpha)) for objective in objectives]
    grid = sorted({float(a) for a in alphas} | set(run_alphas))  # every run's alphas, in one program
    measured = measure_runs(
        _batch(env, det),
        trainer.gamma,
        env.horizon,
        grid,
        objectives=objectives,
        stochastic=_batch(env, sto),
        n_bootstrap=n_bootstrap,
    )
    out = []
    for i, (ev, alpha) in enumerate(zip(measured, run_alphas)):
        ev = at_alphas(ev, sorted({float(a) for a in alphas} | {alpha}))  # the run's own grid
        samples = occupancy_samples(env, jax.tree.map(lambda x: x[i], det), trainer.gamma, histogram_samples, [seed, i])
        density, edges = np.histogram(samples, bins=HISTOGRAM_BINS, density=True)
        out.append(
            Evaluation(
                level=float(run_levels[i]) if algo.risk_param else None,
                seed=int(run_seeds[i]),
                objective=ev["objective"],
                objective_ci=ev["ci"]["objective"],
                J=ev["expected_reward"],
                rmad=ev["rmad"],
                volatility=ev["volatility"],
                rcvar_alpha=alpha,
                rcvar=ev["rcvar"][format_alpha(alpha)],
                return_mean=ev["return_mean"],
                stochastic_objective=ev.pop("stochastic_objective"),
                rcvar_curve=dict(ev["rcvar"]),
                histogram={"edges": edges.tolist(), "density": density.tolist()},
                measures=ev,
                extras=extras[i],
            )
        )
    return out


def _batch(env, episodes) -> EpisodeBatch:
    return EpisodeBatch(episodes.rewards, episodes.lengths, episodes.tail_reward if env.absorbing_termination else None)


TRAIN_OUTPUTS = ("training.npz", "metrics.parquet", "metrics.csv", "evaluation.json", "policies")


def train_and_evaluate(
    env: str,
    algo: str,
    levels: Sequence[float] | None,
    seeds: Sequence[int],
    out_dir,
    *,
    overrides: dict | None = None,
    eval_episodes: int = 2000,
    progress: bool = True,
    force: bool = False,
    echo=None,
    tensorboard=None,
) -> list[dict]:
    """`rewardrisk train`: train (resuming `out_dir`'s checkpoint), evaluate, write the files of the
    module docstring. The directory is checked and locked before any work; a finished training with
    the same settings is read back, not redone; `force` starts afresh. `echo(line)` reports
    resuming and rounding; with `tensorboard`, every run's learning curve goes there as event files
    (`<algo>_level<level>_seed<seed>`, `training.tensorboard`)."""
    echo = echo or (lambda line: None)
    out = Path(out_dir)
    config = paper_config(env, algo, **(overrides or {}))
    trainer = Trainer(config)  # validates the config before anything is written
    level_grid = trainer.algo.check_levels(levels) if trainer.algo.risk_param else np.zeros(1)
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
        previous = _finished_evaluation(out, config, level_grid, seeds, eval_episodes)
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

        try:
            result = train(
                config,
                level_grid if trainer.algo.risk_param else None,
                list(seeds),
                progress=progress,
                checkpoint_dir=out,
                on_resume=resumed,
                env=trainer.env,  # one env for the whole command
            )
        except DamagedFile as err:
            raise RewardRiskError(f"{err} (or run with --force)") from None
        interrupts.check()
        rows = _write_training(out, config, algo, result, eval_episodes, trainer.env)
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


def _write_training(out: Path, config, algo: str, result, eval_episodes: int, env) -> list[dict]:
    run_levels = np.repeat(result.levels, len(result.seeds))
    run_seeds = np.tile(result.seeds, len(result.levels))
    flat_metrics = {k: v.reshape(len(run_seeds), -1) for k, v in result.metrics.items()}
    frame = runs_frame(flat_metrics, run_levels, run_seeds)
    write_metrics(out, frame)
    obs_norms = result.obs_norms()
    for i, level in enumerate(result.levels):
        for j, seed in enumerate(result.seeds):
            name = f"{algo}_level{level:g}_seed{seed}.npz"
            norm = None if obs_norms is None else jax.tree.map(lambda x: x[i * len(result.seeds) + j], obs_norms)
            checkpoint.save_policy(
                out / "policies" / name, config, float(level), int(seed), result.policy_params(i, j), norm
            )
    with quiet_coherence():  # train warned about these levels
        evaluations = evaluate_runs(
            config,
            result.state.policy_params,
            run_levels,
            run_seeds,
            episodes=eval_episodes,
            obs_norms=obs_norms,
            env=env,
        )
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
                "eval_episodes": eval_episodes,
                "train_seconds": result.wall_time,
                "runs": rows,
            },
            indent=2,
        ),
    )
    return rows
