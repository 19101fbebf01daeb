"""Long runs keep their memory flat: the process's resident memory (RSS) sampled after every chunk
of a long host run and of a long JAX sweep, as `rewardrisk train` runs them (progress bar,
checkpoints after every chunk, the metrics history).

    .venv/bin/python benchmarks/memory.py [--host-steps 1000000] [--jax-steps 2000000] [--out results/bench]

host: rmad-ppo on the noisy PyBullet Hopper, one run, 8 sync envs, 1M steps, 100 chunks;
jax:  rmad-ppo on the bandit, 25 runs (5 levels x 5 seeds), 2M steps each (50M in all), 100 chunks.

Prints and writes (memory.json) the RSS after the first chunk, at the middle and at the end, and
the growth per chunk over the second half (a least-squares slope): what a leak would show. What
the history of per-iteration metrics must take (its arrays' bytes) is printed beside it.
"""

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from rewardrisk.training import paper_config, train

CHUNKS = 100


def rss_mib() -> float:
    with open(f"/proc/{os.getpid()}/status") as status:
        kib = next(int(line.split()[1]) for line in status if line.startswith("VmRSS:"))
    return kib / 1024


def measure(name, config, levels, seeds):
    samples: list[tuple[int, float]] = []

    def on_chunk(done, total, metrics):
        samples.append((done, rss_mib()))

    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as checkpoints:
        result = train(
            config, levels, seeds, progress=True, chunks=CHUNKS, checkpoint_dir=checkpoints, on_chunk=on_chunk
        )
    wall = time.perf_counter() - start
    steps = np.array([s for s, _ in samples], float)
    rss = np.array([r for _, r in samples])
    half = len(rss) // 2
    slope = float(np.polyfit(np.arange(len(rss) - half), rss[half:], 1)[0]) if len(rss) - half >= 2 else 0.0
    history = sum(np.asarray(v).nbytes for v in result.metrics.values()) / 2**20
    row = {
        "name": name,
        "runs": len(seeds),
        "steps_per_run": int(steps[-1]),
        "chunks": len(rss),
        "wall_seconds": round(wall, 1),
        "rss_first_mib": round(float(rss[0]), 1),
        "rss_middle_mib": round(float(rss[half]), 1),
        "rss_last_mib": round(float(rss[-1]), 1),
        "rss_max_mib": round(float(rss.max()), 1),
        "growth_per_chunk_second_half_mib": round(slope, 3),
        "metrics_history_mib": round(history, 2),
    }
    print(json.dumps(row))
    return row


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--host-steps", type=int, default=1_000_000)
    parser.add_argument("--jax-steps", type=int, default=2_000_000)
    parser.add_argument("--skip-host", action="store_true")
    parser.add_argument("--skip-jax", action="store_true")
    parser.add_argument("--out", default="results/bench")
    args = parser.parse_args()
    rows = []
    if not args.skip_jax:
        jax_config = paper_config("bandit", "rmad-ppo", total_steps=args.jax_steps)
        levels = np.repeat([0.0, 0.1, 0.2, 0.3, 0.4], 5)
        rows.append(measure("jax bandit sweep", jax_config, levels, np.tile(np.arange(5), 5)))
    if not args.skip_host:
        host_config = paper_config("hopper", "rmad-ppo", total_steps=args.host_steps, n_envs=8)
        rows.append(measure("host hopper run", host_config, [0.5], [0]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "memory" + ("-host" if args.skip_jax else "") + ("-jax" if args.skip_host else "")
    (out / f"{name}.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
