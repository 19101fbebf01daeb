"""Where the time of a vmapped bandit training goes.

    .venv/bin/python benchmarks/phases.py [--runs 25] [--iterations 20]

Times the same rmad-ppo program (25 runs, batch 400) with 10 epochs, 1 epoch and
10 epochs of one full-batch minibatch, and on one core (taskset) versus two:
the differences split an iteration into rollout + advantages, and the PPO
epochs, and show how many cores XLA:CPU uses for it.
"""

import argparse
import dataclasses
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp

from rewardrisk.training import Trainer, paper_config
from rewardrisk.training.engines import chunk_function


def ms_per_iteration(runs: int, iterations: int, **ppo) -> float:
    config = paper_config("bandit", "rmad-ppo", total_steps=10**9)
    config = config.replace(update=dataclasses.replace(config.update, **ppo))
    trainer = Trainer(config)
    state = jax.jit(jax.vmap(trainer.init))(jax.vmap(jax.random.PRNGKey)(jnp.arange(runs)))
    levels = jnp.full((runs,), 0.58, jnp.float32)
    program = jax.jit(chunk_function(trainer, iterations, single=runs == 1)).lower(state, levels).compile()
    jax.block_until_ready(program(state, levels))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(program(state, levels))
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best / iterations


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=25)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(f"{ms_per_iteration(args.runs, args.iterations):.1f}")
        return
    full = ms_per_iteration(args.runs, args.iterations)
    one_epoch = ms_per_iteration(args.runs, args.iterations, n_epochs=1)
    big = ms_per_iteration(args.runs, args.iterations, minibatch_size=400)
    cmd = [sys.executable, __file__, "--child", "--runs", str(args.runs), "--iterations", str(args.iterations)]
    one_core = float(subprocess.run(["taskset", "-c", "0", *cmd], capture_output=True, text=True, check=True).stdout)
    epoch = (full - one_epoch) / 9
    print(f"rmad-ppo, bandit, {args.runs} vmapped runs, batch 400, {os.cpu_count()} cores visible")
    print(f"  one iteration (10 epochs x 6 minibatches of 64): {full:.1f} ms")
    print(f"  one PPO epoch: {epoch:.1f} ms ({epoch / 6:.2f} ms per minibatch step)")
    print(f"  rollout + weights + advantages + metrics: {one_epoch - epoch:.1f} ms")
    print(f"  10 epochs of one 400-sample minibatch: {big:.1f} ms per iteration")
    print(f"  pinned to one core: {one_core:.1f} ms per iteration (x{one_core / full:.2f} the unpinned time)")


if __name__ == "__main__":
    main()
