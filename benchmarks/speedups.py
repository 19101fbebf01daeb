"""What the cheaper paths buy, each against the path it replaces, side by side.

    cd benchmarks && ../.venv/bin/python speedups.py [--out ../results/bench]

1. TRPO at PPO's cost: env steps/s of every paper algorithm at the paper's
   bandit settings (1 run, and 25 vmapped runs, one device), the TRPO family
   with Fisher-vector products on every 5th sample (the presets) and on all of
   them; TRPO family / PPO family.
2. Every core in one process: one `train` of 25 bandit runs (rmad-ppo, 5
   levels x 5 seeds, 100k steps each) on every device against one, wall time of
   `train` (its programs loaded from the on-disk cache, as a repeated CLI call does).
3. Evaluation on every device: the evaluation of rmad-ppo's 25 runs of the bandit quick sweep
   (as `sweep` evaluates them) on every device against one, its programs compiled.
4. No compile tax: `rewardrisk train --env bandit --algo rmad-ppo --lam 0.58
   --steps 4000` in a new process, three times: with an empty compile cache,
   with the cache (`--force` retrains), and finished (read back).
5. One compile for every device: a first two-device `rewardrisk train` (4 runs,
   8,000 steps, empty compile caches) with each program's second device copy
   loaded from the first one's compile (`compute.devices.share_cpu_executables`,
   as the CLI runs) against each device compiling its own copy (the same command
   with that function turned into a no-op). `--only make-run`: the same for `make
   run`'s `rewardrisk reproduce bandit --quick`.
Every figure is the median of 3 (min-max in brackets), repeats taken in turns.
"""

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import fmt_rate, levels_for, machine, prepare, side_by_side, table

PPO_FAMILY = ["ppo", "rmad-ppo", "rcvar-ppo"]
TRPO_FAMILY = ["trpo", "rmad-trpo", "rcvar-trpo", "trvo"]


def trpo_cost(repeats: int) -> tuple[list, dict]:
    from rewardrisk.training import paper_config

    rows, results = [], {}
    for n_runs, iterations in ((1, 100), (25, 20)):
        programs = {algo: prepare("bandit", algo, n_runs, iterations) for algo in PPO_FAMILY + TRPO_FAMILY}
        for algo in TRPO_FAMILY:
            every_sample = dataclasses.replace(paper_config("bandit", algo).update, fvp_subsample=1)
            programs[f"{algo}, all samples"] = prepare("bandit", algo, n_runs, iterations, trpo=every_sample)
        timed = side_by_side(programs, repeats)
        results[n_runs] = timed
        ppo = statistics.mean(timed[a]["rate"] for a in PPO_FAMILY)
        for name, r in timed.items():
            rows.append([n_runs, name, fmt_rate(r), f"{r['rate'] / ppo:.2f}"])
        trpo = statistics.mean(timed[a]["rate"] for a in TRPO_FAMILY)
        full = statistics.mean(timed[f"{a}, all samples"]["rate"] for a in TRPO_FAMILY)
        rows.append(
            [n_runs, "**TRPO family / PPO family**", "", f"**{trpo / ppo:.2f}** (all samples: {full / ppo:.2f})"]
        )
        print(rows[-1], flush=True)
    return rows, results


def devices_speedup(cores: int, repeats: int) -> tuple[list, dict]:
    from rewardrisk.errors import quiet_coherence
    from rewardrisk.training import PAPER_LEVELS, paper_config, train

    config = paper_config("bandit", "rmad-ppo", total_steps=100_000)
    levels = PAPER_LEVELS["bandit"]["lam"]
    walls = {1: [], cores: []}
    with quiet_coherence():
        for devices in walls:  # warm-up: compiles into the cache
            train(config, levels, range(5), progress=False, devices=devices)
        for _ in range(repeats):
            for devices in walls:
                walls[devices].append(train(config, levels, range(5), progress=False, devices=devices).wall_time)
    median = {d: statistics.median(w) for d, w in walls.items()}
    rows = [
        [
            d,
            f"{median[d]:.1f} ({min(w):.1f}-{max(w):.1f})",
            f"{25 * 100_000 / median[d]:,.0f}",
            f"{median[1] / median[d]:.2f}x",
        ]
        for d, w in walls.items()
    ]
    print(rows, flush=True)
    return rows, {"walls": {str(d): w for d, w in walls.items()}}


