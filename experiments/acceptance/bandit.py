"""Acceptance run: the paper's bandit sweep against the exact optimum.

For rmad-ppo, rmad-trpo, rcvar-ppo, rcvar-trpo and trvo at the paper's levels
and budget (docs/math.md §6: 500k steps, batch 400, 5 seeds), trains all 25 runs of an
algorithm as one vmapped program, then scores each trained *deterministic*
policy (its mean action a) exactly with the closed-form objective of the
bandit. Reports per level the gap optimum - mean over seeds, the distance
of the mean |a| from the optimal action, and the share of updates that changed the
policy ("steps"; a TRPO line search that rejects every candidate changes nothing), and the training
policy's gap to mu*, the best mean action at its fixed noise ("gap mu*", exact; docs/math.md §6).
Targets: gap <= 0.02, action <= 0.05.

    .venv/bin/python experiments/acceptance/bandit.py [--steps 500000] [--out results/acceptance-bandit]
        [--line-search bound]   # RMAD-TRPO's line search (docs/math.md §4.1; default: first-order)
"""

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from rewardrisk import envs
from rewardrisk.evaluation.exact import stochastic_evaluation
from rewardrisk.evaluation.optimum import exact_optimum
from rewardrisk.io import atomic_write_text
from rewardrisk.rl.algorithms import get_algorithm
from rewardrisk.training import PAPER_LEVELS, Trainer, paper_config, train

ALGOS = ["rmad-ppo", "rmad-trpo", "rcvar-ppo", "rcvar-trpo", "trvo"]


def mean_actions(result):
    """The policies' mean actions [levels, seeds], as the env clips them, and their stds."""
    trainer = Trainer(result.config)
    obs = trainer.env.observe(trainer.env.reset(jax.random.PRNGKey(0))[1])
    mean, log_std = jax.vmap(lambda p: trainer.policy.distribution(p, obs))(result.state.policy_params)
    shape = (len(result.levels), len(result.seeds))
    raw = np.asarray(mean[:, 0], np.float64).reshape(shape)
    return np.abs(np.clip(raw, -1, 1)), raw, np.exp(np.asarray(log_std[:, 0], np.float64)).reshape(shape)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--algos", nargs="*", default=ALGOS)
    parser.add_argument("--out", default="results/acceptance-bandit")
    parser.add_argument("--line-search", default="first-order", choices=["first-order", "bound"])
    args = parser.parse_args()
    rows, timings = [], {}
    start = time.perf_counter()
    for name in args.algos:
        algo = get_algorithm(name)
        levels = PAPER_LEVELS["bandit"][algo.risk_param]
        t0 = time.perf_counter()
        config = paper_config("bandit", name, total_steps=args.steps, rmad_line_search=args.line_search)
        result = train(config, levels, range(args.seeds), progress=True)
        timings[name] = time.perf_counter() - t0
        actions, raw, stds = mean_actions(result)
        accepted = (np.asarray(result.metrics["kl"]) > 0).mean(axis=-1).reshape(len(levels), -1)  # TRPO: steps taken
        for i, level in enumerate(levels):
            exact = exact_optimum("bandit", name, level)
            env, objective = envs.make("bandit"), algo.make_objective(level)
            values = env.closed_form(actions[i], objective)
            # the training policy against mu*, the optimum of its own fixed noise (docs/math.md §6)
            stochastic = [stochastic_evaluation(env, m, s, objective) for m, s in zip(raw[i], stds[i])]
            rows.append(
                {
                    "algo": name,
                    "level": level,
                    "optimum": exact["exact_value"],
                    "optimal_action": exact["exact_action"],
                    "trained_mean": float(values.mean()),
                    "trained_min": float(values.min()),
                    "gap": exact["exact_value"] - float(values.mean()),
                    "mean_action": float(actions[i].mean()),
                    "action_error": abs(float(actions[i].mean()) - exact["exact_action"]),
                    "accepted": float(accepted[i].mean()),
                    "mu_star": stochastic[0]["stochastic_optimal_action"],
                    "stochastic_gap": float(np.mean([s["stochastic_gap"] for s in stochastic])),
                }
            )
        print(f"{name}: {timings[name]:.1f} s (compile included)", flush=True)
    total = time.perf_counter() - start
    print(
        f"\n{'algo':11s} {'level':>7s} {'optimum':>8s} {'trained':>8s} {'gap':>7s} {'a*':>6s} {'a':>6s} {'|da|':>6s} "
        f"{'steps':>6s} {'mu*':>6s} {'gap mu*':>8s}"
    )
    for r in rows:
        print(
            f"{r['algo']:11s} {r['level']:7g} {r['optimum']:8.4f} {r['trained_mean']:8.4f} {r['gap']:7.4f} "
            f"{r['optimal_action']:6.3f} {r['mean_action']:6.3f} {r['action_error']:6.3f} {r['accepted']:6.2f} "
            f"{r['mu_star']:6.3f} {r['stochastic_gap']:8.4f}"
        )
    print(f"\nwhole sweep ({len(args.algos)} algorithms x 25 runs x {args.steps} steps): {total:.1f} s")
    out = Path(args.out)
    atomic_write_text(
        out / "bandit.json",
        json.dumps(
            {"rows": rows, "seconds": timings, "total_seconds": total, "steps": args.steps, "seeds": args.seeds},
            indent=2,
        ),
    )


if __name__ == "__main__":
    main()
