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

EXIT_USAGE = 2


def _alpha(ctx, param, values):
    for a in values:
        if not 0 < a <= 1:
            raise click.BadParameter(f"must lie in (0, 1], got {a}", param=param)
    return values


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rewardrisk")
def cli():
    """Risk-averse RL with reward-based coherent risk measures."""


@cli.command()
@click.argument("file", required=False, type=click.Path(dir_okay=False))
@click.option("--example", is_flag=True, help="Use the bundled example reward file instead of FILE.")
@click.option("--gamma", type=float, required=True, help="Discount in (0, 1).")
@click.option("--alpha", "alphas", type=float, multiple=True, callback=_alpha,
              help="Risk level(s) for RVaR/RCVaR, in (0, 1]; repeat for several. [default: 0.05 0.1 0.25 0.5 1]")
@click.option("--lam", type=float, default=0.5, show_default=True, help="Mean-RMAD / Mean-MAD weight, >= 0 (coherent up to 1/2).")
@click.option("--beta", type=float, default=1.0, show_default=True, help="Volatility / variance weight, >= 0.")
@click.option("--theta", type=float, default=1.0, show_default=True, help="Entropic risk aversion, > 0.")
@click.option("--horizon", type=int, default=None, help="Task horizon T; shorter episodes terminated. [default: longest episode]")
@click.option("--absorbing-reward", type=float, default=None,
              help="Reward paid after termination until the horizon (SPEC 1 absorbing tail).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
def measure(file, example, gamma, alphas, lam, beta, theta, horizon, absorbing_reward, as_json):
    """Every reward- and return-based risk measure of FILE.

    FILE is CSV or Parquet in long format with columns episode, step, reward.
    """
    from rewardrisk.reward_files import read_reward_file
    from rewardrisk.summary import DEFAULT_ALPHAS, measure_episodes

    if example == (file is not None):
        raise RewardRiskError("give either FILE or --example")
    if horizon is not None and horizon < 1:
        raise RewardRiskError(f"--horizon must be >= 1, got {horizon}")
    path = resources.files("rewardrisk") / "data" / "example_rewards.csv" if example else file
    batch = read_reward_file(path, horizon=horizon)
    alphas = alphas or DEFAULT_ALPHAS
    out = measure_episodes(batch.rewards, gamma, lengths=batch.lengths, horizon=horizon,
                           absorbing_reward=absorbing_reward, alphas=alphas, lam=lam, beta=beta, theta=theta)
    info = {"file": str(path), "episodes": batch.n_episodes, "steps": batch.n_steps, "gamma": gamma,
            "lam": lam, "beta": beta, "theta": theta, "alphas": list(alphas),
            "horizon": horizon if horizon is not None else int(batch.rewards.shape[1]),
            "absorbing_reward": absorbing_reward}
    if as_json:
        click.echo(json.dumps({**out, "parameters": info}, indent=2))
    else:
        _print_table(out, info)


def _print_table(out: dict, info: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    from rewardrisk.summary import REWARD_MEASURES, RETURN_MEASURES

    console = Console()
    console.print(f"[bold]{info['file']}[/]: {info['episodes']} episodes, {info['steps']} steps, "
                  f"gamma={info['gamma']:g}, horizon={info['horizon']}, lam={info['lam']:g}, "
                  f"beta={info['beta']:g}, theta={info['theta']:g}")
    for title, names in (("reward-based, occupancy-weighted", REWARD_MEASURES),
                         ("return-based, per episode", RETURN_MEASURES)):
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
    """Entry point: one clear line and exit 2 on bad input, no traceback."""
    warnings.simplefilter("default", CoherenceWarning)
    warnings.showwarning = _show_warning
    try:
        cli.main(args=argv, prog_name="rewardrisk", standalone_mode=False)
    except RewardRiskError as err:
        click.echo(f"error: {err}", err=True)
        return EXIT_USAGE
    except click.exceptions.Exit as exit_:
        return exit_.exit_code
    except click.ClickException as err:
        click.echo(f"error: {err.format_message()}", err=True)
        return EXIT_USAGE
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return 130
    return 0


def _show_warning(message, category, filename, lineno, file=None, line=None):
    click.echo(f"warning: {message}", err=True)


if __name__ == "__main__":
    sys.exit(main())