def trpo_train(cores: int, repeats: int) -> tuple[list, dict]:
    """The TRPO family against rmad-ppo end to end: one whole `train` of 25 bandit runs x 100k steps
    on every device, its programs loaded from the on-disk cache (a warm-up compiles them), in turns."""
    from rewardrisk.errors import quiet_coherence
    from rewardrisk.training import paper_config, train

    algos = ["rmad-ppo", "rcvar-ppo", "rmad-trpo", "rcvar-trpo", "trvo"]
    configs = {a: paper_config("bandit", a, total_steps=100_000) for a in algos}
    levels = {a: levels_for("bandit", a, 5) for a in algos}
    walls: dict = {a: [] for a in algos}
    with quiet_coherence():
        for a in algos:  # warm-up: compiles into the cache
            train(configs[a], levels[a], range(5), progress=False, devices=cores)
        for _ in range(repeats):
            for a in algos:
                walls[a].append(train(configs[a], levels[a], range(5), progress=False, devices=cores).wall_time)
    base = statistics.median(walls["rmad-ppo"])
    rows = []
    for a, w in walls.items():
        m = statistics.median(w)
        rows.append([a, f"{m:.1f} ({min(w):.1f}-{max(w):.1f})", f"{25 * 100_000 / m:,.0f}", f"{base / m:.2f}"])
    print(rows, flush=True)
    return rows, {"walls": walls}


def evaluation_devices(cores: int, repeats: int) -> tuple[list, dict]:
    """The evaluation of one algorithm of the bandit quick sweep (its 25 runs as `sweep` evaluates them:
    the config's episodes, alphas, histogram samples and bootstrap) on every device against one."""
    import jax
    import numpy as np

    from rewardrisk.errors import quiet_coherence
    from rewardrisk.evaluation import evaluate as evaluate_policies
    from rewardrisk.experiments.config import load_config
    from rewardrisk.rl.trained import TrainedPolicy
    from rewardrisk.training import Trainer

    config = load_config("bandit", "quick")
    group = next(g for g in config.algorithms if g.algo == "rmad-ppo")
    levels = np.repeat(np.asarray(group.levels, float), len(config.seeds))
    seeds = np.tile(np.asarray(config.seeds), len(group.levels))
    trainer = Trainer(group.config)
    params = jax.jit(jax.vmap(trainer.init))(jax.vmap(jax.random.PRNGKey)(np.asarray(seeds))).policy_params
    ev = config.evaluation
    walls: dict[int, list[float]] = {1: [], cores: []}

    def evaluate(devices):
        os.environ["REWARDRISK_DEVICES"] = str(devices)
        t0 = time.perf_counter()
        with quiet_coherence():
            objectives = [trainer.algorithm.make_objective(float(level)) for level in levels]
            policies = TrainedPolicy.of(trainer.env, trainer.policy, jax.tree.map(np.asarray, params))
            evaluate_policies(policies, trainer.env, objectives, trainer.gamma, levels=levels, seeds=seeds, settings=ev)
        return time.perf_counter() - t0

    for devices in walls:  # warm-up: each block shape compiles once
        evaluate(devices)
    for _ in range(repeats):
        for devices in walls:
            walls[devices].append(evaluate(devices))
    os.environ.pop("REWARDRISK_DEVICES", None)
    median = {d: statistics.median(w) for d, w in walls.items()}
    rows = [
        [d, len(seeds), f"{median[d]:.2f} ({min(w):.2f}-{max(w):.2f})", f"{median[1] / median[d]:.2f}x"]
        for d, w in walls.items()
    ]
    print(rows, flush=True)
    return rows, {"walls": {str(d): w for d, w in walls.items()}}


def second_train(repeats: int) -> tuple[list, dict]:
    exe = Path(sys.executable).with_name("rewardrisk")
    args = ["train", "--env", "bandit", "--algo", "rmad-ppo", "--lam", "0.58", "--steps", "4000"]
    walls = {"empty cache": [], "cached, --force": [], "finished (read back)": []}
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, "REWARDRISK_CACHE_DIR": str(Path(tmp) / "cache")}
            env.pop("JAX_COMPILATION_CACHE_DIR", None)
            out = ["--out", str(Path(tmp) / "run")]
            for name, extra in (("empty cache", []), ("cached, --force", ["--force"]), ("finished (read back)", [])):
                t0 = time.perf_counter()
                subprocess.run([str(exe), *args, *out, *extra], env=env, check=True, capture_output=True)
                walls[name].append(time.perf_counter() - t0)
    rows = [[name, f"{statistics.median(w):.1f} ({min(w):.1f}-{max(w):.1f})"] for name, w in walls.items()]
    print(rows, flush=True)
    return rows, walls


