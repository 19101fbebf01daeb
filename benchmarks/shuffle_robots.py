"""The minibatches' shuffle on the robots: a 25-run hopper-brax sweep with 64-bit packed keys (ours)
against the same sweep with `jax.random.permutation` beyond 32-bit keys (as it was), beside raw
stepping, all on every device and timed in turns.

    cd benchmarks && ../.venv/bin/python shuffle_robots.py [--repeats 5] [--out ../results/bench]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rewardrisk.training import use_cpu_devices

DEVICES = use_cpu_devices()  # before JAX computes anything: one device per core

from brax_robots import N_ENVS, SWEEP_RUNS, raw_stepping  # noqa: E402
from common import fmt_rate, machine, prepare, shuffle_key_bits, side_by_side, table  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=2, help="training iterations per timed call")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    print(machine(), f"{DEVICES} JAX devices", flush=True)
    programs = {"raw stepping, 25 x 16 envs": raw_stepping(SWEEP_RUNS * N_ENVS, 500 * args.iterations, DEVICES)}
    programs["hopper-brax, 25 runs (64-bit keys)"] = prepare(
        "hopper-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, DEVICES
    )
    with shuffle_key_bits((32,)):
        programs["hopper-brax, 25 runs (jax.random.permutation)"] = prepare(
            "hopper-brax", "rmad-ppo", SWEEP_RUNS, args.iterations, DEVICES
        )
    ours = side_by_side(programs, args.repeats)
    raw = ours["raw stepping, 25 x 16 envs"]["rate"]
    rows = [[name, fmt_rate(r), f"{r['rate'] / raw:.0%}", f"{r['compile_s']:.0f}"] for name, r in ours.items()]
    print(table(["program", "env steps/s", "/ raw stepping", "compile s"], rows))
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "shuffle_robots.json").write_text(json.dumps({"machine": machine(), "ours": ours}, indent=2))


if __name__ == "__main__":
    main()
