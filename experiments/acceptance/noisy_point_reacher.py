"""Acceptance run: Noisy Point Reacher at the paper's budget and levels.

Trains rmad-ppo, rmad-trpo, rcvar-ppo, rcvar-trpo and trvo (docs/math.md §6: 2M steps,
batch 2000, 5 seeds, one vmapped program per algorithm), evaluates every
trained deterministic policy on the same validation episodes (common random
numbers) as the brute-force fixed-speed family, and reports per level
gap = best fixed policy - mean over seeds of the trained policy. Target <= 0.05.

    .venv/bin/python experiments/acceptance/noisy_point_reacher.py [--steps 2000000] [--episodes 20000]
"""

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from rewardrisk import envs
from rewardrisk.evaluation.episodes import rollout_episodes
from rewardrisk.evaluation.optimum import family, fixed_policy_values
from rewardrisk.io import atomic_write_text
from rewardrisk.risk.occupancy import episode_sample
from rewardrisk.rl.algorithms import get_algorithm
from rewardrisk.rl.trained import actor
from rewardrisk.training import PAPER_LEVELS, Trainer, paper_config, train

ENV = "noisy-point-reacher"
ALGOS = ["rmad-trpo", "rcvar-ppo", "rcvar-trpo", "rmad-ppo", "trvo"]  # most telling first: each is saved as it ends
EVAL_SEED = 0  # the brute force's seed too: the same episodes' random numbers


def trained_values(result, episodes):
    trainer = Trainer(result.config)
    key = jax.random.PRNGKey(EVAL_SEED)
    levels = result.levels.repeat(len(result.seeds))

    def value(params, level):
        act = actor(trainer.policy, params, deterministic=True)
        rewards, lengths, *_ = rollout_episodes(trainer.env, act, key, episodes)
        r, w = episode_sample(rewards, trainer.gamma, lengths=lengths)
        return trainer.algorithm.make_objective(level).value(r, w)

    out = jax.lax.map(lambda x: value(*x), (result.state.policy_params, jax.numpy.asarray(levels, "float32")))
    return np.asarray(out).reshape(len(result.levels), len(result.seeds))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=2_000_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=20_000)
    parser.add_argument("--algos", nargs="*", default=ALGOS)
    parser.add_argument("--out", default="results/acceptance-noisy-point-reacher")
    args = parser.parse_args()
    rows, timings = [], {}
    grid = family(envs.make(ENV)).grid
    for name in args.algos:
        algo = get_algorithm(name)
        levels = PAPER_LEVELS[ENV][algo.risk_param]
        t0 = time.perf_counter()
        result = train(paper_config(ENV, name, total_steps=args.steps), levels, range(args.seeds), progress=True)
        timings[name] = time.perf_counter() - t0
        values = trained_values(result, args.episodes)
        brute = fixed_policy_values(ENV, name, levels, n_episodes=args.episodes, seed=EVAL_SEED)
        for i, level in enumerate(levels):
            best = int(np.argmax(brute[i]))
            rows.append(
                {
                    "algo": name,
                    "level": level,
                    "optimum": float(brute[i, best]),
                    "optimal_speed": float(grid[best]),
                    "trained_mean": float(values[i].mean()),
                    "trained_min": float(values[i].min()),
                    "gap": float(brute[i, best] - values[i].mean()),
                }
            )
        print(f"{name}: {timings[name]:.1f} s", flush=True)
        print_rows([r for r in rows if r["algo"] == name])
        # after every algorithm, so a long run that is stopped keeps what it finished
        atomic_write_text(
            Path(args.out) / "noisy_point_reacher.json",
            json.dumps({"rows": rows, "seconds": timings, "steps": args.steps, "seeds": args.seeds}, indent=2),
        )
    print_rows(rows)


def print_rows(rows):
    print(f"\n{'algo':11s} {'level':>7s} {'optimum':>8s} {'v*':>5s} {'trained':>8s} {'worst':>8s} {'gap':>7s}")
    for r in rows:
        print(
            f"{r['algo']:11s} {r['level']:7g} {r['optimum']:8.4f} {r['optimal_speed']:5.2f} {r['trained_mean']:8.4f} "
            f"{r['trained_min']:8.4f} {r['gap']:7.4f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