CLI = "import sys; from rewardrisk.cli import run; sys.argv[0] = 'rewardrisk'; run()"  # the script's entry point
APART = "import rewardrisk.compute.devices as d; d.share_cpu_executables = lambda: False; " + CLI


FIRST_TRAIN = ["train", "--env", "bandit", "--algo", "rmad-ppo", "--lam", "0.58", "--seeds", "4", "--steps", "8000"]
REPRODUCE = ["reproduce", "bandit", "--quick"]  # `make run`'s command


def first_command_on_devices(args: list[str], repeats: int) -> tuple[list, dict]:
    commands = {"shared (the CLI)": CLI, "each device its own copy": APART}
    walls: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(repeats):
        for name, command in commands.items():
            with tempfile.TemporaryDirectory() as tmp:
                env = {**os.environ, "REWARDRISK_CACHE_DIR": str(Path(tmp) / "cache"), "REWARDRISK_DEVICES": "2"}
                env.pop("JAX_COMPILATION_CACHE_DIR", None)
                t0 = time.perf_counter()
                subprocess.run(
                    [sys.executable, "-c", command, *args, "--out", str(Path(tmp) / "run"), "--no-progress"],
                    env=env,
                    check=True,
                    capture_output=True,
                )
                walls[name].append(time.perf_counter() - t0)
    rows = [[name, f"{statistics.median(w):.1f} ({min(w):.1f}-{max(w):.1f})"] for name, w in walls.items()]
    print(rows, flush=True)
    return rows, walls


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="../results/bench")
    parser.add_argument("--repeats", type=int, default=3)
    parts_all = ["trpo", "trpo-train", "devices", "evaluation", "train", "compile", "make-run"]
    parser.add_argument("--only", choices=parts_all, nargs="*", default=parts_all)
    args = parser.parse_args()
    import jax

    from rewardrisk.training import use_cpu_devices

    cores = use_cpu_devices()  # before JAX's first computation
    cache = tempfile.mkdtemp(prefix="rewardrisk-bench-cache-")  # compiled programs on disk, as the CLI keeps them
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    print(machine(), f"devices {cores}", flush=True)
    parts, data = [f"machine: {machine()}, {cores} devices"], {}
    if "trpo" in args.only:
        rows, data["trpo"] = trpo_cost(args.repeats)
        parts.append(table(["runs", "algorithm", "steps/s", "/ PPO family"], rows))
    if "trpo-train" in args.only:
        rows, data["trpo-train"] = trpo_train(cores, args.repeats)
        parts.append(
            table(["algorithm", "train wall s (25 runs x 100k steps)", "steps/s", "rmad-ppo's wall / its"], rows)
        )
    if "devices" in args.only:
        rows, data["devices"] = devices_speedup(cores, args.repeats)
        parts.append(table(["devices", "train wall s (25 runs x 100k steps)", "steps/s", "speed-up"], rows))
    if "evaluation" in args.only:
        rows, data["evaluation"] = evaluation_devices(cores, args.repeats)
        parts.append(table(["devices", "runs", "evaluation wall s (one algorithm, quick profile)", "speed-up"], rows))
    if "train" in args.only:
        rows, data["train"] = second_train(args.repeats)
        parts.append(table(["second `rewardrisk train` (4,000 steps)", "wall s"], rows))
    if "compile" in args.only:
        rows, data["compile"] = first_command_on_devices(FIRST_TRAIN, args.repeats)
        parts.append(table(["first two-device `rewardrisk train` (4 runs, 8,000 steps)", "wall s"], rows))
    if "make-run" in args.only:
        rows, data["make-run"] = first_command_on_devices(REPRODUCE, args.repeats)
        parts.append(table(["first `rewardrisk reproduce bandit --quick` (`make run`)", "wall s"], rows))
    text = "\n\n".join(parts)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    suffix = "" if len(args.only) == len(parts_all) else "-" + "-".join(args.only)
    (out / f"speedups{suffix}.md").write_text(text + "\n")
    (out / f"speedups{suffix}.json").write_text(json.dumps(data, indent=1))


if __name__ == "__main__":
    main()
