"""Shared pieces of the benchmarks: timing ours, timing Stable-Baselines3, tables.

Ours is timed in steady state: the vmapped program is compiled and run once
(warm-up), then timed over `iterations` iterations, `block_until_ready` at
the end. Compile time is reported separately. SB3 is timed on
`model.learn(total_timesteps)` after a short warm-up `learn`, on the gymnasium
registration of the same environment, with the same hyper-parameters.
"""

from __future__ import annotations

import platform
import statistics
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.training import PAPER_LEVELS, Trainer, paper_config


def machine() -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "?")
    nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    return f"{cpu}, nproc {nproc}, Python {platform.python_version()}, JAX {jax.__version__} ({jax.default_backend()})"


def levels_for(env: str, algo: str, n_levels: int) -> list[float]:
    trainer_algo = Trainer(paper_config(env, algo, total_steps=1)).algo
    if trainer_algo.risk_param is None:
        return [0.0] * n_levels
    table = PAPER_LEVELS.get(env, PAPER_LEVELS["bandit"])[trainer_algo.risk_param]
    return [table[i % len(table)] for i in range(n_levels)]


def ours(env: str, algo: str, n_runs: int, iterations: int, repeats: int = 3, **overrides) -> dict:
    """Steady-state env steps per second of `n_runs` vmapped runs (all runs' steps counted)."""
    config = paper_config(env, algo, total_steps=10**9, **overrides)
    trainer = Trainer(config)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(n_runs))
    levels = jnp.asarray(levels_for(env, algo, n_runs), jnp.float32)
    state = jax.jit(jax.vmap(trainer.init))(keys)
    program = jax.jit(jax.vmap(lambda s, lv: trainer.run(s, lv, iterations)))
    t0 = time.perf_counter()
    compiled = program.lower(state, levels).compile()
    compile_s = time.perf_counter() - t0
    state, _ = compiled(state, levels)  # warm-up
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, metrics = compiled(state, levels)
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - t0)
    steps = n_runs * iterations * trainer.batch_size
    rates = [steps / t for t in times]
    return {"rate": statistics.median(rates), "min": min(rates), "max": max(rates), "compile_s": compile_s,
            "steps_per_run": iterations * trainer.batch_size}  # fmt: skip


def sb3(algo: str, env_id: str, total_steps: int, repeats: int = 3, seed: int = 0, threads: int = 1, **kwargs) -> dict:
    """Env steps per second of SB3 PPO or sb3-contrib TRPO learning `total_steps`."""
    import gymnasium
    import torch

    import rewardrisk.envs  # noqa: F401  (registers rewardrisk/... with gymnasium)

    torch.set_num_threads(threads)  # ours runs on one core: so does the peer, unless asked otherwise
    if algo == "ppo":
        from stable_baselines3 import PPO as Algo
    else:
        from sb3_contrib import TRPO as Algo
    rates = []
    for r in range(repeats + 1):
        model = Algo("MlpPolicy", gymnasium.make(env_id), seed=seed + r, device="cpu", verbose=0, **kwargs)
        steps = kwargs.get("n_steps", 2048) if r == 0 else total_steps  # the first is a warm-up
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps)
        if r:
            rates.append(steps / (time.perf_counter() - t0))
    return {"rate": statistics.median(rates), "min": min(rates), "max": max(rates),
            "torch_threads": torch.get_num_threads()}  # fmt: skip


def sb3_kwargs(algo: str, env: str) -> dict:
    """docs/math.md §6 hyper-parameters in SB3's terms (2x64 tanh, batch, epochs, minibatch 64)."""
    import torch

    batch = paper_config(env, "ppo").batch_size
    gamma = Trainer(paper_config(env, "ppo")).gamma
    net = dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh, log_std_init=-2.0)
    if algo == "ppo":
        return dict(n_steps=batch, batch_size=64, n_epochs=10, learning_rate=3e-4, clip_range=0.2, ent_coef=0.0,
                    gae_lambda=0.95, gamma=gamma, max_grad_norm=0.5, policy_kwargs=net)  # fmt: skip
    max_kl = paper_config(env, "trpo").trpo.max_kl
    return dict(n_steps=batch, batch_size=64, n_critic_updates=10, cg_max_steps=15, cg_damping=0.1, target_kl=max_kl,
                gae_lambda=0.95, gamma=gamma, policy_kwargs=net)  # fmt: skip


def fmt_rate(r: dict) -> str:
    return f"{r['rate']:,.0f} ({r['min']:,.0f}-{r['max']:,.0f})"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


__all__ = ["machine", "ours", "sb3", "sb3_kwargs", "fmt_rate", "table", "np"]
