"""Ours against rejax (a pure-JAX PPO) on the JAX suites' own envs, side by side.

    cd benchmarks && ../.venv/bin/python suites_peer.py [--iterations 50] [--brax-iterations 10] [--out DIR]

The envs: gymnax's CartPole-v1 and Pendulum-v1, and Brax's hopper (positional backend), each
trained by both at identical settings: 10 envs x 100 steps (batch 1000), 10 epochs of 10
minibatches of 100, Adam 3e-4 with grad-norm 0.5, clip 0.2, GAE 0.95, gamma 0.99, no entropy
bonus, 2x64 tanh networks. rejax 0.1.3 steps gymnax's envs through gymnax's five-value step
(`FiveValueStep`: gymnax 1.0's through the API rejax calls) and Brax's through its own
`create_brax` wrapper (Brax's time limit and auto-reset); ours take `gymnax:ID` and `brax:NAME`
(the library's reset, the time feature). rejax's evaluation during training is switched off,
so both programs do the same work: rollouts and updates. Timed after compiling, in turns,
median of 3: one run, and 25 seeds vmapped, both on one device.

Also: our RCVaR-PPO against our PPO at the same settings (the risk objective's cost), and
gymnax CartPole against the host path's `gym:CartPole-v1` (gymnasium's CartPole stepped on the
host) end to end: one `training.train` of 1 run at the same budget, compile included.
"""

import argparse
import json
import time
from pathlib import Path

import jax.numpy as jnp
from common import FiveValueStep, fmt_rate, machine, prepare, rejax_program, side_by_side, table

from rewardrisk.rl.ppo import PPOConfig

N_ENVS, N_STEPS, N_EPOCHS, N_MINIBATCHES = 10, 100, 10, 10
BATCH = N_ENVS * N_STEPS
IDENTICAL = dict(
    batch_size=BATCH,
    n_envs=N_ENVS,
    gamma=0.99,
    gae_lambda=0.95,
    ppo=PPOConfig(minibatch_size=BATCH // N_MINIBATCHES, n_epochs=N_EPOCHS),
)
ENVS = {  # ours, rejax's
    "CartPole": ("gymnax:CartPole-v1", "CartPole-v1"),
    "Pendulum": ("gymnax:Pendulum-v1", "Pendulum-v1"),
    "brax hopper": ("brax:hopper", "brax/hopper"),
}


def rejax_env(name: str):
    if name.startswith("brax/"):
        from rejax.compat.brax2gymnax import create_brax

        env, params = create_brax(name.split("/", 1)[1], backend="positional")
        return BraxFiveValueStep(env), params
    import gymnax

    env, params = gymnax.make(name)
    return FiveValueStep(env), params


class BraxFiveValueStep(FiveValueStep):
    """rejax's Brax wrapper (a gymnax `Environment` over Brax's `create`: its EpisodeWrapper's time
    limit and AutoResetWrapper) through the five-value step, its `done` Brax's."""

    def reset(self, key, params):
        return self.env.reset_env(key, params)

    def step(self, key, state, action, params):
        obs, state, reward, done, info = self.env.step_env(key, state, action, params)
        return obs, state, reward, done, info


def prepare_rejax(env_name: str, iterations: int, n_seeds: int):
    """rejax's PPO at the identical settings, compiled and run once: (run, env steps, compile seconds)."""
    from rejax import PPO

    env, params = rejax_env(env_name)
    algo = PPO.create(
        env=env,
        env_params=params,
        num_envs=N_ENVS,
        num_steps=N_STEPS,
        num_epochs=N_EPOCHS,
        num_minibatches=N_MINIBATCHES,
        learning_rate=3e-4,
        max_grad_norm=0.5,
        clip_eps=0.2,
        gae_lambda=0.95,
        gamma=0.99,
        ent_coef=0.0,
        total_timesteps=iterations * BATCH,
        eval_freq=iterations * BATCH,
        skip_initial_evaluation=True,
        agent_kwargs={"activation": "tanh"},
    )
    algo = algo.replace(eval_callback=lambda algo, ts, rng: jnp.zeros(()))  # no evaluation in training
    return rejax_program(algo, n_seeds, iterations * BATCH * n_seeds)


def end_to_end(env: str, steps: int) -> float:
    """Seconds of one `training.train` of 1 run of PPO at the identical settings, compile included."""
    from rewardrisk.training import paper_config, train

    config = paper_config(env, "ppo", total_steps=steps, **IDENTICAL)
    t0 = time.perf_counter()
    train(config, None, [0], progress=False)
    return time.perf_counter() - t0


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--iterations", type=int, default=50, help="iterations of the gymnax envs (1000 steps each)")
    parser.add_argument("--brax-iterations", type=int, default=10, help="iterations of the Brax hopper")
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 25])
    parser.add_argument("--host-steps", type=int, default=300_000, help="the end-to-end budget against the host path")
    parser.add_argument("--out", default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    print(machine(), flush=True)
    rows, results = [], {}
    for label, (ours_name, rejax_name) in ENVS.items():
        iterations = args.brax_iterations if ours_name.startswith("brax:") else args.iterations
        for n in args.runs:
            programs = {
                "rejax PPO": prepare_rejax(rejax_name, iterations, n),
                "ours PPO": prepare(ours_name, "ppo", n, iterations, 1, **IDENTICAL),
                "ours RCVaR-PPO": prepare(ours_name, "rcvar-ppo", n, iterations, 1, **IDENTICAL),
            }
            timed = side_by_side(programs)
            results[f"{label}/{n}"] = timed
            ours, rcvar, peer = timed["ours PPO"], timed["ours RCVaR-PPO"], timed["rejax PPO"]
            rows.append(
                [
                    label,
                    n,
                    fmt_rate(ours),
                    fmt_rate(peer),
                    f"{ours['rate'] / peer['rate']:.2f}x",
                    fmt_rate(rcvar),
                    f"{rcvar['rate'] / ours['rate']:.2f}",
                    f"{ours['compile_s']:.0f} / {peer['compile_s']:.0f}",
                ]
            )
            print(rows[-1], flush=True)
    header = [
        "env",
        "runs",
        "ours PPO steps/s",
        "rejax PPO steps/s",
        "ours / rejax",
        "ours RCVaR-PPO",
        "RCVaR / PPO",
        "compile s (ours / rejax)",
    ]
    print(table(header, rows))
    host = end_to_end("gym:CartPole-v1", args.host_steps)
    compiled = end_to_end("gymnax:CartPole-v1", args.host_steps)
    results["end_to_end"] = {"host_s": host, "gymnax_s": compiled, "steps": args.host_steps}
    print(
        f"end to end, {args.host_steps} steps of 1 PPO run: gym:CartPole-v1 (host) {host:.1f} s, "
        f"gymnax:CartPole-v1 {compiled:.1f} s: {host / compiled:.1f}x"
    )
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "suites.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
