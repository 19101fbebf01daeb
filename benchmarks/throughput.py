"""Throughput, risk overhead and scaling, ours against SB3 side by side.

    .venv/bin/python benchmarks/throughput.py [--env bandit] [--quick] [--out results/bench]

Tables (markdown, also written to OUT/throughput-ENV.md and .json):
  1. env steps/s including updates: our ppo, rmad-ppo, rcvar-ppo, trpo, rmad-trpo,
     trvo (1 run, and 25 vmapped runs) against SB3 PPO and sb3-contrib TRPO (1 run;
     25 SB3 runs extrapolated linearly: 25 sequential runs take 25x as long);
  2. risk overhead: each risk-averse algorithm's rate over its policy update's (1 and 25 runs);
  3. scaling: our rate as vmapped runs grow (1, 5, 25, 125) and as parallel envs grow.
Each figure is the median of 3 timed repeats (min-max in brackets).
"""

import argparse
import json
from pathlib import Path

from common import fmt_rate, machine, ours, sb3, sb3_kwargs, table

OURS = ["ppo", "rmad-ppo", "rcvar-ppo", "trpo", "rmad-trpo", "trvo"]
PEER = {"ppo": "ppo", "rmad-ppo": "ppo", "rcvar-ppo": "ppo", "trpo": "trpo", "rmad-trpo": "trpo", "trvo": "trpo"}
GYM_ID = {"bandit": "rewardrisk/Bandit-v0", "noisy-point-reacher": "rewardrisk/NoisyPointReacher-v0"}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="bandit", choices=sorted(GYM_ID))
    parser.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run)")
    parser.add_argument("--out", default="results/bench")
    args = parser.parse_args()
    iters = 5 if args.quick else 25
    sb3_steps = 4_000 if args.quick else 20_000
    print(machine(), flush=True)
    results = {"machine": machine(), "env": args.env, "ours": {}, "sb3": {}, "scaling_runs": {}, "scaling_envs": {}}
    for peer in ("ppo", "trpo"):
        results["sb3"][peer] = sb3(peer, GYM_ID[args.env], sb3_steps, **sb3_kwargs(peer, args.env))
        print(f"sb3 {peer}: {fmt_rate(results['sb3'][peer])} steps/s", flush=True)
    for algo in OURS:
        for n in (1, 25):
            results["ours"][f"{algo}/{n}"] = ours(args.env, algo, n, iters)
            print(f"ours {algo} x{n}: {fmt_rate(results['ours'][f'{algo}/{n}'])} steps/s", flush=True)
    for n in (1, 5, 25, 125):
        results["scaling_runs"][n] = ours(args.env, "rmad-ppo", n, iters if n < 125 else max(iters // 5, 2))
        print(f"scaling rmad-ppo x{n}: {fmt_rate(results['scaling_runs'][n])}", flush=True)
    batch = 400 if args.env == "bandit" else 2000
    for n_envs in (1, 10, 100, 400) if args.env == "bandit" else (10, 100, 200, 1000):
        results["scaling_envs"][n_envs] = ours(args.env, "rmad-ppo", 1, iters, n_envs=n_envs, batch_size=batch)
        print(f"scaling envs {n_envs}: {fmt_rate(results['scaling_envs'][n_envs])}", flush=True)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"throughput-{args.env}.json").write_text(json.dumps(results, indent=2))
    (out / f"throughput-{args.env}.md").write_text(report(results))
    print(report(results))


def report(res) -> str:
    sb = res["sb3"]
    rows = []
    for algo in OURS:
        one, many, peer = res["ours"][f"{algo}/1"], res["ours"][f"{algo}/25"], sb[PEER[algo]]
        rows.append(
            [
                algo,
                fmt_rate(one),
                f"{one['rate'] / peer['rate']:.1f}x",
                fmt_rate(many),
                f"{many['rate'] / peer['rate']:.1f}x",
                f"{one['compile_s']:.1f} / {many['compile_s']:.1f}",
            ]
        )
    rows += [
        [
            f"SB3 {'PPO' if k == 'ppo' else 'TRPO (sb3-contrib)'}",
            fmt_rate(v),
            "1x",
            "(25 runs: same rate, extrapolated)",
            "1x",
            "-",
        ]
        for k, v in sb.items()
    ]
    t1 = table(
        [
            "algorithm",
            "1 run: steps/s",
            "vs SB3",
            "25 vmapped runs: steps/s (all runs)",
            "vs 25 SB3 runs",
            "compile s (1 / 25)",
        ],
        rows,
    )
    over = []
    for algo, base in (("rmad-ppo", "ppo"), ("rcvar-ppo", "ppo"), ("rmad-trpo", "trpo"), ("trvo", "trpo")):
        over.append(
            [algo, base]
            + [f"{res['ours'][f'{algo}/{n}']['rate'] / res['ours'][f'{base}/{n}']['rate']:.3f}" for n in (1, 25)]
        )
    t2 = table(["algorithm", "update", "rate ratio, 1 run", "rate ratio, 25 runs"], over)
    t3 = table(
        ["vmapped runs", "steps/s (all runs)", "per run"],
        [[n, fmt_rate(r), f"{r['rate'] / int(n):,.0f}"] for n, r in res["scaling_runs"].items()],
    )
    t4 = table(["parallel envs (1 run)", "steps/s"], [[n, fmt_rate(r)] for n, r in res["scaling_envs"].items()])
    return (
        f"machine: {res['machine']}; env {res['env']}; SB3 with {sb['ppo']['torch_threads']} torch thread(s)\n\n"
        f"{t1}\n\n{t2}\n\n{t3}\n\n{t4}\n"
    )


if __name__ == "__main__":
    main()
