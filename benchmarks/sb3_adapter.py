"""RiskPPO (SB3's PPO on R~, `rewardrisk.sb3`) against our rmad-ppo / rcvar-ppo on the bandit.

    cd benchmarks && ../.venv/bin/python sb3_adapter.py [--steps 40000] [--jobs 2] [--out ../results/bench]

Both at the paper's bandit settings (batch 400, 10 epochs of 64, 2x64 tanh, fixed
std e^-2, initial mean action 0.8, Adam 3e-4, clip 0.2, GAE 0.95), seed 0, at
every bandit level of Mean-RMAD and RCVaR. Scored alike: the exact objective of
the deterministic policy's mean action (closed form) against the optimum over
fixed actions, as the sweep's table. Wall time: SB3's `learn`; ours, `train` of
the one run (compile included, from the on-disk cache when warm).
"""

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

from common import machine, table

ALGOS = {"rmad-ppo": "lam", "rcvar-ppo": "alpha"}


def sb3_run(args):
    algo, level, steps = args
    import gymnasium as gym
    import numpy as np
    import torch

    import rewardrisk.envs  # noqa: F401  (registers rewardrisk/Bandit-v0)
    from rewardrisk.errors import quiet_coherence
    from rewardrisk.rl import get_algorithm
    from rewardrisk.sb3 import RiskPPO

    torch.set_num_threads(1)
    with quiet_coherence():
        objective = get_algorithm(algo).make_objective(level)
    env = gym.make("rewardrisk/Bandit-v0")
    model = RiskPPO(
        "MlpPolicy",
        env,
        objective=objective,
        n_steps=400,
        batch_size=64,
        n_epochs=10,
        gamma=0.99,
        seed=0,
        device="cpu",
        policy_kwargs={
            "log_std_init": -2.0,
            "activation_fn": torch.nn.Tanh,
            "net_arch": {"pi": [64, 64], "vf": [64, 64]},
        },
    )
    model.policy.log_std.requires_grad_(False)
    with torch.no_grad():
        model.policy.action_net.bias.fill_(0.8)
    t0 = time.perf_counter()
    model.learn(steps)
    wall = time.perf_counter() - t0
    obs, _ = env.reset(seed=0)
    action = float(np.asarray(model.predict(obs, deterministic=True)[0]).reshape(-1)[0])
    return algo, level, action, wall


def ours_run(args):
    algo, level, steps = args
    import jax
    import numpy as np

    from rewardrisk.errors import quiet_coherence
    from rewardrisk.training import Trainer, paper_config, train

    config = paper_config("bandit", algo, total_steps=steps)
    with quiet_coherence():
        result = train(config, [level], [0], progress=False)
    trainer = Trainer(config)
    obs = trainer.env.observe(trainer.env.reset(jax.random.PRNGKey(0))[1])
    params = result.policy_params(0, 0)
    action = float(np.asarray(trainer.policy.mode(trainer.policy.distribution(params, obs))).reshape(-1)[0])
    return algo, level, action, result.wall_time


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default="../results/bench")
    args = parser.parse_args()
    print(machine(), flush=True)
    from rewardrisk.envs import make
    from rewardrisk.errors import quiet_coherence
    from rewardrisk.evaluation.optimum import exact_optimum
    from rewardrisk.rl import get_algorithm
    from rewardrisk.training import PAPER_LEVELS

    work = [(a, lv, args.steps) for a, p in ALGOS.items() for lv in PAPER_LEVELS["bandit"][p]]
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        theirs = pool.map(sb3_run, work, chunksize=1)
        ours = pool.map(ours_run, work, chunksize=1)
    env, rows, results = make("bandit"), [], []
    import numpy as np

    for (algo, level, a_sb3, wall_sb3), (_, _, a_ours, wall_ours) in zip(theirs, ours):
        with quiet_coherence():
            objective = get_algorithm(algo).make_objective(level)
            best = exact_optimum("bandit", algo, level)["exact_value"]
        gap = lambda a: best - float(env.closed_form(np.asarray([a]), objective)[0])  # noqa: E731
        results.append(
            {
                "algo": algo,
                "level": level,
                "optimum": best,
                "sb3_action": a_sb3,
                "ours_action": a_ours,
                "sb3_gap": gap(a_sb3),
                "ours_gap": gap(a_ours),
                "sb3_s": wall_sb3,
                "ours_s": wall_ours,
            }
        )
        rows.append(
            [
                algo,
                f"{level:g}",
                f"{best:.4f}",
                f"{gap(a_sb3):.4f}",
                f"{gap(a_ours):.4f}",
                f"{wall_sb3:.1f}",
                f"{wall_ours:.1f}",
                f"{wall_sb3 / wall_ours:.0f}x",
            ]
        )
    text = (
        f"machine: {machine()}\n\nbandit, seed 0, {args.steps:,} steps per run, the paper's settings\n\n"
        + table(
            ["algorithm", "level", "optimum", "RiskPPO gap", "ours gap", "RiskPPO s", "ours s", "ours faster"], rows
        )
        + "\n"
    )
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sb3-adapter.md").write_text(text)
    (out / "sb3-adapter.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
