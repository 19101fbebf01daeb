"""Cost of a million training steps on the noisy robots at the paper's settings, on this machine.

Each robot is trained through the real pipeline (`training.train`: host rollouts and the
jitted update, one run in one process, as one unit of a sweep) for two budgets; the
difference of their wall times over the difference of their steps is the steady-state cost,
free of start-up and compilation. docs/cluster.md plans the paper's full budgets from it.

    ../.venv/bin/python robot_cost.py --out ../results/bench/robot_cost.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from rewardrisk.training import paper_config, train

# the paper's batch and envs (docs/math.md §6): whole episodes of 500 steps per env
ROBOTS = {"hopper": dict(batch_size=8000, n_envs=16), "walker": dict(batch_size=4000, n_envs=8)}


def seconds(env: str, steps: int, **settings) -> float:
    config = paper_config(env, "rmad-ppo", total_steps=steps, **settings)
    start = time.perf_counter()
    train(config, [0.5], [0], progress=False)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS))
    parser.add_argument("--iterations", type=int, nargs=2, default=(2, 8), help="the two budgets, in iterations")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    results = {}
    for env in args.robots:
        batch = ROBOTS[env]["batch_size"]
        short, long = (n * batch for n in args.iterations)
        t_short, t_long = seconds(env, short, **ROBOTS[env]), seconds(env, long, **ROBOTS[env])
        per_million = (t_long - t_short) / (long - short) * 1e6
        results[env] = {
            "batch_size": batch,
            "n_envs": ROBOTS[env]["n_envs"],
            "steps": [short, long],
            "seconds": [t_short, t_long],
            "seconds_per_million_steps": per_million,
            "steps_per_second": 1e6 / per_million,
        }
        print(
            f"{env}: {per_million:,.0f} s per million steps ({1e6 / per_million:,.0f} steps/s; "
            f"{short:,} steps in {t_short:.1f} s, {long:,} in {t_long:.1f} s)",
            flush=True,
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
