"""`rewardrisk measure`: every risk measure of a reward file."""

from __future__ import annotations

import json
from importlib import resources

import click

from rewardrisk.cli.app import alpha_levels, cli
from rewardrisk.cli.tables import print_table
from rewardrisk.errors import RewardRiskError


@cli.command()
@click.argument("file", required=False, type=click.Path(dir_okay=False, allow_dash=True))
@click.option("--example", is_flag=True, help="Use the bundled example reward file instead of FILE.")
@click.option("--gamma", type=float, default=None, help="Discount in (0, 1). [required]")
@click.option(
    "--alpha",
    "alphas",
    type=float,
    multiple=True,
    callback=alpha_levels,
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
    help="Reward paid after termination until the horizon (docs/math.md §1.2, the absorbing tail).",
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
    path = str(resources.files("rewardrisk") / "data" / "example_rewards.csv") if example else file
    if path == "-":
        path = "<stdin>"
        batch = read_reward_stream(click.get_text_stream("stdin"), path, horizon=horizon)  # type: ignore[operator]  # click types it loosely
    else:
        batch = read_reward_file(path, horizon=horizon)  # a missing file is reported before a missing --gamma
    if gamma is None:
        raise RewardRiskError("missing option --gamma: the discount, in (0, 1)")
    # measure_episodes' options, and (as given, but for the resolved horizon) the parameters reported
    options = dict(
        lam=lam,
        beta=beta,
        theta=theta,
        alphas=alphas or DEFAULT_ALPHAS,
        horizon=horizon,
        absorbing_reward=absorbing_reward,
    )
    out = measure_episodes(batch.rewards, gamma, lengths=batch.lengths, **options)
    info = {
        "file": str(path),
        "episodes": batch.n_episodes,
        "steps": batch.n_steps,
        "gamma": gamma,
        **options,
        "alphas": list(options["alphas"]),
        "horizon": horizon if horizon is not None else int(batch.rewards.shape[1]),
    }
    if as_json:
        click.echo(json.dumps({**out, "parameters": info}, indent=2))
    else:
        print_table(out, info)
