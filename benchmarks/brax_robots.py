"""The noisy Hopper in JAX (Brax) against the host paths, side by side, at the paper's Hopper settings
(RMAD-PPO, batch 8000 = 16 envs x 500 steps, 10 epochs of minibatches of 64, std 1).

    cd benchmarks && ../.venv/bin/python brax_robots.py [--out ../results/bench]

1. Raw stepping: `hopper-brax`'s vectorised step (Brax plus the paper's noise, automatic resets)
   under `lax.scan` with random actions, 25 x 16 envs over every device: the ceiling of training.
2. Training end to end, compilation cached: 25 hopper-brax runs (5 levels x 5 seeds) vmapped over
   every device, the same on one device (one core: a Ray task's unit), and 1 run; env steps/s and
   the learner's overhead over raw stepping, all timed in turns (median of `--repeats`).
   Walker2d the same at its paper batch (4000: 8 envs x 500), for the projections of its budget.
3. The peers on the same task, same PPO settings: the PyBullet Hopper (`hopper`) on the host path
   (one run in one process, the unit of a host sweep; its steady state from two budgets, as
   `robot_cost.py` measures it), and SB3's PPO on `rewardrisk/HopperBrax-v0`, the same Brax
   dynamics through the library's gymnasium adapter (one env, one torch thread, n_steps 8000).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from rewardrisk.training import use_cpu_devices

DEVICES = use_cpu_devices()  # before JAX computes anything: one device per core

import jax  # noqa: E402
from common import fmt_rate, machine, prepare, side_by_side, table  # noqa: E402

from rewardrisk import envs  # noqa: E402
from rewardrisk.rl.rollout import reset_envs, step_envs  # noqa: E402
from rewardrisk.training import paper_config, train  # noqa: E402

BATCH, N_ENVS, SWEEP_RUNS = 8000, 16, 25


def raw_stepping(n_envs: int, n_steps: int, devices: int):
    """A prepared program (as `common.prepare` returns) stepping n_envs noisy Hoppers n_steps times
    with uniform random actions, the envs split over `devices`."""
    env = envs.make("hopper-brax")

    def run_block(key, carry):
        def one(carry, key):
            k_act, k_env = jax.random.split(key)
            action = jax.random.uniform(k_act, (carry.obs.shape[0], 3), minval=-1.0, maxval=1.0)
            carry, reward, *_ = step_envs(env, k_env, carry, action, env.gamma)
            return carry, reward.sum()

        return jax.lax.scan(one, carry, jax.random.split(key, n_steps))

    placed = jax.local_devices()[:devices]
    per_device = -(-n_envs // len(placed))
    program = jax.jit(run_block)
    blocks = []
    for i, device in enumerate(placed):
        key = jax.device_put(jax.random.PRNGKey(i), device)
        carry = jax.device_put(reset_envs(env, jax.random.PRNGKey(100 + i), per_device), device)
        blocks.append((key, carry))

    def run():
        jax.block_until_ready([program(*b) for b in blocks])

    t0 = time.perf_counter()
    run()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    run()
    return run, per_device * len(placed) * n_steps, max(first - (time.perf_counter() - t0), 0.0)


def host_rate(iterations: tuple[int, int]) -> dict:
    """The PyBullet host path's steady-state env steps/s of one run (the difference of two budgets)."""
    seconds = []
    for n in iterations:
        config = paper_config("hopper", "rmad-ppo", total_steps=n * BATCH, batch_size=BATCH, n_envs=N_ENVS)
        t0 = time.perf_counter()
        train(config, [0.5], [0], progress=False)
        seconds.append(time.perf_counter() - t0)
    steps = (iterations[1] - iterations[0]) * BATCH
    return {"rate": steps / (seconds[1] - seconds[0]), "seconds": seconds, "iterations": list(iterations)}


