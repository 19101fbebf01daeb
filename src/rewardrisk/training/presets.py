"""The paper's hyper-parameters, budgets and risk levels per environment (docs/math.md §6)."""

from __future__ import annotations

from typing import Any

from rewardrisk import envs
from rewardrisk.rl.ppo import PPOConfig
from rewardrisk.rl.trpo import TRPOConfig
from rewardrisk.training.config import TrainConfig, optimiser_of

PAPER: dict[str, dict[str, Any]] = {
    "bandit": dict(
        total_steps=500_000,
        batch_size=400,
        log_std_init=-2.0,
        trainable_std=False,
        mean_bias=0.8,
        max_kl=0.01,
        trpo_ent=0.0,
        vf_iters=10,
        ppo_ent=0.0,
    ),
    "noisy-point-reacher": dict(
        total_steps=2_000_000,
        batch_size=2000,
        gamma=0.9,
        log_std_init=-2.0,
        trainable_std=False,
        max_kl=0.005,
        trpo_ent=0.0,
        vf_iters=10,
        ppo_ent=0.0,
    ),
    "point-reacher": dict(
        total_steps=2_000_000,
        batch_size=2000,
        gamma=0.9,
        log_std_init=-2.0,
        trainable_std=False,
        max_kl=0.005,
        trpo_ent=0.0,
        vf_iters=10,
        ppo_ent=0.0,
    ),
    # RCVaR curriculum: tau = scale (1 - alpha), so each target alpha gets its own schedule (§3.3)
    "bridge": dict(
        total_steps=300_000,
        batch_size=1000,
        gamma=0.86,
        max_kl=0.005,
        trpo_ent=0.01,
        vf_iters=10,
        ppo_ent=0.01,
        curriculum_scale=10.0,
    ),
    "garden": dict(
        total_steps=400_000,
        batch_size=1000,
        gamma=0.92,
        max_kl=0.005,
        trpo_ent=0.01,
        vf_iters=10,
        ppo_ent=0.01,
        curriculum_scale=40.0,
    ),
    # noisy robots (host envs): gamma 0.999 and horizon 500 are the envs'; 16 / 8 envs give whole episodes
    "hopper": dict(
        total_steps=12_000_000,
        batch_size=8000,
        log_std_init=0.0,
        trainable_std=True,
        max_kl=0.005,
        trpo_ent=0.0,
        vf_iters=10,
        ppo_ent=0.0,
        curriculum_scale=200.0,
    ),
    "walker": dict(
        total_steps=48_000_000,
        batch_size=4000,
        log_std_init=-1.0,
        trainable_std=False,
        max_kl=0.01,
        trpo_ent=0.0,
        vf_iters=10,
        ppo_ent=0.0,
        curriculum_scale=200.0,
    ),
    # trading on SPY minute bars: the paper's batch 9352 (8 envs x 1169 steps), gamma 0.999, categorical policy
    "trading-spy": dict(
        total_steps=6_000_000, batch_size=9352, gamma=0.999, max_kl=0.005, trpo_ent=0.01, vf_iters=5, ppo_ent=0.0
    ),
    # hourly EUR/USD: 23 decisions a day, ~5k training steps in the whole year, so a smaller batch (ours)
    "trading-eurusd": dict(
        total_steps=2_000_000, batch_size=2300, gamma=0.999, max_kl=0.005, trpo_ent=0.01, vf_iters=5, ppo_ent=0.0
    ),
}
PAPER["hopper-mujoco"], PAPER["walker-mujoco"] = PAPER["hopper"], PAPER["walker"]
# the same robots in JAX; the simulator backend is written into every config, so results record it
PAPER["hopper-brax"] = dict(PAPER["hopper"], env_kwargs={"backend": "positional"})
PAPER["walker-brax"] = dict(PAPER["walker"], env_kwargs={"backend": "positional"})
PAPER_FVP_SUBSAMPLE = 5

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
      **overrides: TrainConfig fields and optimiser tables, checked (`TrainConfig.with_overrides`).

    Returns:
      The `TrainConfig`.
    """
    env = envs.canonical(env)
    p = dict(PAPER.get("trading-spy" if env.startswith("trading:") else env, {}))  # a user's prices: minute data
    ppo = PPOConfig(ent_coef=p.pop("ppo_ent", 0.0))
    # Fisher-vector products on a random fifth of the states, as often as the TRPO of OpenAI baselines and
    # Stable Baselines (every 5th): the gaps to the optimum stay those of all states (docs/math.md §4)
    trpo = TRPOConfig(
        max_kl=p.pop("max_kl", 0.01),
        ent_coef=p.pop("trpo_ent", 0.0),
        vf_iters=p.pop("vf_iters", 10),
        fvp_subsample=p.pop("fvp_subsample", PAPER_FVP_SUBSAMPLE),
    )
    optimiser = optimiser_of(algo)  # the algorithm's own optimiser's settings (None: a name outside the table)
    settings = ppo if optimiser == "ppo" else trpo if optimiser == "trpo" else None
    # checked and routed like every override (the user's env_kwargs over the preset's)
    return TrainConfig(env=env, algo=algo, optimiser=settings, **p).with_overrides(overrides)
