"""Sample efficiency on the bandit, and the wall time of the whole paper sweep.

    .venv/bin/python benchmarks/sample_efficiency.py [--steps 500000] [--jobs 2] [--devices 1] [--out results/bench]

Trains the paper's bandit sweep (rmad-ppo, rmad-trpo, rcvar-ppo, rcvar-trpo,
trvo; 5 levels x 5 seeds each as one vmapped program per algorithm, `--jobs`
algorithms at a time in separate processes, each on `--devices` JAX devices,
by default the cores / jobs). Every `--every` env steps it
scores each run's deterministic policy exactly (closed-form objective of its
mean action, docs/math.md §6) and reports, per algorithm and level, the env steps until
the mean over seeds first comes within 0.02 of the optimum (and whether it
stays there). Prints the whole sweep's wall time (compile included).
"""

import argparse
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

from common import machine, table

ALGOS = ["rmad-ppo", "rmad-trpo", "rcvar-ppo", "rcvar-trpo", "trvo"]
TOLERANCE = 0.02


def curve(algo: str, steps: int, every: int, seeds: int, devices: int = 1) -> dict:
    from rewardrisk.training import use_cpu_devices

    use_cpu_devices(devices)  # a fresh (spawned) process: before JAX's first computation
    import jax
    import jax.numpy as jnp
    import numpy as np

    from rewardrisk.compute.devices import join_runs, split_runs
    from rewardrisk.errors import quiet_coherence
    from rewardrisk.evaluation.optimum import exact_optimum
    from rewardrisk.training import PAPER_LEVELS, Trainer, paper_config

    t0 = time.perf_counter()
    trainer = Trainer(paper_config("bandit", algo, total_steps=steps))
    levels = PAPER_LEVELS["bandit"][trainer.algorithm.risk_param]
    run_levels = jnp.asarray(np.repeat(levels, seeds), jnp.float32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(np.tile(np.arange(seeds), len(levels))))
    per_chunk = max(every // trainer.batch_size, 1)
    program = jax.jit(jax.vmap(lambda s, lv: trainer.run(s, lv, per_chunk)))
    state = jax.jit(jax.vmap(trainer.init))(keys)
    obs = trainer.env.observe(trainer.env.reset(jax.random.PRNGKey(0))[1])
    mean_action = jax.jit(jax.vmap(lambda p: trainer.policy.mode(trainer.policy.distribution(p, obs))[0]))
    with quiet_coherence():
        optimum = [exact_optimum("bandit", algo, lv)["exact_value"] for lv in levels]
        objectives = [trainer.algorithm.make_objective(lv) for lv in levels]
    n_runs = len(levels) * seeds
    placed = jax.local_devices()[:devices]  # one block of runs per device, as training.train does
    blocks = [jax.device_put(b, d) for b, d in zip(split_runs((state, run_levels), len(placed)), placed)]
    done, history = 0, []
    while done < trainer.n_iterations:
        blocks = [(program(s, lv)[0], lv) for s, lv in blocks]
        done += per_chunk
        actions = join_runs([mean_action(s.policy_params) for s, _ in blocks], n_runs).reshape(len(levels), seeds)
        values = np.stack([trainer.env.closed_form(actions[i], objectives[i]) for i in range(len(levels))])
        history.append({"steps": done * trainer.batch_size, "mean": values.mean(1).tolist()})
    return {"algo": algo, "levels": levels, "optimum": optimum, "history": history, "seconds": time.perf_counter() - t0}


def _curve(args):
    return curve(*args)


def first_within(result, i):
    """Env steps until the mean over seeds is within TOLERANCE of the optimum (None: never),
    and whether it stays within from then on."""
    gaps = [result["optimum"][i] - h["mean"][i] for h in result["history"]]
    hit = next((k for k, g in enumerate(gaps) if g <= TOLERANCE), None)
    if hit is None:
        return None, False, gaps[-1]
    return result["history"][hit]["steps"], all(g <= TOLERANCE for g in gaps[hit:]), gaps[-1]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--every", type=int, default=10_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--devices", type=int, default=None, help="JAX devices per process [default: the cores / jobs]")
    parser.add_argument("--algos", nargs="*", default=ALGOS)
    parser.add_argument("--out", default="results/bench")
    args = parser.parse_args()
    devices = args.devices or max(1, len(os.sched_getaffinity(0)) // args.jobs)
    if args.jobs == 1:  # the curves run in this process: its devices before machine() starts JAX
        from rewardrisk.training import use_cpu_devices

        use_cpu_devices(devices)
    print(machine(), f"--jobs {args.jobs}, {devices} device(s) each", flush=True)
    t0 = time.perf_counter()
    work = [(a, args.steps, args.every, args.seeds, devices) for a in args.algos]
    if args.jobs > 1:
        with mp.get_context("spawn").Pool(args.jobs) as pool:
            results = pool.map(_curve, work, chunksize=1)
    else:
        results = [curve(*w) for w in work]
    total = time.perf_counter() - t0
    rows = []
    for res in results:
        for i, level in enumerate(res["levels"]):
            steps, stays, final_gap = first_within(res, i)
            rows.append(
                [
                    res["algo"],
                    f"{level:g}",
                    f"{res['optimum'][i]:.4f}",
                    "never" if steps is None else f"{steps:,}",
                    "yes" if stays else "no",
                    f"{final_gap:.4f}",
                ]
            )
    per_algo = ", ".join(f"{r['algo']} {r['seconds']:.0f} s" for r in results)
    text = (
        f"machine: {machine()}\n\nwhole sweep: {len(args.algos)} algorithms x {len(results[0]['levels'])} levels x "
        f"{args.seeds} seeds x {args.steps:,} steps, --jobs {args.jobs} x {devices} device(s): {total:.0f} s wall "
        f"(per algorithm: {per_algo})\n\n"
        + table(
            ["algorithm", "level", "optimum", f"env steps to gap <= {TOLERANCE}", "stays within", "final gap"], rows
        )
        + "\n"
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sample-efficiency.md").write_text(text)
    (out / "sample-efficiency.json").write_text(json.dumps({"total_seconds": total, "results": results}, indent=2))
    print(text)


if __name__ == "__main__":
    main()
