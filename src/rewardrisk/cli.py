"""The `rewardrisk` command line.

Every user error (bad parameter, bad file) prints one line `error: ...` on
stderr and exits with status 2; nothing is written.
"""

from __future__ import annotations

import json
import sys
import warnings
from importlib import resources

import click

from rewardrisk.errors import CoherenceWarning, RewardRiskError
from rewardrisk.experiments import figures  # the registry alone: no matplotlib

EXIT_USAGE = 2


def _alpha(ctx, param, values):
    for a in values:
        if not 0 < a <= 1:
            raise click.BadParameter(f"must lie in (0, 1], got {a}", param=param)
    return values


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rewardrisk")
@click.option(
    "--no-cache",
    is_flag=True,
    help="Compile afresh: bypass the on-disk cache of compiled programs (REWARDRISK_CACHE_DIR, "
    "default ~/.cache/rewardrisk/jax).",
)
@click.option(
    "--devices",
    type=click.IntRange(min=1),
    default=None,
    help="JAX devices to split the CPU into; the runs of one training are spread over them. "
    "[default: one per available core]",
)
@click.pass_context
def cli(ctx, no_cache, devices):
    """Risk-averse RL with reward-based coherent risk measures."""
    if not no_cache:
        _enable_compile_cache()
    if ctx.invoked_subcommand in TRAINING_COMMANDS:  # the others never load the training stack
        from rewardrisk.training.devices import use_cpu_devices

        use_cpu_devices(devices)


TRAINING_COMMANDS = {"train", "sweep", "reproduce"}


