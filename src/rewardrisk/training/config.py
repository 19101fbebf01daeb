"""`TrainConfig`: everything one training run needs, as plain data (JSON in checkpoints)."""

from __future__ import annotations

import dataclasses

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

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        data = dict(data)
        data["ppo"] = PPOConfig(**data.get("ppo", {}))
        data["trpo"] = TRPOConfig(**data.get("trpo", {}))
        return cls(**data)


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
