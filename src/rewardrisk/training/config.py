"""`TrainConfig`: everything one training run needs, as plain data (JSON in checkpoints).

Its `update` holds the settings of the algorithm's own policy update only: a `PPOConfig` for a
PPO algorithm, a `TRPOConfig` for a TRPO one (the algorithm's defaults when not given). In
JSON it is one table with its type, `"update": {"type": "ppo", "clip": 0.2, ...}`.

Hyper-parameters reach a config one way, `TrainConfig.with_overrides`. Names given by their own
(`--set clip=0.1`) go where `setting_names` says: `route_settings` applies them to a sweep's configs
through it, `settings_overrides` spells them as the tables it reads (`train --set`, then `paper_config`).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rewardrisk import envs
from rewardrisk.errors import RewardRiskError, check_alpha, check_gamma
from rewardrisk.risk.objectives import LINE_SEARCHES
from rewardrisk.rl import SETTINGS, get_algorithm
from rewardrisk.rl.ppo import PPOConfig
from rewardrisk.rl.trpo import TRPOConfig

UpdateSettings = PPOConfig | TRPOConfig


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
    update: UpdateSettings | None = None  # the algorithm's policy update's settings; None: its defaults
    offset: bool = True  # RCVaR: R~ = rho - (r - rho)_- / alpha (False: without rho)
    curriculum_tau: float | None = None  # RCVaR alpha curriculum half-life, fixed (docs/math.md §3.3)
    curriculum_scale: float | None = None  # ... or tau = scale (1 - alpha) per target alpha (the paper's)
    metric_alpha: float = 0.1  # RCVaR reported in the metrics of non-RCVaR algorithms
    surrogate_weights: str = "uniform"  # "occupancy": the surrogates weight step k by gamma^k (docs/math.md §4.0)
    rmad_line_search: str = "first-order"  # RMAD-TRPO's line search: Mean-RMAD to first order, or "bound" (§4.1)
    env_kwargs: dict = dataclasses.field(default_factory=dict)  # keyword arguments of envs.make
    normalize_obs: bool = False  # host envs: running mean/std observation normalisation
    vectorization: str = "sync"  # host envs: "sync" (this process) or "async" (one subprocess per env)

    def __post_init__(self):
        name = update_of(self.algo)
        if name is None:  # a user's algorithm outside the table: the Trainer fills in its defaults
            return
        kind = SETTINGS[name]
        if self.update is None:
            object.__setattr__(self, "update", kind())  # frozen: set once, here
        elif not isinstance(self.update, kind):
            raise RewardRiskError(
                f"update: {self.algo} is a {name.upper()} algorithm and takes {kind.__name__} settings, "
                f"got {type(self.update).__name__}"
            )

    @property
    def update_name(self) -> str | None:
        """ "ppo" or "trpo": the policy update `update` configures (None while it is unknown)."""
        return update_of(self.algo) or next((n for n, k in SETTINGS.items() if isinstance(self.update, k)), None)

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def with_overrides(
        self,
        overrides: Mapping[str, Any],
        *,
        where: str = "",
        by_name: bool = False,
        unknown: str = "key",
        exclude: tuple[str, ...] = (),
        shared: bool = False,
    ) -> TrainConfig:
        """This config with `overrides` applied, each name and value checked first.

        The one router of hyper-parameters, for the TOML loader, the presets, the CLI and `Agent`.

        Args:
          overrides: TrainConfig fields (env and algo excepted), the policy update's settings as a
            table by the policy update's name (`ppo = {...}`, `trpo = {...}`) or whole (`update=
            PPOConfig(...)`), and with `by_name` its fields by their own names (`clip=0.1` for a PPO
            algorithm, `max_kl=0.02` for a TRPO one).
            `env_kwargs` adds to the config's own (a preset's backend stays unless overridden).
          where: how the caller's user names the table, for the errors ("train", "algorithms.x.train").
          by_name: accept the policy update's fields by their own names.
          unknown: what an unknown name is called in its error ("key", "hyper-parameter").
          exclude: fields the caller sets another way (a TOML file's top-level total_steps).
          shared: the overrides are shared by algorithms of both policy updates (a sweep's [train]):
            the other policy update's table is checked, then left to them, instead of refused.

        Returns:
          The new config; `validate_config` checks the ranges.
        """
        update = self.update_name
        prefix = f"{where}." if where else ""
        fields = [f for f in TRAIN_FIELDS if f not in exclude]
        valid = fields + list(UPDATE_FIELDS) + (list(UPDATE_FIELDS[update]) if by_name and update else [])
        changes: dict[str, Any] = {}
        nested: dict[str, Any] = {}  # this policy update's fields
        checks: list[tuple[str, Any, Any]] = []  # (the user's name for it, value, annotated type)
        for name, value in overrides.items():
            if by_name and update and name in UPDATE_FIELDS[update] and name not in fields:
                nested[name] = value
                checks.append((name, value, UPDATE_HINTS[update][name]))
            elif name == "update" or (name in UPDATE_FIELDS and isinstance(value, UpdateSettings)):
                if not isinstance(value, UpdateSettings):
                    raise RewardRiskError(f"{prefix}update must be a PPOConfig or TRPOConfig, got {value!r}")
                if SETTINGS.get(update or "") is type(value) or not shared:
                    changes["update"] = value  # a whole PPOConfig / TRPOConfig (__post_init__ checks its type)
            elif name in UPDATE_FIELDS:
                if not isinstance(value, Mapping):
                    raise RewardRiskError(f"{prefix}{name} must be a table, got {value!r}")
                for sub, v in value.items():
                    if sub not in UPDATE_FIELDS[name]:
                        valid_sub = ", ".join(UPDATE_FIELDS[name])
                        raise RewardRiskError(f"unknown key in {prefix}{name} {sub!r}; valid: {valid_sub}")
                    checks.append((f"{prefix}{name}.{sub}", v, UPDATE_HINTS[name][sub]))
                if name == update:
                    nested.update(value)
                elif not shared:  # a table only another algorithm of the sweep would read is fine
                    raise RewardRiskError(
                        f"{prefix}{name}: {self.algo} is a {str(update).upper()} algorithm; "
                        f"{name.upper()} settings do not apply to it"
                    )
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
        if nested and update:
            base = changes.get("update", self.update)
            changes["update"] = dataclasses.replace(base if base is not None else SETTINGS[update](), **nested)
        return self.replace(**changes)

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        if self.update is not None:
            data["update"] = {"type": self.update_name, **data["update"]}
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """The config `to_dict` wrote; a file of another version is one clear error."""
        data = dict(data)
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise RewardRiskError(
                f"a config with unknown key(s) {', '.join(unknown)}: written by another version of rewardrisk"
            )
        table = data.get("update")
        if isinstance(table, Mapping):
            table = dict(table)
            kind = table.pop("type", None)
            if kind not in SETTINGS:
                raise RewardRiskError(f"update.type must be one of {', '.join(SETTINGS)}, got {kind!r}")
            known = {f.name for f in dataclasses.fields(SETTINGS[kind])}
            if set(table) - known:
                raise RewardRiskError(f"update: unknown key(s) {', '.join(sorted(set(table) - known))} for {kind}")
            data["update"] = SETTINGS[kind](**table)
        return cls(**data)


def same_config(stored: Mapping[str, Any], config: TrainConfig) -> bool:
    """Whether `stored` (a config's JSON) describes `config`."""
    try:
        loaded = TrainConfig.from_dict(stored)
    except (RewardRiskError, TypeError, KeyError, AttributeError):
        return False
    return json.loads(json.dumps(loaded.to_dict())) == json.loads(json.dumps(config.to_dict()))


TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name not in ("env", "algo", "update"))
UPDATE_FIELDS = {name: tuple(f.name for f in dataclasses.fields(kind)) for name, kind in SETTINGS.items()}
OVERRIDE_KEYS = TRAIN_FIELDS + tuple(SETTINGS)  # what a [train] table may hold


def update_of(algo: str) -> str | None:
    """The policy update ("ppo" or "trpo") of algorithm `algo`, None for a name outside the table."""
    try:
        return get_algorithm(algo).update
    except RewardRiskError:
        return None


def setting_names(update: str | None, exclude: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The names an algorithm of `update` takes by their own (`with_overrides`' by_name): TrainConfig
    fields, then its policy update's fields."""
    return tuple(f for f in TRAIN_FIELDS if f not in exclude) + UPDATE_FIELDS.get(update or "", ())


def settings_overrides(algo: str, settings: Mapping[str, Any], where: str, exclude: tuple[str, ...] = ()) -> dict:
    """`settings` by their own names as overrides of `algo`'s config, spelled as a [train] table spells
    them: TrainConfig fields by name, the policy update's in its table (`clip=0.1` -> `ppo={"clip": 0.1}`).

    A name `algo` does not take (or one of `exclude`) is refused, listing the valid ones; the values
    are checked where the overrides are applied (`with_overrides`)."""
    update = update_of(algo)
    names = setting_names(update, exclude)
    out: dict[str, Any] = {}
    for name, value in settings.items():
        if name not in names:
            raise RewardRiskError(f"{where} {name}: not a hyper-parameter of {algo}; valid: {', '.join(sorted(names))}")
        if name in TRAIN_FIELDS:
            out[name] = value
        else:  # a field of its policy update, which is known then
            out.setdefault(str(update), {})[name] = value
    return out


def route_settings(
    configs: Sequence[TrainConfig], settings: Mapping[str, Any], where: str, exclude: tuple[str, ...] = ()
) -> list[TrainConfig]:
    """Each of a sweep's configs with those of `settings` (by their own names) it takes: TrainConfig
    fields for all, a policy update's fields for the configs of that policy update.

    Each config is checked (`with_overrides`, then `validate_config`) before a name that no config
    takes is refused, listing the names some config takes; `exclude`: fields the sweep sets another way.
    """
    taken: set[str] = set()
    out = []
    for config in configs:
        names = setting_names(config.update_name)
        mine = {k: v for k, v in settings.items() if k in names}
        taken |= set(mine)
        config = config.with_overrides(mine, by_name=True, unknown=f"{where} name", exclude=exclude)
        validate_config(config)
        out.append(config)
    for name in settings:
        if name not in taken:
            valid = sorted({n for c in configs for n in setting_names(c.update_name)})
            raise RewardRiskError(f"{where} {name}: no algorithm of this sweep takes it; valid: {', '.join(valid)}")
    return out


TRAIN_HINTS = typing.get_type_hints(TrainConfig)
UPDATE_HINTS = {name: typing.get_type_hints(kind) for name, kind in SETTINGS.items()}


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
    if config.update is not None:
        config.update.validate()  # its errors name it as its table does: ppo.clip, trpo.max_kl
