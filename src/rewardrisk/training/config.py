"""`TrainConfig`: everything one training run needs, as plain data (JSON in checkpoints)."""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any

import numpy as np

from rewardrisk import envs
from rewardrisk.errors import RewardRiskError, check_alpha, check_gamma
from rewardrisk.risk.objectives import LINE_SEARCHES
from rewardrisk.rl import get_algorithm
from rewardrisk.rl.ppo import PPOConfig
from rewardrisk.rl.trpo import TRPOConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: str
    algo: str
    total_steps: int = 100_000
    batch_size: int = 1000
    n_envs: int | None = None  # default: batch / horizon (whole episodes per batch) when it divides
    gamma: float | None = None  # default: the env's
    gae_lambda: float = 0.95
    log_std_init: float = 0.0
    trainable_std: bool = True
    mean_bias: float = 0.0
    ppo: PPOConfig = PPOConfig()
    trpo: TRPOConfig = TRPOConfig()
    offset: bool = True  # RCVaR: R~ = rho - (r - rho)_- / alpha (False: without rho)
    curriculum_tau: float | None = None  # RCVaR alpha curriculum half-life, fixed (docs/math.md §3.3)
    curriculum_scale: float | None = None  # ... or tau = scale (1 - alpha) per target alpha (the paper's)
    metric_alpha: float = 0.1  # RCVaR reported in the metrics of non-RCVaR algorithms
    surrogate_weights: str = "uniform"  # "occupancy": the surrogates weight step k by gamma^k (docs/math.md §4.0)
    rmad_line_search: str = "bound"  # RMAD-TRPO's line search: the paper's bound, or "first-order" (§4.1)
    env_kwargs: dict = dataclasses.field(default_factory=dict)  # keyword arguments of envs.make
    normalize_obs: bool = False  # host envs: running mean/std observation normalisation
    vectorization: str = "sync"  # host envs: "sync" (this process) or "async" (one subprocess per env)

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def with_overrides(
        self,
        overrides: Mapping[str, Any],
        *,
        where: str = "",
        flat: bool = False,
        unknown: str = "key",
        exclude: tuple[str, ...] = (),
    ) -> TrainConfig:
        """This config with `overrides` applied, each name and value checked first.

        The one router of hyper-parameters, for the TOML loader, the CLI and `Agent`.

        Args:
          overrides: TrainConfig fields (env and algo excepted), optimiser tables
            (`ppo = {...}`, `trpo = {...}`), and with `flat` the fields of this algorithm's own
            optimiser by their names (`clip=0.1` for a PPO algorithm, `max_kl=0.02` for a TRPO one).
            `env_kwargs` adds to the config's own (a preset's backend stays unless overridden).
          where: how the caller's user names the table, for the errors ("train", "algorithms.x.train").
          flat: accept the optimiser's fields by their own names.
          unknown: what an unknown name is called in its error ("key", "hyper-parameter").
          exclude: fields the caller sets another way (a TOML file's top-level total_steps).

        Returns:
          The new config; `validate_config` checks the ranges.
        """
        optimiser = optimiser_of(self.algo)
        prefix = f"{where}." if where else ""
        fields = [f for f in TRAIN_FIELDS if f not in exclude]
        valid = fields + (list(OPTIMISER_FIELDS[optimiser]) if flat and optimiser else [])
        changes: dict[str, Any] = {}
        nested: dict[str, dict[str, Any]] = {}
        checks: list[tuple[str, Any, Any]] = []  # (the user's name for it, value, annotated type)
        for name, value in overrides.items():
            if flat and optimiser and name in OPTIMISER_FIELDS[optimiser] and name not in fields:
                nested.setdefault(optimiser, {})[name] = value
                checks.append((name, value, OPTIMISER_HINTS[optimiser][name]))
            elif name in OPTIMISER_FIELDS and isinstance(value, type(getattr(self, name))):
                changes[name] = value  # a whole PPOConfig / TRPOConfig
            elif name in OPTIMISER_FIELDS:
                if not isinstance(value, Mapping):
                    raise RewardRiskError(f"{prefix}{name} must be a table, got {value!r}")
                for sub, v in value.items():
                    if sub not in OPTIMISER_FIELDS[name]:
                        valid_sub = ", ".join(OPTIMISER_FIELDS[name])
                        raise RewardRiskError(f"unknown key in {prefix}{name} {sub!r}; valid: {valid_sub}")
                    checks.append((f"{prefix}{name}.{sub}", v, OPTIMISER_HINTS[name][sub]))
                nested.setdefault(name, {}).update(value)
            elif name in fields:
                changes[name] = value
                checks.append((f"{prefix}{name}", value, TRAIN_HINTS[name]))
            else:
                in_where = f" in {where}" if where else ""
                raise RewardRiskError(f"unknown {unknown}{in_where} {name!r}; valid: {', '.join(valid)}")
        for label, value, hint in checks:
            check_value(label, value, hint)
        if "env_kwargs" in changes:
            changes["env_kwargs"] = {**self.env_kwargs, **changes["env_kwargs"]}
        for section, values in nested.items():
            changes[section] = dataclasses.replace(getattr(self, section), **values)
        return self.replace(**changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        data = dict(data)
        data["ppo"] = PPOConfig(**data.get("ppo", {}))
        data["trpo"] = TRPOConfig(**data.get("trpo", {}))
        return cls(**data)


TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name not in ("env", "algo"))
OPTIMISER_FIELDS = {
    "ppo": tuple(f.name for f in dataclasses.fields(PPOConfig)),
    "trpo": tuple(f.name for f in dataclasses.fields(TRPOConfig)),
}


