"""The commands that train, evaluate and draw: train, hyperparams, optimum, sweep, plot, render, report,
reproduce."""

from __future__ import annotations

import json

import click

from rewardrisk.cli.app import ALGO_HELP, ENV_HELP, SET_HELP, cli, json_object, risk_levels, routed_settings, settings
from rewardrisk.cli.tables import experiment_title, print_rows, print_summary
from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments import figures  # the registry alone: no matplotlib

FORMAT_HELP = "The animation: gif, or mp4 (the render extra's bundled ffmpeg).  [default: gif]"
TB_HELP = (
    "Also write every run's learning curve into DIR as TensorBoard event files (J, RMAD, RCVaR, the "
    "objective, the level, losses, KL, steps/s per iteration; the tensorboard extra)."
)


@cli.command()
@click.option("--env", "env_name", required=True, help=ENV_HELP)
@click.option("--algo", "algo_name", required=True, help=ALGO_HELP)
@click.option("--lam", type=float, multiple=True, help="Mean-RMAD level(s) (rmad-*); several make one vmapped sweep.")
@click.option("--alpha", type=float, multiple=True, help="RCVaR level(s) in (0, 1] (rcvar-*).")
@click.option("--beta", type=float, multiple=True, help="Mean-Volatility level(s) (trvo, mvpi-ppo, mean-sqrt-*).")
@click.option(
    "--steps", type=int, default=None, help="Env steps per run. [default: the paper's budget, docs/math.md §6]"
)
@click.option("--seeds", type=int, default=1, show_default=True, help="Seeds 0..K-1 per risk level.")
@click.option("--batch-size", type=int, default=None, help="Steps per iteration. [default: the paper's]")
@click.option("--n-envs", type=int, default=None, help="Parallel envs per run. [default: batch / horizon]")
@click.option("--no-offset", is_flag=True, help="RCVaR: transformed reward without the rho offset.")
@click.option(
    "--curriculum-tau",
    type=float,
    default=None,
    help="RCVaR alpha curriculum half-life, fixed. [default: the env's scale x (1 - alpha), docs/math.md §3.3]",
)
@click.option(
    "--env-kwargs",
    default=None,
    help="Keyword arguments of the env as a JSON object, e.g. '{\"max_episode_steps\": 100}'.",
)
@click.option("--normalize-obs", is_flag=True, help="gymnasium envs: running mean/std observation normalisation.")
@click.option("--async-envs", is_flag=True, help="gymnasium envs: step each env in its own subprocess.")
@click.option("--gamma", type=float, default=None, help="Discount factor in (0, 1). [default: the env's]")
@click.option("--set", "set_pairs", multiple=True, metavar="KEY=VALUE", help=SET_HELP)
@click.option(
    "--tensorboard", "tensorboard", type=click.Path(file_okay=False), default=None, metavar="DIR", help=TB_HELP
)
@click.option(
    "--eval-episodes",
    type=int,
    default=None,
    help="Validation episodes per policy. [default: 2000; the Brax robots 50; 20 on gymnasium envs]",
)
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output directory.")
@click.option("--json", "as_json", is_flag=True, help="Print the evaluation as one JSON document (progress: stderr).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--force", is_flag=True, help="Start afresh: replace the training already in --out.")
def train(
    env_name,
    algo_name,
    lam,
    alpha,
    beta,
    steps,
    seeds,
    batch_size,
    n_envs,
    no_offset,
    curriculum_tau,
    env_kwargs,
    normalize_obs,
    async_envs,
    gamma,
    set_pairs,
    tensorboard,
    eval_episodes,
    out_dir,
    as_json,
    no_progress,
    force,
):
    """Train ALGO on ENV at every risk level x seed, in one vmapped program.

    Writes to --out: metrics.parquet (per iteration, level and seed),
    evaluation.json, policies/*.npz (checkpoints), training.npz (resume state).
    The same command again resumes an interrupted training, or reads back a
    finished one; --force starts afresh.
    """
    from rewardrisk import envs
    from rewardrisk.experiments.runs import train_and_evaluate

    env_name = envs.canonical(env_name)
    algo, levels = risk_levels(algo_name, lam, alpha, beta)
    if seeds < 1:
        raise RewardRiskError(f"--seeds must be >= 1, got {seeds}")
    if eval_episodes is not None and eval_episodes < 1:  # None: the env's (`evaluation.EvaluationSettings`)
        raise RewardRiskError(f"--eval-episodes must be >= 1, got {eval_episodes}")
    overrides = {
        k: v
        for k, v in dict(total_steps=steps, batch_size=batch_size, n_envs=n_envs, curriculum_tau=curriculum_tau).items()
        if v is not None
    }
    if no_offset:
        overrides["offset"] = False
    if env_kwargs is not None:
        overrides["env_kwargs"] = json_object(env_kwargs, "--env-kwargs")
    if normalize_obs:
        overrides["normalize_obs"] = True
    if async_envs:
        overrides["vectorization"] = "async"
    overrides = routed_settings(algo.name, settings(set_pairs, gamma), overrides)
    rows = train_and_evaluate(
        env_name,
        algo.name,
        levels,
        range(seeds),
        out_dir,
        overrides=overrides,
        eval_episodes=eval_episodes,
        progress=not no_progress,
        force=force,
        echo=lambda line: click.echo(line, err=True),
        tensorboard=tensorboard,
    )
    if as_json:
        click.echo(json.dumps(rows, indent=2))
    else:
        # mu*'s objective and the training policy's exact one are in evaluation.json; mu* and the gap show
        hidden = ("stochastic_optimum", "stochastic_exact_objective")
        print_rows(rows, algo.risk_param, f"{algo.name} on {env_name}: deterministic policies ({out_dir})", hidden)


