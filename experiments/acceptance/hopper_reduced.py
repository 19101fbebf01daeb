"""A reduced noisy-Hopper run (docs/acceptance.md): ppo, rmad-ppo (lam 0.5) and rcvar-ppo
(alpha 0.2, curriculum) for 1M steps each, then a table of what they learned.

    .venv/bin/python experiments/acceptance/hopper_reduced.py [--out results/hopper-reduced] [--jobs 2]

Trains through the sweep (resumable: a rerun keeps finished runs), draws the learning
curves (`rewardrisk plot learning-curves`), and prints per run: the last training
iterations' J, RMAD, episode return and fall rate, and the deterministic policy's
validation J, RMAD, return, fall rate and mean episode length.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from rewardrisk.cli import main as cli
from rewardrisk.experiments.config import load_config
from rewardrisk.experiments.sweep import sweep

CONFIG = Path(__file__).with_name("hopper-reduced.toml")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="results/hopper-reduced")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    config = load_config(CONFIG)
    sweep(config, args.out, jobs=args.jobs, progress=True)
    cli(["plot", "learning-curves", args.out])
    rows = []
    for run_dir in sorted(Path(args.out, "runs").glob("**/seed=*")):
        metrics = pd.read_parquet(run_dir / "metrics.parquet")
        ev = json.loads((run_dir / "evaluation.json").read_text())
        last = metrics.tail(10)
        rows.append(
            {
                "run": str(run_dir.relative_to(Path(args.out, "runs"))),
                "train J (last 10 it.)": last.J.mean(),
                "train RMAD": last.rmad.mean(),
                "train return": last.episode_return.mean(),
                "eval J": ev["J"],
                "eval RMAD": ev["rmad"],
                "eval return": ev["return_mean"],
                "eval fall rate": ev["termination_rate"],
                "eval episode length": ev.get("episode_length"),
            }
        )
    table = pd.DataFrame(rows)
    print(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    Path(args.out, "summary.json").write_text(json.dumps(rows, indent=2, default=float))


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
