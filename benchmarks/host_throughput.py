"""Host envs: training throughput on the noisy Hopper against raw stepping of the very
same wrapped envs, and against SB3 PPO on them, side by side in one run.

    .venv/bin/python benchmarks/host_throughput.py [--env hopper] [--steps 16000] [--out results/bench]

For 1, 2 and 8 envs (sync; 8 also async, one subprocess per env):
  raw      env steps/s of the wrapped vector env under the initial policy's action
           distribution, Normal(0, 1) clipped (no learner);
  ours     rmad-ppo (lam 0.5) steps/s in steady state (after the first, compiling,
           iteration), rollout and update included; overhead = 1 - ours / raw;
           raw and ours are medians of 5 turns taken in one process (`steady_rates`);
  e2e      wall seconds of `train` for --steps steps, compilation included;
  sb3      SB3 PPO's wall seconds for the same steps on the same wrapped envs
           (DummyVecEnv, or SubprocVecEnv where ours is async), same settings:
           n_steps = batch / envs, minibatch 64, 10 epochs, Adam 3e-4, clip 0.2,
           GAE 0.95, gamma 0.999, 2x64 tanh nets, initial log-std 0, one torch thread.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk import envs
from rewardrisk.training import Trainer, paper_config, train

SETTINGS = [(1, "sync"), (2, "sync"), (8, "sync"), (8, "async")]


def raw_seconds(env, vec, n_vector_steps, rng):
    """Seconds for n_vector_steps steps of `vec` under Normal(0, 1) actions, clipped (the initial policy's)."""
    low, high = np.asarray(env.action_space.low), np.asarray(env.action_space.high)
    shape = (vec.num_envs,) + env.action_space.shape
    start = time.perf_counter()
    for _ in range(n_vector_steps):
        vec.step(np.clip(rng.standard_normal(shape), low, high).astype(np.float32))
    return time.perf_counter() - start


def config_for(name, n_envs, mode, steps, normalize_obs=False):
    batch = 500 * n_envs if n_envs > 1 else 2000
    return paper_config(
        name,
        "rmad-ppo",
        total_steps=steps,
        batch_size=batch,
        n_envs=n_envs,
        vectorization=mode,
        normalize_obs=normalize_obs,
    )


def steady_rates(name, n_envs, mode, repeats=5, normalize_obs=False):
    """(raw, ours) steps/s, medians of `repeats` turns in one process: a batch of raw steps of a
    second vector of the same wrapped envs, then one training iteration (rollout and update) of
    the same number of steps, after the first, compiling, iteration. Taking turns keeps a
    machine's drift in speed out of the ratio."""
    config = config_for(name, n_envs, mode, 10**9, normalize_obs)
    trainer = Trainer(config)
    update = jax.jit(trainer.update)
    state = trainer.init(jax.random.PRNGKey(0))
    host = trainer.rollout  # the trainer's HostRollout (config.vectorization picks sync or async)
    state = state._replace(env=host.open(0, state.env))
    raw_vec = host.env.vector_env(n_envs, asynchronous=mode == "async")
    raw_vec.reset(seed=1)
    rng = np.random.default_rng(0)
    state, metrics = trainer.iteration(state, jnp.float32(0.5), update)  # compiles
    jax.block_until_ready(metrics)
    raw_times, ours_times = [], []
    for _ in range(repeats):
        raw_times.append(raw_seconds(host.env, raw_vec, trainer.n_steps, rng))
        start = time.perf_counter()
        state, metrics = trainer.iteration(state, jnp.float32(0.5), update)
        jax.block_until_ready(metrics)
        ours_times.append(time.perf_counter() - start)
    host.close()
    raw_vec.close()
    return trainer.batch_size / np.median(raw_times), trainer.batch_size / np.median(ours_times)


def ours_e2e(name, n_envs, mode, steps):
    start = time.perf_counter()
    train(config_for(name, n_envs, mode, steps), [0.5], [0], progress=False)
    return time.perf_counter() - start


def sb3_e2e(name, n_envs, mode, steps):
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    torch.set_num_threads(1)
    env = envs.make(name)
    config = config_for(name, n_envs, mode, steps)
    vec_cls = SubprocVecEnv if mode == "async" else DummyVecEnv
    vec = vec_cls([env.make_env] * n_envs, **({"start_method": "spawn"} if mode == "async" else {}))
    model = PPO(
        "MlpPolicy",
        vec,
        n_steps=config.batch_size // n_envs,
        batch_size=64,
        n_epochs=10,
        learning_rate=3e-4,
        clip_range=0.2,
        gae_lambda=0.95,
        gamma=0.999,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh, log_std_init=0.0),
        seed=0,
        device="cpu",
        verbose=0,
    )
    start = time.perf_counter()
    model.learn(steps)
    elapsed = time.perf_counter() - start
    vec.close()
    return elapsed


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="hopper", choices=sorted(envs.ROBOTS))
    parser.add_argument("--steps", type=int, default=16_000, help="steps of each end-to-end run")
    parser.add_argument("--out", default="results/bench")
    parser.add_argument("--no-sb3", action="store_true")
    parser.add_argument("--steady-only", action="store_true", help="raw and steady rates only, no end-to-end runs")
    parser.add_argument("--envs", type=int, nargs="*", help="only these vector sizes (default 1, 2, 8)")
    parser.add_argument("--normalize-obs", action="store_true", help="steady rates with observation normalisation")
    args = parser.parse_args()
    rows = []
    for n_envs, mode in SETTINGS:
        if args.envs and n_envs not in args.envs:
            continue
        row = {
            "envs": n_envs,
            "mode": mode,
        }
        row["raw"], row["ours"] = steady_rates(args.env, n_envs, mode, normalize_obs=args.normalize_obs)
        row["overhead"] = 1 - row["ours"] / row["raw"]
        if not args.steady_only:
            row["ours_e2e_s"] = ours_e2e(args.env, n_envs, mode, args.steps)
        if not (args.no_sb3 or args.steady_only):
            row["sb3_e2e_s"] = sb3_e2e(args.env, n_envs, mode, args.steps)
            row["vs_sb3"] = row["sb3_e2e_s"] / row["ours_e2e_s"]
        print(json.dumps(row), flush=True)
        rows.append(row)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"host-{args.env}.json").write_text(json.dumps(rows, indent=2))
    lines = [
        f"| envs | vector | raw steps/s | ours steps/s (steady) | learner overhead | ours e2e s ({args.steps:,} steps) "
        "| SB3 PPO e2e s | ours vs SB3 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    nan = float("nan")
    for r in rows:
        lines.append(
            f"| {r['envs']} | {r['mode']} | {r['raw']:,.0f} | {r['ours']:,.0f} | {100 * r['overhead']:.0f} % | "
            f"{r.get('ours_e2e_s', nan):.1f} | {r.get('sb3_e2e_s', nan):.1f} | {r.get('vs_sb3', nan):.2f}x |"
        )
    table = "\n".join(lines)
    (out / f"host-{args.env}.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
