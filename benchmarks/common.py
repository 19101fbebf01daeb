"""Shared pieces of the benchmarks: timing ours, timing Stable-Baselines3, tables.

Ours is timed in steady state: the vmapped program is compiled and run once
(warm-up), then timed over `iterations` iterations, `block_until_ready` at
the end. Compile time is reported separately. Programs compared in one table
are timed in turns (`side_by_side`). SB3 is timed on
`model.learn(total_timesteps)` after a short warm-up `learn`, on the gymnasium
registration of the same environment, with the same hyper-parameters.
"""

from __future__ import annotations

import contextlib
import os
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
    trainer_algo = Trainer(paper_config(env, algo, total_steps=1)).algorithm
    if trainer_algo.risk_param is None:
        return [0.0] * n_levels
    table = PAPER_LEVELS.get(env, PAPER_LEVELS["bandit"])[trainer_algo.risk_param]
    return [table[i % len(table)] for i in range(n_levels)]


@contextlib.contextmanager
def shuffle_key_bits(widths: tuple[int, ...]):
    """While tracing inside it, the epochs' shuffle packs keys of these widths only: `(32,)` sends a
    batch of 8,000 back to `jax.random.permutation`, as the shuffle was before 64-bit keys."""
    from rewardrisk.rl import minibatches

    kept = minibatches.KEY_BITS
    minibatches.KEY_BITS = widths
    try:
        yield
    finally:
        minibatches.KEY_BITS = kept


def pin_to_one_core() -> int:
    """Keep this process, and the threads XLA starts later, on one core (call it before JAX starts):
    unpinned, XLA:CPU's threads may use an idle core too."""
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def prepare(env: str, algo: str, n_runs: int, iterations: int, devices: int = 1, single=None, **overrides):
    """Our program of `n_runs` runs x `iterations` iterations, compiled and run once, as `training.train`
    runs it (a single run's Adam flat, and the run trained unvmapped unless `single=False`; the runs
    cut into one block per device).
    Returns (run: a call that runs it once and waits, env steps it makes, compile seconds)."""
    from rewardrisk.compute.devices import split_runs
    from rewardrisk.training.engines import chunk_function

    config = paper_config(env, algo, total_steps=10**9, **overrides)
    trainer = Trainer(config, one_run=n_runs == 1)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(n_runs))
    levels = jnp.asarray(levels_for(env, algo, n_runs), jnp.float32)
    state = jax.jit(jax.vmap(trainer.init))(keys)
    program = jax.jit(chunk_function(trainer, iterations, single=n_runs == 1 if single is None else single))
    placed = jax.local_devices()[: max(1, min(devices, n_runs))]
    blocks = [jax.device_put(b, d) for b, d in zip(split_runs((state, levels), len(placed)), placed)]

    def run():
        jax.block_until_ready([program(*block) for block in blocks])

    t0 = time.perf_counter()
    run()  # compiles (once per device) and warms up
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    run()
    return run, n_runs * iterations * trainer.batch_size, max(first - (time.perf_counter() - t0), 0.0)


def side_by_side(programs: dict, repeats: int = 3) -> dict:
    """Env steps/s of each prepared program, timed in turns (A B C, A B C, ...) so that a machine
    whose speed drifts affects all of them alike: {name: {rate, min, max, compile_s, cores}}, where
    `cores` is the median of the process's CPU time over the wall time of a run (about 1 for a
    program on one core; more where XLA:CPU's threads use other cores too)."""
    times = {name: [] for name in programs}
    cores = {name: [] for name in programs}
    for _ in range(repeats):
        for name, (run, _, _) in programs.items():
            t0, cpu0 = time.perf_counter(), time.process_time()
            run()
            times[name].append(time.perf_counter() - t0)
            cores[name].append((time.process_time() - cpu0) / times[name][-1])
    out = {}
    for name, (_, steps, compile_s) in programs.items():
        rates = [steps / t for t in times[name]]
        out[name] = {
            "rate": statistics.median(rates),
            "min": min(rates),
            "max": max(rates),
            "compile_s": compile_s,
            "cores": statistics.median(cores[name]),
        }
    return out


def ours(env: str, algo: str, n_runs: int, iterations: int, repeats: int = 3, devices: int = 1, **overrides) -> dict:
    """Steady-state env steps per second of `n_runs` vmapped runs (all runs' steps counted)."""
    program = prepare(env, algo, n_runs, iterations, devices, **overrides)
    result = side_by_side({"ours": program}, repeats)["ours"]
    return {**result, "steps_per_run": program[1] // n_runs}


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
    return {
        "rate": statistics.median(rates),
        "min": min(rates),
        "max": max(rates),
        "torch_threads": torch.get_num_threads(),
    }


def sb3_kwargs(algo: str, env: str) -> dict:
    """docs/math.md §6 hyper-parameters in SB3's terms (2x64 tanh, batch, epochs, minibatch 64)."""
    import torch

    batch = paper_config(env, "ppo").batch_size
    gamma = Trainer(paper_config(env, "ppo")).gamma
    net = dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh, log_std_init=-2.0)
    if algo == "ppo":
        return dict(
            n_steps=batch,
            batch_size=64,
            n_epochs=10,
            learning_rate=3e-4,
            clip_range=0.2,
            ent_coef=0.0,
            gae_lambda=0.95,
            gamma=gamma,
            max_grad_norm=0.5,
            policy_kwargs=net,
        )
    max_kl = paper_config(env, "trpo").update.max_kl
    return dict(
        n_steps=batch,
        batch_size=64,
        n_critic_updates=10,
        cg_max_steps=15,
        cg_damping=0.1,
        target_kl=max_kl,
        gae_lambda=0.95,
        gamma=gamma,
        policy_kwargs=net,
    )


def fmt_rate(r: dict) -> str:
    return f"{r['rate']:,.0f} ({r['min']:,.0f}-{r['max']:,.0f})"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


__all__ = [
    "machine",
    "ours",
    "pin_to_one_core",
    "prepare",
    "side_by_side",
    "sb3",
    "sb3_kwargs",
    "fmt_rate",
    "table",
    "np",
]


class FiveValueStep:
    """A gymnax 1.0 env through the five-value step that rejax 0.1.3 calls: (obs, state, reward,
    terminated or truncated, info), with gymnax's own auto-reset."""

    def __init__(self, env):
        self.env = env

    @property
    def default_params(self):
        return self.env.default_params

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        return obs, state, reward, jnp.logical_or(terminated, truncated), info

    def action_space(self, params):
        return self.env.action_space(params)

    def observation_space(self, params):
        return self.env.observation_space(params)


def rejax_program(algo, n_seeds: int, env_steps: int):
    """rejax's `algo.train`, over `n_seeds` seeds vmapped (one unvmapped), compiled and run once:
    (run: a call that runs it once and waits, env steps it makes, compile seconds)."""
    keys = jax.random.split(jax.random.PRNGKey(0), n_seeds)
    train = jax.jit(jax.vmap(algo.train)) if n_seeds > 1 else jax.jit(algo.train)
    arg = keys if n_seeds > 1 else keys[0]

    def run():
        jax.block_until_ready(train(arg))

    t0 = time.perf_counter()
    run()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    run()
    return run, env_steps, max(first - (time.perf_counter() - t0), 0.0)
