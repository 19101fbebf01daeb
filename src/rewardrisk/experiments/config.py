"""Experiment configs: TOML files naming an environment, algorithms with their
risk levels, seeds, budget, hyper-parameter overrides and evaluation settings.

    name = "bandit"
    env = "bandit"
    seeds = 5                      # seeds 0..4, or a list [0, 3, 7]
    total_steps = 500_000
    [train]                        # TrainConfig overrides (the paper's defaults otherwise, docs/math.md §6)
    batch_size = 400
    [train.ppo]                    # PPOConfig fields for the PPO algorithms / [train.trpo] TRPOConfig
    n_epochs = 10
    [evaluation]
    episodes = 2000
    alphas = [0.1, 0.5, 1.0]
    [algorithms.rmad-ppo]
    lam = [0.0, 0.58]              # the algorithm's risk parameter: lam, alpha or beta
    [algorithms.rcvar-ppo]
    alpha = [0.75, 0.1]
    train = { curriculum_tau = 10.0 }   # per-algorithm overrides
    [comparison]                   # the level each risk parameter is compared at (the comparison figure)
    lam = 0.58
    alpha = 0.75
    [profiles.quick]               # `--profile quick`: merged over the above
    total_steps = 100_000
    seeds = 2

`load_config(path_or_name, profile)` parses, merges the profile, validates
every key (unknown ones list the valid choices) and returns an
`ExperimentConfig`; errors are `RewardRiskError`s naming the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from rewardrisk import envs
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation import EvaluationSettings
from rewardrisk.rl import ALGORITHMS, get_algorithm
from rewardrisk.training import TrainConfig, paper_config, validate_config
from rewardrisk.training.config import OVERRIDE_KEYS, route_settings

TOP_KEYS = (
    "name",
    "description",
    "env",
    "seeds",
    "total_steps",
    "train",
    "evaluation",
    "algorithms",
    "comparison",
    "profiles",
)
EVALUATION_KEYS = tuple(f.name for f in dataclasses.fields(EvaluationSettings))
ALGO_KEYS = ("lam", "alpha", "beta", "train")
TRAIN_KEYS = tuple(k for k in OVERRIDE_KEYS if k != "total_steps")


@dataclasses.dataclass(frozen=True)
class AlgorithmRuns:
    algo: str
    levels: tuple[float, ...]  # () for risk-neutral algorithms
    config: TrainConfig

    @property
    def risk_param(self):
        return get_algorithm(self.algo).risk_param


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    name: str
    env: str
    seeds: tuple[int, ...]
    algorithms: tuple[AlgorithmRuns, ...]
    evaluation: EvaluationSettings
    description: str = ""
    profile: str | None = None
    source: str = ""
    comparison: tuple[tuple[str, float], ...] = ()  # (risk parameter, level) drawn in the comparison figure

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "env": self.env,
            "seeds": list(self.seeds),
            "profile": self.profile,
            "description": self.description,
            "comparison": dict(self.comparison),
            "evaluation": dataclasses.asdict(self.evaluation),
            "algorithms": [
                {"algo": a.algo, "levels": list(a.levels), "config": a.config.to_dict()} for a in self.algorithms
            ],
        }

    def fingerprint(self) -> str:
        """Identifies the sweep: everything that changes its results (not name, text or figures)."""
        return fingerprint_of(self.to_dict())

    def with_settings(self, settings: dict[str, Any], where: str = "--set") -> ExperimentConfig:
        """Every algorithm's config with `settings` (TrainConfig fields for all, a policy update's fields
        by their own names for the algorithms of that policy update), each checked; a name that no
        algorithm of the sweep takes is refused (`route_settings`)."""
        # env_kwargs: the sweep's env is its file's, arguments included
        configs = route_settings([g.config for g in self.algorithms], settings, where, exclude=("env_kwargs",))
        groups = (dataclasses.replace(g, config=c) for g, c in zip(self.algorithms, configs, strict=True))
        return dataclasses.replace(self, algorithms=tuple(groups))


def fingerprint_of(data: dict) -> str:
    """The fingerprint of a sweep's config as `ExperimentConfig.to_dict` wrote it."""
    data = {k: v for k, v in data.items() if k not in ("description", "profile", "name", "comparison")}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def bundled_dir() -> Path:
    return Path(str(resources.files("rewardrisk") / "experiments" / "configs"))