def sb3_rate(total_steps: int, repeats: int) -> dict:
    """SB3 PPO on the gymnasium registration of hopper-brax, with our PPO settings. One env instance
    serves every repeat, its compiled step warmed up before the first."""
    import gymnasium
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    env = gymnasium.make("rewardrisk/HopperBrax-v0")
    env.reset(seed=0)
    env.step(env.action_space.sample())  # compiles the adapter's reset and step
    net = dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh, log_std_init=0.0)
    kwargs = dict(
        n_steps=BATCH,
        batch_size=64,
        n_epochs=10,
        learning_rate=3e-4,
        clip_range=0.2,
        ent_coef=0.0,
        gae_lambda=0.95,
        gamma=0.999,
        max_grad_norm=0.5,
        policy_kwargs=net,
    )
    rates = []
    for r in range(repeats):
        model = PPO("MlpPolicy", env, seed=r, device="cpu", verbose=0, **kwargs)
        t0 = time.perf_counter()
        model.learn(total_timesteps=total_steps)
        rates.append(total_steps / (time.perf_counter() - t0))
    return {"rate": statistics.median(rates), "min": min(rates), "max": max(rates)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=2, help="training iterations per timed call")
    parser.add_argument("--host-iterations", type=int, nargs=2, default=(2, 6))
    parser.add_argument("--sb3-steps", type=int, default=BATCH, help="SB3's budget per repeat (one rollout: 8000)")
    parser.add_argument("--sb3-repeats", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    print(machine(), f"{DEVICES} JAX devices", flush=True)

    sweep_envs = SWEEP_RUNS * N_ENVS
    programs = {
        "raw stepping, 25 x 16 envs": raw_stepping(sweep_envs, 500 * args.iterations, DEVICES),
        "raw stepping, 16 envs": raw_stepping(N_ENVS, 500 * args.iterations, 1),
        "hopper-brax, 25 runs": prepare("hopper-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, DEVICES),
        "hopper-brax, 25 runs, 1 device": prepare("hopper-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, 1),
        "hopper-brax, 1 run": prepare("hopper-brax", "rmad-ppo", 1, args.iterations, 1),
        # Walker2d at its paper batch (4000 = 8 envs x 500): what its projections are made from
        "walker-brax, 25 runs": prepare("walker-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, DEVICES),
        "walker-brax, 25 runs, 1 device": prepare("walker-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, 1),
    }
    for name, (_, _, compile_s) in programs.items():
        print(f"prepared {name} (compile {compile_s:.0f} s)", flush=True)
    ours = side_by_side(programs, args.repeats)
    host = host_rate(tuple(args.host_iterations))
    print(f"PyBullet host path, 1 run: {host['rate']:,.0f} steps/s", flush=True)
    sb3 = sb3_rate(args.sb3_steps, args.sb3_repeats)
    print(f"SB3 PPO on rewardrisk/HopperBrax-v0: {fmt_rate(sb3)} steps/s", flush=True)

    sweep, single = ours["hopper-brax, 25 runs"], ours["hopper-brax, 1 run"]
    raw_sweep, raw_single = ours["raw stepping, 25 x 16 envs"], ours["raw stepping, 16 envs"]
    overhead = {"25 runs": raw_sweep["rate"] / sweep["rate"] - 1, "1 run": raw_single["rate"] / single["rate"] - 1}
    rows = [[name, fmt_rate(r), f"{r['compile_s']:.0f}"] for name, r in ours.items()]
    rows += [
        ["PyBullet `hopper`, host path, 1 run", f"{host['rate']:,.0f}", "-"],
        ["SB3 PPO on `rewardrisk/HopperBrax-v0`", fmt_rate(sb3), "-"],
    ]
    print(table(["program", "env steps/s", "compile s"], rows))
    ratios = {
        "25 runs / PyBullet host (1 process)": sweep["rate"] / host["rate"],
        f"25 runs / PyBullet host ({DEVICES} processes, linear)": sweep["rate"] / (DEVICES * host["rate"]),
        "1 run / PyBullet host": single["rate"] / host["rate"],
        "1 run / SB3 on the same Brax env": single["rate"] / sb3["rate"],
        "25 runs / SB3 on the same Brax env": sweep["rate"] / sb3["rate"],
    }
    for name, value in ratios.items():
        print(f"{name}: {value:.1f}x")
    for name, value in overhead.items():
        print(f"learner overhead over raw stepping, {name}: {value:.0%}")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "brax_robots.json").write_text(
            json.dumps(
                {
                    "machine": machine(),
                    "devices": DEVICES,
                    "ours": ours,
                    "host": host,
                    "sb3": sb3,
                    "ratios": ratios,
                    "learner_overhead": overhead,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