@cli.command()
@click.option("--env", "env_name", required=True, help=ENV_HELP)
@click.option("--algo", "algo_name", required=True, help=ALGO_HELP + " (its objective is what counts)")
@click.option("--lam", type=float, multiple=True, help="Mean-RMAD level(s).")
@click.option("--alpha", type=float, multiple=True, help="RCVaR level(s) in (0, 1].")
@click.option("--beta", type=float, multiple=True, help="Mean-Volatility level(s).")
@click.option("--episodes", type=int, default=20_000, show_default=True, help="Monte Carlo episodes per fixed policy.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def optimum(env_name, algo_name, lam, alpha, beta, episodes, as_json):
    """The best fixed policy per risk level (brute force, docs/math.md §6)."""
    from rewardrisk import envs
    from rewardrisk.evaluation.optimum import optimum as brute_force

    env_name = envs.canonical(env_name)
    algo, levels = risk_levels(algo_name, lam, alpha, beta)
    algo.check_levels(levels)
    if episodes < 1:
        raise RewardRiskError(f"--episodes must be >= 1, got {episodes}")
    result = brute_force(env_name, algo.name, levels, n_episodes=episodes)
    if as_json:
        click.echo(json.dumps({k: v for k, v in result.items() if k != "values"} | {"values": result["values"]}))
    else:
        print_rows(
            result["optimum"], algo.risk_param, f"optimum of {algo.objective_name} on {env_name} over fixed policies"
        )


@cli.command()
@click.option("--algo", "algo_name", default=None, help=ALGO_HELP + " [default: every policy update's fields]")
@click.option("--json", "as_json", is_flag=True, help="Print JSON: {name: {type, default, applies_to}}.")
def hyperparams(algo_name, as_json):
    """The names --set, Agent(...) and a config's [train] table take, with their types and defaults
    (the paper's presets change some per env: docs/math.md §6)."""
    import dataclasses

    from rewardrisk.rl import SETTINGS
    from rewardrisk.training import TrainConfig
    from rewardrisk.training.config import TRAIN_FIELDS, TRAIN_HINTS, update_of

    if algo_name is not None:
        from rewardrisk.rl import get_algorithm

        get_algorithm(algo_name)  # an unknown name lists the algorithms
    wanted = [update_of(algo_name)] if algo_name else list(SETTINGS)
    defaults = TrainConfig(env="bandit", algo="ppo")
    rows = {
        name: {"type": _type_name(TRAIN_HINTS[name]), "default": getattr(defaults, name), "applies_to": "all"}
        for name in TRAIN_FIELDS
        if name != "total_steps"
    }
    for update in wanted:
        if update is None:
            continue
        for field in dataclasses.fields(SETTINGS[update]):
            row = {"type": _type_name(field.type), "default": field.default, "applies_to": update}
            if field.name in rows:  # both policy updates have it (the same default)
                rows[field.name]["applies_to"] += f", {update}"
            else:
                rows[field.name] = row
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    width = max(map(len, rows))
    click.echo(f"{'name':<{width}}  {'type':<14} {'default':<12} applies to")
    for name, row in rows.items():
        click.echo(f"{name:<{width}}  {row['type']:<14} {row['default']!s:<12} {row['applies_to']}")


def _type_name(hint) -> str:
    text = hint if isinstance(hint, str) else getattr(hint, "__name__", str(hint))
    return str(text).replace("typing.", "").replace("NoneType", "None")


def _write_tensorboard(out_dir, directory) -> None:
    if directory is None:
        return
    from rewardrisk.experiments.store import ResultsStore

    n = ResultsStore(out_dir).write_tensorboard(directory)
    click.echo(f"tensorboard: {n} runs -> {directory}", err=True)


def _default_out(config) -> str:
    return f"results/{config.name}" + (f"-{config.profile}" if config.profile else "")


def _run_sweep(
    config_name,
    profile,
    *,
    out_dir,
    jobs,
    force,
    no_progress,
    fail_fast,
    gamma,
    set_pairs,
    tensorboard,
    backend="local",
    ray=None,
):
    """What `sweep` and `reproduce` run: the keywords are `_SWEEP_OPTIONS`' values (and sweep's --backend
    ones, `ray` a `RayOptions`)."""
    from rewardrisk.experiments.config import load_config
    from rewardrisk.experiments.sweep import sweep as run_sweep

    config = load_config(config_name, profile)
    if set_pairs or gamma is not None:
        config = config.with_settings(settings(set_pairs, gamma))
    if jobs < 1:
        raise RewardRiskError(f"--jobs must be >= 1, got {jobs}")
    out_dir = out_dir or _default_out(config)
    n_runs = sum(max(len(g.levels), 1) for g in config.algorithms) * len(config.seeds)
    click.echo(
        f"sweep {config.name}"
        + (f" (profile {config.profile})" if config.profile else "")
        + f": {len(config.algorithms)} algorithms, {n_runs} runs on {config.env} -> {out_dir}",
        err=True,
    )
    index = run_sweep(
        config,
        out_dir,
        jobs=jobs,
        force=force,
        progress=not no_progress,
        echo=lambda line: click.echo(line, err=True),
        backend=backend,
        ray=ray,
        fail_fast=fail_fast,
    )
    _write_tensorboard(out_dir, tensorboard)
    return out_dir, index


_SWEEP_OPTIONS = [
    click.option(
        "--out",
        "out_dir",
        type=click.Path(file_okay=False),
        default=None,
        help="Results directory. [default: results/NAME[-PROFILE]]",
    ),
    click.option(
        "--jobs",
        type=int,
        default=1,
        show_default=True,
        help="Algorithm groups trained in parallel processes (one core each).",
    ),
    click.option("--force", is_flag=True, help="Start afresh: replace the results directory's sweep."),
    click.option("--no-progress", is_flag=True, help="No progress display."),
    click.option(
        "--fail-fast",
        is_flag=True,
        help="Stop at the first run whose env fails (or meets a non-finite number). [default: mark it failed in "
        "the index and train the others]",
    ),
    click.option(
        "--gamma", type=float, default=None, help="Discount factor of every algorithm. [default: the config's]"
    ),
    click.option(
        "--set",
        "set_pairs",
        multiple=True,
        metavar="KEY=VALUE",
        help=SET_HELP + " Every algorithm that has KEY takes it.",
    ),
    click.option(
        "--tensorboard", "tensorboard", type=click.Path(file_okay=False), default=None, metavar="DIR", help=TB_HELP
    ),
]


def _sweep_options(f):
    for option in reversed(_SWEEP_OPTIONS):
        f = option(f)
    return f


@cli.command()
@click.argument("config_name", metavar="CONFIG")
@click.option("--profile", default=None, help="A profile of the config (e.g. quick).")
@_sweep_options
@click.option(
    "--backend",
    type=click.Choice(["local", "ray"]),
    default="local",
    show_default=True,
    help="local: this machine's processes (--jobs); ray: one Ray task per unit of work (docs/cluster.md).",
)
@click.option(
    "--address",
    default=None,
    help="--backend ray: the cluster to join (auto, or HOST:PORT). [default: a local Ray on this machine]",
)
@click.option(
    "--max-parallel", type=int, default=None, help="--backend ray: tasks running at once. [default: the cluster's CPUs]"
)
@click.option(
    "--runs-per-task",
    type=int,
    default=None,
    help="--backend ray: runs of a JAX env's group in one task. [default: spread so that every task slot has work]",
)
@click.option(
    "--devices-per-task",
    type=int,
    default=1,
    show_default=True,
    help="--backend ray: JAX devices a task holds (CPU cores, or GPUs where the cluster has them).",
)
@click.option(
    "--storage",
    type=click.Path(file_okay=False),
    default=None,
    metavar="DIR",
    help="--backend ray: a directory every node shares for the tasks' checkpoints. [default: sent to the driver]",
)
@click.option(
    "--checkpoint-every",
    type=int,
    default=5,
    show_default=True,
    help="--backend ray: iterations between a task's checkpoints (a lost node costs at most this many).",
)
def sweep(
    config_name,
    profile,
    backend,
    address,
    max_parallel,
    runs_per_task,
    devices_per_task,
    storage,
    checkpoint_every,
    **sweep_options,
):
    """Run every (algorithm, risk level, seed) of CONFIG (a .toml file or a bundled name).

    Resumes an interrupted sweep in the same --out: finished runs are kept, an
    unfinished group restarts from its last checkpoint.
    """
    from rewardrisk.experiments.ray_backend import RayOptions

    given = (address, max_parallel, runs_per_task, storage)
    if backend != "ray" and (any(v is not None for v in given) or devices_per_task != 1 or checkpoint_every != 5):
        raise RewardRiskError("--address, --max-parallel and the other Ray options apply to --backend ray")
    ray = RayOptions(address, max_parallel, runs_per_task, devices_per_task, storage, checkpoint_every)
    out_dir, index = _run_sweep(
        config_name, profile, backend=backend, ray=ray if backend == "ray" else None, **sweep_options
    )
    print_summary(index, f"sweep results ({out_dir}/index.csv)")


PLOT_HELP = (
    "Draw figures of a sweep into RESULTS_DIR/figures (PNG, PDF, and each one's numbers as JSON); "
    "`all`: every figure its env has.\n\n\b\n"
    + "\n".join(f"{name:<16} {spec.summary}" for name, spec in figures.FIGURES.items())
)


@cli.command(help=PLOT_HELP)
@click.argument("kind", type=click.Choice(["all", *figures.NAMES]))
@click.argument("results_dir", type=click.Path(file_okay=False))
def plot(kind, results_dir):
    from rewardrisk.experiments.figures.render import plot as draw

    for path in draw(kind, results_dir):
        click.echo(str(path))


@cli.command()
@click.argument("results_dir", type=click.Path(file_okay=False))
@click.option("--level", type=float, default=None, help="Only the runs at this risk level. [default: every run]")
@click.option("--seed", type=int, default=None, help="Only the runs of this seed. [default: every run]")
@click.option("--episode", type=int, default=0, show_default=True, help="Which seeded evaluation episode to film.")
@click.option("--frames", "n_frames", type=int, default=8, show_default=True, help="Frames in the filmstrip.")
@click.option("--format", "fmt", type=click.Choice(["gif", "mp4"]), default="gif", help=FORMAT_HELP)
@click.option("--out", "out_dir", type=click.Path(file_okay=False), help="Output directory. [default: DIR/render]")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def render(results_dir, no_progress, **options):
    """Film trained robots: for each run of RESULTS_DIR (a train --out or sweep directory), one
    seeded episode of its deterministic policy as a filmstrip (PNG) and an animation in real time
    (GIF, or MP4), rendered offscreen (the paper's Figures 9-10)."""
    from rewardrisk.experiments.gait import render_runs

    written = render_runs(results_dir, progress=not no_progress, **options)
    for path in written:
        click.echo(str(path))


@cli.command()
@click.argument("results_dir", type=click.Path(file_okay=False))
@click.option("--tolerance", type=float, default=0.02, show_default=True, help="Gap counted as reaching the optimum.")
def report(results_dir, tolerance):
    """Write RESULTS_DIR/report.html: a self-contained page of tables and figures."""
    from rewardrisk.experiments.report import write_report

    click.echo(str(write_report(results_dir, tolerance)))


@cli.command()
@click.argument("name")
@click.option("--quick", is_flag=True, help="The config's quick profile: a reduced budget.")
@click.option("--profile", default=None, help="Another profile of the config (--quick is --profile quick).")
@_sweep_options
def reproduce(name, quick, profile, **sweep_options):
    """Sweep + evaluation + optimum + figures + report for NAME: a bundled experiment
    (bandit, noisy-point-reacher, bridge, ...) or the path to your own .toml config."""
    from rewardrisk.experiments.config import resolve
    from rewardrisk.experiments.report import write_report

    if quick and profile not in (None, "quick"):
        raise RewardRiskError(f"--quick is --profile quick; it cannot be combined with --profile {profile}")
    profile = "quick" if quick else profile
    resolve(name)  # an unknown name lists the bundled experiments
    out_dir, index = _run_sweep(name, profile, **sweep_options)
    path = write_report(out_dir)
    suffix = f" ({profile})" if profile else ""
    print_summary(index, f"{experiment_title(name)}{suffix}: trained deterministic policies vs the optimum")
    click.echo(f"report: {path}")
