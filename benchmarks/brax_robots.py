"""The noisy Hopper in JAX (Brax) against the host paths, side by side, at the paper's Hopper settings
(RMAD-PPO, batch 8000 = 16 envs x 500 steps, 10 epochs of minibatches of 64, std 1).

    cd benchmarks && ../.venv/bin/python brax_robots.py [--sweeps] [--out ../results/bench]

1. Raw stepping: `hopper-brax`'s vectorised step (Brax plus the paper's noise, automatic resets)
   under `lax.scan` with random actions, 25 x 16 envs over every device: the ceiling of training
   (and `walker-brax`'s, 25 x 8 envs). A sweep's rate over it is the learner's share.
2. Training end to end, compilation cached: 25 hopper-brax runs (5 levels x 5 seeds) vmapped over
   every device, the same on one device (one core: a Ray task's unit), and 1 run; env steps/s and
   the learner's overhead over raw stepping, all timed in turns (median of `--repeats`).
   Walker2d the same at its paper batch (4000: 8 envs x 500), for the projections of its budget.
3. The peers on the same task, same PPO settings: the PyBullet Hopper (`hopper`) on the host path
   (one run in one process, the unit of a host sweep; its steady state from two budgets, as
   `robot_cost.py` measures it), and SB3's PPO on `rewardrisk/HopperBrax-v0`, the same Brax
   dynamics through the library's gymnasium adapter (one env, one torch thread, n_steps 8000).
`--sweeps`: only the two 25-run sweeps on every device, their raw stepping and the PyBullet host path.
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
SWEEPS = (
    "raw stepping, 25 x 16 envs",
    "hopper-brax, 25 runs",
    "walker raw stepping, 25 x 8 envs",
    "walker-brax, 25 runs",
)


def raw_stepping(n_envs: int, n_steps: int, devices: int, name: str = "hopper-brax"):
    """A prepared program (as `common.prepare` returns) stepping n_envs noisy robots `name` n_steps
    times with uniform random actions, the envs split over `devices`."""
    env = envs.make(name)

    def run_block(key, carry):
        def one(carry, key):
            k_act, k_env = jax.random.split(key)
            shape = (carry.obs.shape[0], *env.action_space.shape)
            action = jax.random.uniform(k_act, shape, minval=-1.0, maxval=1.0)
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
    parser.add_argument(
        "--sweeps", action="store_true", help="only the 25-run sweeps on every device and their raw stepping (no SB3)"
    )
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    print(machine(), f"{DEVICES} JAX devices", flush=True)

    steps = 500 * args.iterations
    makers = {
        "raw stepping, 25 x 16 envs": lambda: raw_stepping(SWEEP_RUNS * N_ENVS, steps, DEVICES),
        "raw stepping, 16 envs": lambda: raw_stepping(N_ENVS, steps, 1),
        "hopper-brax, 25 runs": lambda: prepare("hopper-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, DEVICES),
        "hopper-brax, 25 runs, 1 device": lambda: prepare("hopper-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, 1),
        "hopper-brax, 1 run": lambda: prepare("hopper-brax", "rmad-ppo", 1, args.iterations, 1),
        # Walker2d at its paper batch (4000 = 8 envs x 500): what its projections are made from
        "walker raw stepping, 25 x 8 envs": lambda: raw_stepping(SWEEP_RUNS * 8, steps, DEVICES, "walker-brax"),
        "walker-brax, 25 runs": lambda: prepare("walker-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, DEVICES),
        "walker-brax, 25 runs, 1 device": lambda: prepare("walker-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, 1),
    }
    chosen = [name for name in makers if not args.sweeps or name in SWEEPS]
    programs = {name: makers[name]() for name in chosen}
    for name, (_, _, compile_s) in programs.items():
        print(f"prepared {name} (compile {compile_s:.0f} s)", flush=True)
    ours = side_by_side(programs, args.repeats)
    host = host_rate(tuple(args.host_iterations))
    print(f"PyBullet host path, 1 run: {host['rate']:,.0f} steps/s", flush=True)
    sb3 = None if args.sweeps else sb3_rate(args.sb3_steps, args.sb3_repeats)
    if sb3:
        print(f"SB3 PPO on rewardrisk/HopperBrax-v0: {fmt_rate(sb3)} steps/s", flush=True)

    rows = [[name, fmt_rate(r), f"{r['compile_s']:.0f}"] for name, r in ours.items()]
    rows.append(["PyBullet `hopper`, host path, 1 run", f"{host['rate']:,.0f}", "-"])
    if sb3:
        rows.append(["SB3 PPO on `rewardrisk/HopperBrax-v0`", fmt_rate(sb3), "-"])
    print(table(["program", "env steps/s", "compile s"], rows))
    rate = {name: r["rate"] for name, r in ours.items()}
    sweep = rate["hopper-brax, 25 runs"]
    ratios = {
        "25 runs / PyBullet host (1 process)": sweep / host["rate"],
        f"25 runs / PyBullet host ({DEVICES} processes, linear)": sweep / (DEVICES * host["rate"]),
    }
    if sb3:
        ratios["1 run / PyBullet host"] = rate["hopper-brax, 1 run"] / host["rate"]
        ratios["1 run / SB3 on the same Brax env"] = rate["hopper-brax, 1 run"] / sb3["rate"]
        ratios["25 runs / SB3 on the same Brax env"] = sweep / sb3["rate"]
    for name, value in ratios.items():
        print(f"{name}: {value:.1f}x")
    # the learner's share: a sweep's rate over raw stepping of as many envs in the same script
    shares = {
        "hopper-brax, 25 runs": sweep / rate["raw stepping, 25 x 16 envs"],
        "walker-brax, 25 runs": rate["walker-brax, 25 runs"] / rate["walker raw stepping, 25 x 8 envs"],
    }
    if sb3:
        shares["hopper-brax, 1 run"] = rate["hopper-brax, 1 run"] / rate["raw stepping, 16 envs"]
    overhead = {name: 1 / share - 1 for name, share in shares.items()}
    for name, share in shares.items():
        print(f"{name}: {share:.0%} of raw stepping (the learner adds {overhead[name]:.0%})")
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
                    "share_of_raw_stepping": shares,
                    "learner_overhead": overhead,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
