"""What docs/cluster.md's projections rest on, measured on this machine.

    cd benchmarks && ../.venv/bin/python cluster_scaling.py nodes [--out ../results/bench]
    cd benchmarks && ../.venv/bin/python cluster_scaling.py robots [--out ../results/bench]

`nodes`: a real multi-node Ray cluster on this machine (`ray.cluster_utils.Cluster`: a head
without CPUs, worker nodes of one CPU each, each its own raylet and object store). One sweep
group of 8 bandit runs split into 4 tasks of 2
runs (4 seeds x 2 levels, 400 iterations of 400 steps), on 1 and on 2 worker nodes (the scaling
ratio; each sweep a fresh directory, the compile cache warm from a first sweep), and the per-task
costs: a task's start on a fresh worker, the transfer of a block's checkpoint to the driver's
node, and what a node's first block costs beyond a later one (starting its worker, importing
JAX, compiling) with an empty and with a warm persistent cache.

`robots`: the paper's Brax Hopper and Walker2d (RMAD-PPO at their paper settings) trained as a
Ray task trains a block: k runs vmapped on one device, the process pinned to one core, for the
k a cluster of 8, 32 and 128 cores gives each task (13, 4 and 2 of 100 runs; 1: a lone run), steady state,
compiled once, median of 3 in turns.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from common import machine, pin_to_one_core

EIGHT_RUNS = """
name = "eight"
env = "bandit"
seeds = 4
total_steps = 160000
[train]
batch_size = 400
[evaluation]
episodes = 50
histogram_samples = 500
optimum_episodes = 200
bootstrap = 10
[algorithms.rmad-ppo]
lam = [0.0, 0.4]
"""


def timed_sweep(config, out: Path, address: str, runs_per_task: int) -> tuple[float, list[str]]:
    from rewardrisk.experiments.ray_backend import RayOptions
    from rewardrisk.experiments.sweep import sweep

    lines: list[str] = []
    t0 = time.perf_counter()
    sweep(
        config,
        out,
        progress=False,
        echo=lines.append,
        backend="ray",
        ray=RayOptions(address=address, runs_per_task=runs_per_task, checkpoint_every=4),
    )
    return time.perf_counter() - t0, lines


def block_seconds(lines: list[str]) -> list[float]:
    """Each block's seconds from its task's start, from the sweep's `ray: ... done` lines."""
    return [float(line.split(" runs in ")[1].split(" s")[0]) for line in lines if " done on " in line]


def nodes(args) -> dict:
    import jax
    import ray
    from ray.cluster_utils import Cluster

    from rewardrisk.experiments.config import load_config

    work = Path(tempfile.mkdtemp(prefix="rewardrisk-cluster-"))
    (work / "eight.toml").write_text(EIGHT_RUNS)
    config = load_config(work / "eight.toml")
    jax.config.update("jax_compilation_cache_dir", str(work / "cache"))  # the tasks take the driver's
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    out: dict = {}
    for n_workers, label in ((2, "2 worker nodes, cold cache"), (1, "1 worker node"), (2, "2 worker nodes")):
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
        for _ in range(n_workers):
            cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        try:
            if "task_start_s" not in out:
                probe = ray.remote(num_cpus=1)(lambda: os.getpid())
                t0 = time.perf_counter()
                ray.get(probe.remote())
                out["task_start_s"] = time.perf_counter() - t0  # a fresh worker process
                t0 = time.perf_counter()
                ray.get(probe.remote())
                out["task_start_warm_s"] = time.perf_counter() - t0  # a worker kept from the last task
            seconds, lines = timed_sweep(config, work / f"out-{len(out)}", cluster.address, runs_per_task=2)
            out[label] = {"wall_s": seconds, "block_s": block_seconds(lines)}
            print(label, f"{seconds:.1f} s", "blocks", block_seconds(lines), flush=True)
            if "checkpoint_bytes" not in out:
                out |= checkpoint_transfer(ray, config)
        finally:
            ray.shutdown()
            cluster.shutdown()
    out["scaling_2_over_1"] = out["1 worker node"]["wall_s"] / out["2 worker nodes"]["wall_s"]
    for label in ("2 worker nodes, cold cache", "2 worker nodes"):  # a node's first block against a later one
        blocks = out[label]["block_s"]
        out[label]["first_block_extra_s"] = statistics.median(sorted(blocks)[2:]) - statistics.median(
            sorted(blocks)[:2]
        )
    return out


def checkpoint_transfer(ray, config) -> dict:
    """Bytes of a 2-run block's checkpoint of this group, and the seconds to send it to an actor."""
    from rewardrisk.experiments.ray_backend import CheckpointKeeper
    from rewardrisk.experiments.units import train_unit

    folder = Path(tempfile.mkdtemp(prefix="rewardrisk-block-"))
    train_unit(config, "rmad-ppo", None, [0, 1], block=[0, 1], checkpoint_dir=folder, checkpoint_every=4, echo=print)
    files = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    keeper = ray.remote(num_cpus=0)(CheckpointKeeper).remote()
    ray.get(keeper.put.remote("warm-up", {"x": b""}, 0))
    t0 = time.perf_counter()
    ray.get(keeper.put.remote("block", files, 40))
    return {"checkpoint_bytes": sum(len(b) for b in files.values()), "checkpoint_send_s": time.perf_counter() - t0}


def robots(args) -> dict:
    core = pin_to_one_core()
    from common import prepare, side_by_side

    out = {"core": core}
    for env in ("hopper-brax", "walker-brax"):
        programs = {f"{k} runs": prepare(env, "rmad-ppo", k, args.iterations, 1) for k in (1, 2, 4, 13)}
        timed = side_by_side(programs)
        out[env] = timed
        for name, t in timed.items():
            print(env, name, f"{t['rate']:,.0f} steps/s ({t['min']:,.0f}-{t['max']:,.0f})", flush=True)
    return out


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("what", choices=["nodes", "robots"])
    parser.add_argument("--iterations", type=int, default=1, help="robots: iterations per timed call")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    print(machine(), flush=True)
    result = nodes(args) if args.what == "nodes" else robots(args)
    print(json.dumps(result, indent=1))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / f"cluster-{args.what}.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