def bundled_names() -> list[str]:
    return sorted(p.stem for p in bundled_dir().glob("*.toml"))


def resolve(path_or_name: str | Path) -> Path:
    """A path to a TOML file, or the name of a bundled config."""
    path = Path(path_or_name)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise RewardRiskError(f"{path}: no such config file")
        return path
    bundled = bundled_dir() / f"{path_or_name}.toml"
    if bundled.is_file():
        return bundled
    raise RewardRiskError(
        f"unknown experiment {str(path_or_name)!r}; bundled: {', '.join(bundled_names())} "
        "(or give a path to a .toml file)"
    )


def load_config(path_or_name: str | Path, profile: str | None = None) -> ExperimentConfig:
    path = resolve(path_or_name)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise RewardRiskError(f"{path}: malformed TOML: {err}") from None
    except UnicodeDecodeError:
        raise RewardRiskError(f"{path}: not a text file") from None
    try:
        return parse_config(raw, profile, source=str(path))
    except RewardRiskError as err:
        raise RewardRiskError(f"{path}: {err}") from None


def parse_config(
    raw: dict, profile: str | None = None, source: str = "", check_profiles: bool = True
) -> ExperimentConfig:
    """The config with `profile` merged; every other profile is checked too, so a mistake in one
    is found whichever is run."""
    _known(raw, TOP_KEYS, "top-level key")
    profiles = raw.get("profiles", {})
    _table(profiles, "profiles")
    if check_profiles:
        for other in profiles:
            if other != profile:
                try:
                    parse_config(raw, other, source, check_profiles=False)
                except RewardRiskError as err:
                    raise RewardRiskError(f"profile {other!r}: {err}") from None
    if profile is not None:
        if profile not in profiles:
            valid = ", ".join(profiles) or "none defined"
            raise RewardRiskError(f"unknown profile {profile!r}; valid: {valid}")
        _table(profiles[profile], f"profiles.{profile}")
        _known(profiles[profile], tuple(k for k in TOP_KEYS if k != "profiles"), f"key in profiles.{profile}")
        raw = _merge({k: v for k, v in raw.items() if k != "profiles"}, profiles[profile])
    for key in ("env", "algorithms"):
        if key not in raw:
            raise RewardRiskError(f"missing required key {key!r}")
    env = envs.canonical(_string(raw["env"], "env"))  # unknown names list the valid ones
    seeds = _seeds(raw.get("seeds", 1))
    base_train = raw.get("train", {})
    _table(base_train, "train")
    _known(base_train, TRAIN_KEYS, "key in [train]")
    algorithms = raw["algorithms"]
    _table(algorithms, "algorithms")
    if not algorithms:
        raise RewardRiskError("[algorithms] is empty; name at least one of: " + ", ".join(ALGORITHMS))
    runs = []
    for name, spec in algorithms.items():
        if name not in ALGORITHMS:
            raise RewardRiskError(f"unknown algorithm {name!r} in [algorithms]; valid: {', '.join(ALGORITHMS)}")
        _table(spec, f"algorithms.{name}")
        _known(spec, ALGO_KEYS, f"key in algorithms.{name}")
        algo = get_algorithm(name)
        given = {k: spec[k] for k in ("lam", "alpha", "beta") if k in spec}
        if algo.risk_param and given.get(algo.risk_param) in (None, []) and set(given) <= {algo.risk_param}:
            raise RewardRiskError(f"algorithms.{name} needs one or more levels, e.g. {algo.risk_param} = [0.5]")
        try:
            checked = algo.levels(**given, spelling="{}") or ()
        except RewardRiskError as err:
            raise RewardRiskError(f"algorithms.{name}: {err}") from None
        overrides = _merge(base_train, spec.get("train", {}))
        runs.append(AlgorithmRuns(name, checked, _train_config(env, name, raw.get("total_steps"), overrides, name)))
    evaluation = raw.get("evaluation", {})
    _table(evaluation, "evaluation")
    _known(evaluation, EVALUATION_KEYS, "key in [evaluation]")
    alphas = evaluation.get("alphas", EvaluationSettings.alphas)
    alphas = [alphas] if isinstance(alphas, (int, float)) and not isinstance(alphas, bool) else alphas
    if not isinstance(alphas, (list, tuple)) or not all(
        isinstance(a, (int, float)) and not isinstance(a, bool) for a in alphas
    ):
        raise RewardRiskError(f"evaluation.alphas must be a list of numbers in (0, 1], got {alphas!r}")
    fields: dict[str, Any] = {k: tuple(float(a) for a in alphas) if k == "alphas" else v for k, v in evaluation.items()}
    ev = EvaluationSettings(**fields).validate()
    return ExperimentConfig(
        name=_string(raw.get("name", Path(source).stem or env), "name"),
        env=env,
        seeds=seeds,
        algorithms=tuple(runs),
        evaluation=ev,
        description=str(raw.get("description", "")),
        profile=profile,
        source=source,
        comparison=_comparison(raw.get("comparison", {}), runs),
    )