def compile_cache_dir():
    import os
    from pathlib import Path

    if os.environ.get("REWARDRISK_CACHE_DIR"):
        return Path(os.environ["REWARDRISK_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "rewardrisk" / "jax"


def _enable_compile_cache() -> None:
    """JAX's persistent compilation cache, keyed by the program, the compiler and its options: a
    repeated command loads its compiled programs instead of compiling them again."""
    import os

    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):  # the user's own choice stands
        return
    directory = compile_cache_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # no cache then, not an error: it only saves time
    if not os.access(directory, os.W_OK):
        return
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@cli.command()
@click.argument("file", required=False, type=click.Path(dir_okay=False, allow_dash=True))
@click.option("--example", is_flag=True, help="Use the bundled example reward file instead of FILE.")
@click.option("--gamma", type=float, default=None, help="Discount in (0, 1). [required]")
@click.option(
    "--alpha",
    "alphas",
    type=float,
    multiple=True,
    callback=_alpha,
    help="Risk level(s) for RVaR/RCVaR, in (0, 1]; repeat for several. [default: 0.05 0.1 0.25 0.5 1]",
)
@click.option(
    "--lam", type=float, default=0.5, show_default=True, help="Mean-RMAD / Mean-MAD weight, >= 0 (coherent up to 1/2)."
)
@click.option("--beta", type=float, default=1.0, show_default=True, help="Volatility / variance weight, >= 0.")
@click.option("--theta", type=float, default=1.0, show_default=True, help="Entropic risk aversion, > 0.")
@click.option(
    "--horizon", type=int, default=None, help="Task horizon T; shorter episodes terminated. [default: longest episode]"
)
@click.option(
    "--absorbing-reward",
    type=float,
    default=None,
    help="Reward paid after termination until the horizon (docs/math.md §1 absorbing tail).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
def measure(file, example, gamma, alphas, lam, beta, theta, horizon, absorbing_reward, as_json):
    """Every reward- and return-based risk measure of FILE.

    FILE is CSV or Parquet in long format with columns episode, step, reward;
    - reads CSV from standard input.
    """
    from rewardrisk.risk.reward_files import read_reward_file, read_reward_stream
    from rewardrisk.risk.summary import DEFAULT_ALPHAS, measure_episodes

    if example == (file is not None):
        raise RewardRiskError("give either FILE or --example")
    if horizon is not None and horizon < 1:
        raise RewardRiskError(f"--horizon must be >= 1, got {horizon}")
    path = resources.files("rewardrisk") / "data" / "example_rewards.csv" if example else file
    if path == "-":
        path = "<stdin>"
        batch = read_reward_stream(click.get_text_stream("stdin"), path, horizon=horizon)
    else:
        batch = read_reward_file(path, horizon=horizon)  # a missing file is reported before a missing --gamma
    if gamma is None:
        raise RewardRiskError("missing option --gamma: the discount, in (0, 1)")
    alphas = alphas or DEFAULT_ALPHAS
    out = measure_episodes(
        batch.rewards,
        gamma,
        lengths=batch.lengths,
        horizon=horizon,
        absorbing_reward=absorbing_reward,
        alphas=alphas,
        lam=lam,
        beta=beta,
        theta=theta,
    )
    info = {
        "file": str(path),
        "episodes": batch.n_episodes,
        "steps": batch.n_steps,
        "gamma": gamma,
        "lam": lam,
        "beta": beta,
        "theta": theta,
        "alphas": list(alphas),
        "horizon": horizon if horizon is not None else int(batch.rewards.shape[1]),
        "absorbing_reward": absorbing_reward,
    }
    if as_json:
        click.echo(json.dumps({**out, "parameters": info}, indent=2))
    else:
        _print_table(out, info)


def _json_object(text: str, option: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise RewardRiskError(f"{option} must be a JSON object, e.g. '{{\"k\": 1}}': {err}") from None
    if not isinstance(value, dict):
        raise RewardRiskError(f"{option} must be a JSON object, got {type(value).__name__}")
    return value


def _risk_levels(algo_name: str, lam, alpha, beta):
    """The one risk parameter the algorithm takes, from --lam/--alpha/--beta."""
    from rewardrisk.rl import get_algorithm

    algo = get_algorithm(algo_name)
    given = {name: list(v) for name, v in (("lam", lam), ("alpha", alpha), ("beta", beta)) if v}
    wrong = [f"--{name}" for name in given if name != algo.risk_param]
    if wrong:
        takes = f"--{algo.risk_param}" if algo.risk_param else "no risk parameter"
        raise RewardRiskError(f"algorithm {algo.name} takes {takes}, not {', '.join(wrong)}")
    return algo, given.get(algo.risk_param) if algo.risk_param else None


_ENV_HELP = (
    "Environment: bandit, point-reacher, noisy-point-reacher, garden, bridge (JAX); trading-spy, "
    "trading-eurusd, or trading:PATH for a price file (real prices); hopper-brax, walker-brax (noisy "
    'robots in JAX, --env-kwargs \'{"backend": "mjx"}\' for another Brax backend); hopper, walker, '
    "hopper-mujoco, walker-mujoco (noisy robots on the host); or gym:ID for any installed gymnasium id."
)
_ALGO_HELP = (
    "Algorithm: ppo, trpo, rmad-ppo, rmad-trpo, rcvar-ppo, rcvar-trpo, trvo, mvpi-ppo, or any other "
    "objective x optimiser, e.g. mean-sqrt-semi-volatility-ppo."
)


@cli.command()
@click.option("--env", "env_name", required=True, help=_ENV_HELP)
@click.option("--algo", "algo_name", required=True, help=_ALGO_HELP)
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
    algo, levels = _risk_levels(algo_name, lam, alpha, beta)
    if seeds < 1:
        raise RewardRiskError(f"--seeds must be >= 1, got {seeds}")
    default_episodes = envs.env_type(env_name).validation_episodes
    eval_episodes = eval_episodes if eval_episodes is not None else default_episodes
    if eval_episodes < 1:
        raise RewardRiskError(f"--eval-episodes must be >= 1, got {eval_episodes}")
    overrides = {
        k: v
        for k, v in dict(total_steps=steps, batch_size=batch_size, n_envs=n_envs, curriculum_tau=curriculum_tau).items()
        if v is not None
    }
    if no_offset:
        overrides["offset"] = False
    if env_kwargs is not None:
        overrides["env_kwargs"] = _json_object(env_kwargs, "--env-kwargs")
    if normalize_obs:
        overrides["normalize_obs"] = True
    if async_envs:
        overrides["vectorization"] = "async"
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
    )
    if as_json:
        click.echo(json.dumps(rows, indent=2))
    else:
        _print_rows(rows, algo.risk_param, f"{algo.name} on {env_name}: deterministic policies ({out_dir})")


@cli.command()
@click.option("--env", "env_name", required=True, help=_ENV_HELP)
@click.option("--algo", "algo_name", required=True, help=_ALGO_HELP + " (its objective is what counts)")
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
    algo, levels = _risk_levels(algo_name, lam, alpha, beta)
    algo.check_levels(levels)
    if episodes < 1:
        raise RewardRiskError(f"--episodes must be >= 1, got {episodes}")
    result = brute_force(env_name, algo.name, levels, n_episodes=episodes)
    if as_json:
        click.echo(json.dumps({k: v for k, v in result.items() if k != "values"} | {"values": result["values"]}))
    else:
        _print_rows(
            result["optimum"], algo.risk_param, f"optimum of {algo.objective_name} on {env_name} over fixed policies"
        )


def _default_out(config) -> str:
    return f"results/{config.name}" + (f"-{config.profile}" if config.profile else "")


def _run_sweep(
    config_name, profile, out_dir, jobs, force, no_progress, backend="local", address=None, max_parallel=None
):
    from rewardrisk.experiments.config import load_config
    from rewardrisk.experiments.sweep import sweep as run_sweep

    config = load_config(config_name, profile)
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
        address=address,
        max_parallel=max_parallel,
    )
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
def sweep(config_name, profile, out_dir, jobs, force, no_progress, backend, address, max_parallel):
    """Run every (algorithm, risk level, seed) of CONFIG (a .toml file or a bundled name).

    Resumes an interrupted sweep in the same --out: finished runs are kept, an
    unfinished group restarts from its last checkpoint.
    """
    out_dir, index = _run_sweep(config_name, profile, out_dir, jobs, force, no_progress, backend, address, max_parallel)
    _print_summary(index, f"sweep results ({out_dir}/index.csv)")


@cli.command()
@click.argument("kind", type=click.Choice(["all", *figures.NAMES]))
@click.argument("results_dir", type=click.Path(file_okay=False))
def plot(kind, results_dir):
    """Draw figures of a sweep into RESULTS_DIR/figures (PNG and PDF); `all`: every figure its env has.

    \b
    learning-curves  objective vs env steps, per algorithm and level
    comparison       every algorithm at its comparison level: J and RMAD vs env steps
    frontier         trained policies on the J-RMAD / J-volatility planes
    rcvar-alpha      RCVaR vs alpha of the trained policies
    histograms       occupancy-sampled rewards, RCVaR at alpha 0.1 and 0.5
    optimal-action   (bandit, point reachers) optimal action / speed vs risk level
    criteria         the fixed policies each criterion chooses over its levels
    fixed-policies   (garden, bridge) exact values of the fixed policies vs level
    layout           (garden, bridge) the grid, its key, the fixed policies' routes
    action-map       (trading) positions on each validation day
    """

    from rewardrisk.experiments.figures.render import plot as draw

    for path in draw(kind, results_dir):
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
def reproduce(name, quick, profile, out_dir, jobs, force, no_progress):
    """Sweep + evaluation + optimum + figures + report for NAME: a bundled experiment
    (bandit, noisy-point-reacher, bridge, ...) or the path to your own .toml config."""
    from rewardrisk.experiments.config import resolve
    from rewardrisk.experiments.report import write_report

    if quick and profile not in (None, "quick"):
        raise RewardRiskError(f"--quick is --profile quick; it cannot be combined with --profile {profile}")
    profile = "quick" if quick else profile
    resolve(name)  # an unknown name lists the bundled experiments
    out_dir, index = _run_sweep(name, profile, out_dir, jobs, force, no_progress)
    path = write_report(out_dir)
    suffix = f" ({profile})" if profile else ""
    _print_summary(index, f"{_experiment_title(name)}{suffix}: trained deterministic policies vs the optimum")
    click.echo(f"report: {path}")


def _experiment_title(name: str) -> str:
    from pathlib import Path

    return Path(name).stem if name.endswith(".toml") else name


def _print_summary(index, title: str) -> None:
    from rich.table import Table

    from rewardrisk.experiments.store import summary

    table = Table(title=title, title_justify="left")
    frame = summary(index)
    # the env's own columns: trading's share of flat positions, a robot's fall rate and forward velocity
    extra = [
        (label, column)
        for label, column in (("flat", "flat_share"), ("falls", "termination_rate"), ("velocity", "forward_velocity"))
        if column in frame
    ]
    for column in ("algo", "param", "level", "seeds", "trained", "std", "optimum", "gap") + tuple(
        label for label, _ in extra
    ):
        table.add_column(column, justify="left" if column in ("algo", "param") else "right")
    for _, row in frame.iterrows():
        table.add_row(
            row.algo,
            row.risk_param if isinstance(row.risk_param, str) else "-",
            f"{row.level:g}",
            str(row.seeds),
            _number(row.trained),
            _number(row.trained_std),
            _number(row.optimum),
            _number(row.gap),
            *(_number(row[column]) for _, column in extra),
        )
    _console().print(table)


def _console():
    """Rich output on stdout; not cut to 80 columns when stdout is a file or a pipe."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=250)


def _number(v) -> str:
    """4 decimals, or 3 significant digits for values too small for them (prices' differences)."""
    if v is None or v != v:
        return "-"
    return f"{v:.4f}" if v == 0 or abs(v) >= 0.01 else f"{v:.3g}"


def _print_rows(rows: list[dict], risk_param, title: str) -> None:
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    columns = [k for k in rows[0] if not isinstance(rows[0][k], (dict, list))]
    for c in columns:
        table.add_column(risk_param if c == "level" and risk_param else c, justify="right")
    for row in rows:
        table.add_row(*[f"{row[c]:.4g}" if isinstance(row[c], float) else str(row[c]) for c in columns])
    _console().print(table)


def _print_table(out: dict, info: dict) -> None:
    from rich.table import Table

    from rewardrisk.risk.summary import RETURN_MEASURES, REWARD_MEASURES

    console = _console()
    console.print(
        f"[bold]{info['file']}[/]: {info['episodes']} episodes, {info['steps']} steps, "
        f"gamma={info['gamma']:g}, horizon={info['horizon']}, lam={info['lam']:g}, "
        f"beta={info['beta']:g}, theta={info['theta']:g}"
    )
    for title, names in (
        ("reward-based, occupancy-weighted", REWARD_MEASURES),
        ("return-based, per episode", RETURN_MEASURES),
    ):
        table = Table(title=title, title_justify="left")
        table.add_column("measure")
        table.add_column("value", justify="right")
        for name in names:
            value = out[name]
            if isinstance(value, dict):
                for alpha, v in value.items():
                    table.add_row(f"{name}  alpha={alpha}", f"{v:.6g}")
            else:
                table.add_row(name, f"{value:.6g}")
        console.print(table)


def main(argv=None) -> int:
    """Entry point: one clear line and exit 2 on bad input or a failed write, no traceback;
    SIGINT / SIGTERM stop at the next safe point with every file complete (exit 130 / 143)."""
    from rewardrisk import interrupts

    warnings.simplefilter("default", CoherenceWarning)
    warnings.showwarning = _show_warning
    _shown.clear()
    try:
        with interrupts.graceful_signals():
            cli.main(args=argv, prog_name="rewardrisk", standalone_mode=False)
    except RewardRiskError as err:
        click.echo(f"error: {err}", err=True)
        return EXIT_USAGE
    except click.exceptions.Exit as exit_:
        return exit_.exit_code
    except click.ClickException as err:
        click.echo(f"error: {err.format_message()}", err=True)
        return EXIT_USAGE
    except (interrupts.Interrupted, click.exceptions.Abort, KeyboardInterrupt) as stop:
        click.echo("interrupted; the same command resumes", err=True)
        return stop.exit_status if isinstance(stop, interrupts.Interrupted) else 130
    except OSError as err:  # a file we read or write, outside the paths that report their own
        where = f"{err.filename}: " if err.filename else ""
        click.echo(f"error: {where}{err.strerror or err}", err=True)
        return EXIT_USAGE
    return 0


_shown: set[str] = set()


def _show_warning(message, category, filename, lineno, file=None, line=None):
    text = str(message)
    if text not in _shown:  # the same warning once per command
        _shown.add(text)
        click.echo(f"warning: {text}", err=True)


if __name__ == "__main__":
    sys.exit(main())