def optimiser_of(algo: str) -> str | None:
    """The optimiser ("ppo" or "trpo") of algorithm `algo`, None for a name outside the table."""
    try:
        return get_algorithm(algo).optimiser
    except RewardRiskError:
        return None


TRAIN_HINTS = typing.get_type_hints(TrainConfig)
OPTIMISER_HINTS = {"ppo": typing.get_type_hints(PPOConfig), "trpo": typing.get_type_hints(TRPOConfig)}


def check_value(where: str, value, hint) -> None:
    """`value` must be of the field's annotated type (an int passes for a float; None where the
    field is optional); otherwise one clear error naming `where`."""
    options = typing.get_args(hint) if typing.get_origin(hint) in (types.UnionType, typing.Union) else (hint,)
    if value is None and type(None) in options:
        return
    kinds = [k for k in options if k is not type(None)]
    for kind in kinds:
        if kind is bool and isinstance(value, (bool, np.bool_)):
            return
        if kind is int and isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            return
        if kind is float and isinstance(value, (int, float, np.number)) and not isinstance(value, bool):
            return
        if kind is str and isinstance(value, str):
            return
        if (kind is dict or typing.get_origin(kind) is dict) and isinstance(value, Mapping):
            return
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", dict: "a table"}
    wanted = " or ".join(names.get(typing.get_origin(k) or k, getattr(k, "__name__", str(k))) for k in kinds)
    raise RewardRiskError(f"{where} must be {wanted}{' or none' if type(None) in options else ''}, got {value!r}")


VECTORIZATIONS = ("sync", "async")
SURROGATE_WEIGHTS = ("uniform", "occupancy")


def validate_config(config: TrainConfig, env=None) -> None:
    """Raises RewardRiskError naming the first bad field; `env` stands in for config.env when given."""
    env = env if env is not None else envs.make(config.env, **config.env_kwargs)
    if config.vectorization not in VECTORIZATIONS:
        raise RewardRiskError(f"vectorization must be one of {', '.join(VECTORIZATIONS)}, got {config.vectorization!r}")
    if config.normalize_obs and not env.normalizable_observations:
        raise RewardRiskError(
            f"normalize_obs applies to gymnasium envs; {config.env} is a JAX env with bounded observations"
        )
    if config.surrogate_weights not in SURROGATE_WEIGHTS:
        raise RewardRiskError(
            f"surrogate_weights must be one of {', '.join(SURROGATE_WEIGHTS)}, got {config.surrogate_weights!r}"
        )
    if config.rmad_line_search not in LINE_SEARCHES:
        raise RewardRiskError(
            f"rmad_line_search must be one of {', '.join(LINE_SEARCHES)}, got {config.rmad_line_search!r}"
        )
    get_algorithm(config.algo)
    for name in ("total_steps", "batch_size"):
        if getattr(config, name) < 1:
            raise RewardRiskError(f"{name} must be >= 1, got {getattr(config, name)}")
    if config.n_envs is not None and not 1 <= config.n_envs <= config.batch_size:
        raise RewardRiskError(f"n_envs must lie in [1, batch_size={config.batch_size}], got {config.n_envs}")
    if config.gamma is not None:
        check_gamma(config.gamma)
    for name in ("curriculum_tau", "curriculum_scale"):
        if getattr(config, name) is not None and getattr(config, name) <= 0:
            raise RewardRiskError(f"{name} must be > 0, got {getattr(config, name)}")
    check_alpha(config.metric_alpha, "metric_alpha")
    for section, fields in (
        ("ppo", ("n_epochs", "minibatch_size")),
        ("trpo", ("cg_iters", "line_search_steps", "vf_iters", "minibatch_size", "fvp_subsample")),
    ):
        for name in fields:
            value = getattr(getattr(config, section), name)
            if not isinstance(value, int) or value < 1:
                raise RewardRiskError(f"{section}.{name} must be a whole number >= 1, got {value!r}")