def _comparison(table, runs) -> tuple[tuple[str, float], ...]:
    """[comparison]: one level per risk parameter, which every algorithm with that parameter runs."""
    _table(table, "comparison")
    _known(table, ("lam", "alpha", "beta"), "key in [comparison]")
    out = []
    for param, level in table.items():
        if isinstance(level, bool) or not isinstance(level, (int, float)):
            raise RewardRiskError(f"comparison.{param} must be a number, got {level!r}")
        users = [r for r in runs if r.risk_param == param]
        if not users:
            raise RewardRiskError(f"comparison.{param}: no algorithm in [algorithms] takes {param}")
        for r in users:
            if not any(abs(lv - level) <= 1e-12 for lv in r.levels):
                raise RewardRiskError(
                    f"comparison.{param} = {level:g} is not a level of algorithms.{r.algo} "
                    f"({', '.join(f'{lv:g}' for lv in r.levels)})"
                )
        out.append((param, float(level)))
    return tuple(out)


def _train_config(env, algo, total_steps, overrides: dict, where: str) -> TrainConfig:
    _known(overrides, TRAIN_KEYS, f"key in algorithms.{where}.train")
    if "env_kwargs" in overrides:
        _table(overrides["env_kwargs"], "train.env_kwargs")
    config = paper_config(env, algo).with_overrides(overrides, where="train", exclude=("total_steps",), shared=True)
    if total_steps is not None:
        if isinstance(total_steps, bool) or not isinstance(total_steps, int):
            raise RewardRiskError(f"total_steps must be an integer, got {total_steps!r}")
        config = config.replace(total_steps=total_steps)
    validate_config(config)
    return config


def _seeds(value) -> tuple[int, ...]:
    if isinstance(value, bool) or not isinstance(value, (int, list)):
        raise RewardRiskError(f"seeds must be a count >= 1 or a list of integers, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise RewardRiskError(f"seeds must be >= 1, got {value}")
        return tuple(range(value))
    if not value or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value):
        raise RewardRiskError(f"seeds must be a non-empty list of integers >= 0, got {value!r}")
    if len(set(value)) != len(value):
        raise RewardRiskError(f"seeds must not repeat, got {value!r}")
    return tuple(value)


def _known(table: dict, valid, what: str) -> None:
    for key in table:
        if key not in valid:
            raise RewardRiskError(f"unknown {what} {key!r}; valid: {', '.join(valid)}")


def _table(value, where: str) -> None:
    if not isinstance(value, dict):
        raise RewardRiskError(f"{where} must be a table, got {value!r}")


def _string(value, where: str) -> str:
    if not isinstance(value, str):
        raise RewardRiskError(f"{where} must be a string, got {value!r}")
    return value


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out
