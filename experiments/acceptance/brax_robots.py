"""The reduced paper sweeps of the noisy robots in JAX (docs/acceptance.md): `rewardrisk reproduce
hopper-brax --quick` (or walker-brax), then a table per algorithm and level and the paper's claim
checked: for lam <= 1/2 and every alpha, does any coherent run learn to fall?

    .venv/bin/python experiments/acceptance/brax_robots.py [--robot hopper-brax] [--out results/hopper-brax-quick]
    .venv/bin/python experiments/acceptance/brax_robots.py --config experiments/acceptance/walker-brax-reduced.toml
    .venv/bin/python experiments/acceptance/brax_robots.py --config hopper-brax-gait --per-seed   # Figures 9-10's pair

Resumable (a rerun keeps finished runs and redraws the figures). Per algorithm and level, mean over
seeds: the last 10 training iterations' J and RMAD, and the deterministic policy's validation J,
RMAD, RCVaR at the algorithm's alpha (0.1 elsewhere), volatility, fall rate, episode length and
forward velocity. A run "learned to fall" when its policy falls in at least half of the validation
episodes, on average 10 or more steps before the horizon (a lunge in the last steps is not a fall
that pays: its tail is a few steps long).
"""

import argparse
import json
from pathlib import Path

import pandas as pd

from rewardrisk.cli import main as cli

# A policy learned to fall when it falls in at least half of its validation episodes, on average at least
# EARLY steps before the horizon: a fall in the last few steps forfeits almost nothing (its tail is short).
FELL, EARLY, HORIZON = 0.5, 10, 500
COHERENT = {"rmad-ppo", "rmad-trpo", "rcvar-ppo", "rcvar-trpo"}


def learned_to_fall(rate: float, mean_length: float) -> bool:
    """Falls in at least half of the episodes, on average EARLY or more steps before the horizon."""
    return rate >= FELL and (HORIZON - mean_length) / rate >= EARLY


def is_coherent(run) -> bool:
    """Mean-RMAD with lam <= 1/2, or RCVaR at any alpha (docs/math.md §2.2)."""
    name, _, value = run.level.partition("=")
    return run.algo in COHERENT and (name != "lam" or float(value) <= 0.5)


def summarise(out: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    rows = []
    for run_dir in sorted(Path(out, "runs").glob("**/seed=*")):
        metrics = pd.read_parquet(run_dir / "metrics.parquet")
        ev = json.loads((run_dir / "evaluation.json").read_text())
        parts = run_dir.relative_to(Path(out, "runs")).parts
        last = metrics.tail(10)
        rows.append(
            {
                "algo": parts[0],
                "level": parts[1] if len(parts) == 3 else "-",
                "seed": int(parts[-1].partition("=")[2]),
                "train J": last.J.mean(),
                "train RMAD": last.rmad.mean(),
                "J": ev["J"],
                "RMAD": ev["rmad"],
                "RCVaR": ev["rcvar"],
                "volatility": ev["volatility"],
                "fall rate": ev["termination_rate"],
                "length": ev["episode_length"],
                "velocity": ev["forward_velocity"],
                "fell": learned_to_fall(ev["termination_rate"], ev["episode_length"]),
            }
        )
    runs = pd.DataFrame(rows)
    table = runs.drop(columns=["fell", "seed"]).groupby(["algo", "level"], sort=False).mean(numeric_only=True)
    table["seeds that fell"] = runs.groupby(["algo", "level"], sort=False).fell.sum().astype(int)
    return runs, table.reset_index()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--robot", default="hopper-brax", choices=["hopper-brax", "walker-brax"])
    parser.add_argument("--config", default=None, help="a config of its own instead (hopper-brax-volatility.toml, ...)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--per-seed", action="store_true", help="every run's row, not the mean over seeds")
    args = parser.parse_args()
    if args.config:
        out = Path(args.out or f"results/{Path(args.config).stem}")
        command = ["reproduce", args.config, "--out", str(out)]
    else:
        out = Path(args.out or f"results/{args.robot}-quick")
        command = ["reproduce", args.robot, "--quick", "--out", str(out)]
    if cli(command) != 0:
        raise SystemExit(2)
    runs, table = summarise(out)
    shown = runs.drop(columns="fell") if args.per_seed else table
    print(shown.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    coherent = runs[runs.apply(is_coherent, axis=1)]
    fell = coherent[coherent.fell]
    print(f"\ncoherent runs (lam <= 1/2, every alpha): {len(coherent)}, of which learned to fall: {len(fell)}")
    for _, row in fell.iterrows():
        print(f"  {row.algo} {row.level}: fall rate {row['fall rate']:.2f}")
    volatility = runs[runs.algo == "trvo"]
    print(f"Mean-Volatility (trvo) runs that learned to fall: {int(volatility.fell.sum())} of {len(volatility)}")
    Path(out, "acceptance.json").write_text(
        json.dumps({"runs": runs.to_dict("records"), "table": table.to_dict("records")}, indent=2, default=float)
    )


if __name__ == "__main__":
    main()
