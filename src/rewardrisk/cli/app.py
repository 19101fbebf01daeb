"""The `rewardrisk` command group and what its commands share: option checks, the compile
cache, the env and algorithm help texts."""

from __future__ import annotations

import json

import click

from rewardrisk.errors import RewardRiskError

EXIT_USAGE = 2


def alpha_levels(ctx, param, values):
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
        from rewardrisk.compute.devices import use_cpu_devices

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


SET_HELP = (
    "A hyper-parameter KEY=VALUE (repeatable): a TrainConfig field or a field of the algorithm's policy update, "
    "e.g. --set learning_rate=1e-4 --set n_epochs=5; `rewardrisk hyperparams` lists them."
)


def settings(pairs, gamma=None) -> dict:
    """--set KEY=VALUE pairs (and --gamma) -> {key: value}; a VALUE is read as JSON (numbers, true,
    false, null, lists), else kept as the text (`vectorization=async`)."""
    out: dict = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise RewardRiskError(f"--set takes KEY=VALUE, got {pair!r}")
        if key in out:
            raise RewardRiskError(f"--set {key} is given twice")
        try:
            out[key] = json.loads(text, parse_constant=_not_a_number)
        except (json.JSONDecodeError, ValueError):
            out[key] = text.strip()
    if gamma is not None:
        if "gamma" in out:
            raise RewardRiskError("give --gamma or --set gamma=..., not both")
        out["gamma"] = gamma
    return out


def _not_a_number(text: str):
    raise ValueError(text)  # NaN and Infinity stay text: no hyper-parameter takes them


def routed_settings(algo_name: str, given: dict, options: dict) -> dict:
    """`settings` as overrides of `algo_name`'s config (`settings_overrides`); `options` are what other
    flags already set (each name once; total_steps is --steps')."""
    from rewardrisk.training.config import settings_overrides

    for key in given:
        if key in options:
            raise RewardRiskError(f"--set {key}: already given by its own option")
    return {**options, **settings_overrides(algo_name, given, "--set", exclude=("total_steps",))}


def json_object(text: str, option: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise RewardRiskError(f"{option} must be a JSON object, e.g. '{{\"k\": 1}}': {err}") from None
    if not isinstance(value, dict):
        raise RewardRiskError(f"{option} must be a JSON object, got {type(value).__name__}")
    return value


def risk_levels(algo_name: str, lam, alpha, beta):
    """The algorithm and the levels of its one risk parameter, from --lam/--alpha/--beta
    (None for a risk-neutral one)."""
    from rewardrisk.rl import get_algorithm

    algo = get_algorithm(algo_name)
    levels = algo.levels(lam or None, alpha or None, beta or None, spelling="--{}")
    return algo, None if levels is None else list(levels)


ENV_HELP = (
    "Environment: bandit, point-reacher, noisy-point-reacher, garden, bridge (JAX); trading-spy, "
    "trading-eurusd, or trading:PATH for a price file (real prices); hopper-brax, walker-brax (noisy "
    'robots in JAX, --env-kwargs \'{"backend": "mjx"}\' for another Brax backend); hopper, walker, '
    "hopper-mujoco, walker-mujoco (noisy robots on the host); brax:NAME, gymnax:ID for any Brax or gymnax "
    "env in the compiled path (--env-kwargs '{\"episode_length\": 500}', '{\"params\": {...}}'); or gym:ID "
    "for any installed gymnasium id, gym:MODULE:ID for one your module registers."
)
ALGO_HELP = (
    "Algorithm: ppo, trpo, rmad-ppo, rmad-trpo, rcvar-ppo, rcvar-trpo, trvo, mvpi-ppo, or any other "
    "objective x policy update, e.g. mean-sqrt-semi-volatility-ppo."
)
