"""The paper's hyper-parameters, budgets and risk levels per environment (docs/math.md §6)."""

from __future__ import annotations

from typing import Any

from rewardrisk import envs
from rewardrisk.training.config import TrainConfig

PAPER_FVP_SUBSAMPLE = 5
# Every env's settings, then its preset's: TrainConfig fields and policy update tables, as a [train] table holds
# them (`TrainConfig.with_overrides`). Fisher-vector products on a random fifth of the states, as often as the
# TRPO of OpenAI baselines and Stable Baselines (every 5th): the gaps to the optimum stay those of all states
# (docs/math.md §4)
PAPER_DEFAULTS: dict[str, Any] = {
    "ppo": {"ent_coef": 0.0},
    "trpo": {"max_kl": 0.01, "ent_coef": 0.0, "vf_iters": 10, "fvp_subsample": PAPER_FVP_SUBSAMPLE},
}
FIXED_NOISE = dict(log_std_init=-2.0, trainable_std=False)  # the bandit and the point reachers
# grid-worlds: an entropy bonus; RCVaR curriculum tau = scale (1 - alpha), each target alpha its own schedule (§3.3)
GRID = dict(batch_size=1000, trpo={"max_kl": 0.005, "ent_coef": 0.01}, ppo={"ent_coef": 0.01})
# noisy robots (host envs): gamma 0.999 and horizon 500 are the envs'; 16 / 8 envs give whole episodes
ROBOT = dict(curriculum_scale=200.0)
TRADING = dict(gamma=0.999, trpo={"max_kl": 0.005, "ent_coef": 0.01, "vf_iters": 5})
PAPER: dict[str, dict[str, Any]] = {
    "bandit": dict(FIXED_NOISE, total_steps=500_000, batch_size=400, mean_bias=0.8),
    "point-reacher": dict(FIXED_NOISE, total_steps=2_000_000, batch_size=2000, gamma=0.9, trpo={"max_kl": 0.005}),
    "bridge": dict(GRID, total_steps=300_000, gamma=0.86, curriculum_scale=10.0),
    "garden": dict(GRID, total_steps=400_000, gamma=0.92, curriculum_scale=40.0),
    "hopper": dict(ROBOT, total_steps=12_000_000, batch_size=8000, trpo={"max_kl": 0.005}),  # trainable noise
    "walker": dict(ROBOT, total_steps=48_000_000, batch_size=4000, log_std_init=-1.0, trainable_std=False),
    # trading on SPY minute bars: the paper's batch 9352 (8 envs x 1169 steps), gamma 0.999, categorical policy
    "trading-spy": dict(TRADING, total_steps=6_000_000, batch_size=9352),
    # hourly EUR/USD: 23 decisions a day, ~5k training steps in the whole year, so a smaller batch (ours)
    "trading-eurusd": dict(TRADING, total_steps=2_000_000, batch_size=2300),
}
PAPER["noisy-point-reacher"] = PAPER["point-reacher"]  # the noise is the env's
PAPER["hopper-mujoco"], PAPER["walker-mujoco"] = PAPER["hopper"], PAPER["walker"]
# the same robots in JAX; the simulator backend is written into every config, so results record it
PAPER["hopper-brax"] = dict(PAPER["hopper"], env_kwargs={"backend": "positional"})
PAPER["walker-brax"] = dict(PAPER["walker"], env_kwargs={"backend": "positional"})

PAPER_LEVELS = {
    "bandit": {
        "lam": [0.0, 0.58, 0.73, 1.2, 10.0],
        "alpha": [0.9999, 0.75, 0.62, 0.44, 0.1],
        "beta": [0.0, 0.25, 0.6, 2.0, 10.0],
    },
    "noisy-point-reacher": {
        "lam": [0.0, 0.2, 0.26, 0.45, 1.5],
        "alpha": [0.9999, 0.95, 0.88, 0.78, 0.2],
        "beta": [0.0, 0.1, 0.2, 0.8, 2.0],
    },
    # grid-worlds: one level each; beta is ours (the paper gives none): inside the safe policy's range
    "bridge": {"lam": [0.5], "alpha": [0.6], "beta": [1.0]},
    "garden": {"lam": [0.55], "alpha": [0.6], "beta": [1.0]},
    # robots: the paper's Hopper levels; Walker's and both betas are the comparison levels
    "hopper": {"lam": [0.0, 0.37, 0.5], "alpha": [0.9999, 0.8, 0.6, 0.4, 0.2], "beta": [0.5]},
    "walker": {"lam": [0.5], "alpha": [0.6], "beta": [0.5]},
    # trading: the paper's comparison levels
    "trading-spy": {"lam": [0.05], "alpha": [0.98], "beta": [250.0]},
    "trading-eurusd": {"lam": [0.05], "alpha": [0.98], "beta": [250.0]},
}
PAPER_LEVELS["hopper-mujoco"], PAPER_LEVELS["walker-mujoco"] = PAPER_LEVELS["hopper"], PAPER_LEVELS["walker"]
PAPER_LEVELS["hopper-brax"], PAPER_LEVELS["walker-brax"] = PAPER_LEVELS["hopper"], PAPER_LEVELS["walker"]


def paper_config(env: str, algo: str, **overrides) -> TrainConfig:
    """The paper's settings for `env` and `algo` (docs/math.md §6), then `overrides`.

    Args:
      env: an env name (its preset; an env without one gets the defaults).
      algo: an algorithm name.
      **overrides: TrainConfig fields and policy update tables, checked (`TrainConfig.with_overrides`).

    Returns:
      The `TrainConfig`.
    """
    env = envs.canonical(env)
    preset = PAPER.get("trading-spy" if env.startswith("trading:") else env, {})  # a user's prices: minute data
    # shared: the other policy update's table is the other algorithms' (none at all for a name outside the table)
    config = TrainConfig(env=env, algo=algo).with_overrides(PAPER_DEFAULTS, shared=True)
    # the user's overrides are checked and routed like the preset's (their env_kwargs over the preset's)
    return config.with_overrides(preset, shared=True).with_overrides(overrides)
