"""Ours against rejax (a pure-JAX PPO) on the bandit, side by side.

    cd benchmarks && ../.venv/bin/python rejax_peer.py [--steps 100000]

rejax trains gymnax environments, so `GymnaxBandit` wraps our functional env in
gymnax's API (same dynamics, same JAX code). Identical settings: batch 400 (400
envs x 1 step), 10 epochs of 5 minibatches of 80 (rejax's must divide the batch;
the paper presets keep 64), Adam 3e-4, clip 0.2, GAE 0.95, grad-norm 0.5, no
entropy bonus, 2x64 tanh. rejax learns its log-std (ours is fixed at -2 for the
bandit, as docs/math.md §6 says): one parameter more, the same networks. Both timed
after compiling, in turns, median of 3: one run, and 25 seeds vmapped; ours on
one device, and with 25 runs also on every core (`compute.devices`).

    ../.venv/bin/python rejax_peer.py --one-core [--steps 100000]

pins the whole process to one core before JAX starts, so that "on one core" holds for both
programs: unpinned, XLA:CPU's threads may use an idle core too (with rejax's 25 vmapped runs
they keep about 1.6 cores busy here). The `cores` column is the process's CPU time over
the wall time of each program's runs.
"""

import argparse
import json
from pathlib import Path

import jax.numpy as jnp
from common import FiveValueStep, fmt_rate, machine, pin_to_one_core, prepare, rejax_program, side_by_side, table
from flax import struct
from gymnax.environments import environment, spaces

from rewardrisk import envs
from rewardrisk.rl.ppo import PPOConfig
from rewardrisk.training import use_cpu_devices


@struct.dataclass
class Params(environment.EnvParams):
    max_steps_in_episode: int = 1


class GymnaxBandit(environment.Environment):
    def __init__(self):
        super().__init__()
        self.env = envs.make("bandit")

    @property
    def default_params(self):
        return Params(max_steps_in_episode=self.env.horizon)

    def step_env(self, key, state, action, params):
        obs, state, reward, terminated, truncated, _ = self.env.step(
            key, state, jnp.atleast_1d(action)
        )  # rejax squeezes it
        return obs, state, reward, terminated | truncated, {}  # gymnax's step adds its own time limit

    def reset_env(self, key, params):
        return self.env.reset(key)

    def action_space(self, params=None):
        return spaces.Box(-1.0, 1.0, (1,))

    def observation_space(self, params=None):
        return spaces.Box(0.0, 1.0, (self.env.observation_size,))


def prepare_rejax(steps: int, n_seeds: int):
    """rejax's PPO at our settings, compiled and run once: (run, env steps, compile seconds)."""
    from rejax import PPO

    algo = PPO.create(
        env=FiveValueStep(GymnaxBandit()),  # gymnax 1.0's env through the step rejax 0.1.3 calls
        num_envs=400,
        num_steps=1,
        num_epochs=10,
        num_minibatches=5,
        learning_rate=3e-4,
        max_grad_norm=0.5,
        clip_eps=0.2,
        gae_lambda=0.95,
        gamma=0.99,
        ent_coef=0.0,
        total_timesteps=steps,
        eval_freq=steps,
        agent_kwargs={"activation": "tanh"},
    )
    return rejax_program(algo, n_seeds, steps * n_seeds)


IDENTICAL = dict(ppo=PPOConfig(minibatch_size=80))  # 5 minibatches of 80, as rejax's must divide the batch


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--one-core", action="store_true", help="pin the process to one core before JAX starts")
    parser.add_argument("--out", default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    where = f", pinned to core {pin_to_one_core()}" if args.one_core else ""
    cores = use_cpu_devices()  # before JAX's first computation: one device per core for ours
    print(machine() + where, f"devices {cores}", flush=True)
    rows, results = [], {}
    for n in (1, 25):
        programs = {
            "rejax": prepare_rejax(args.steps, n),
            "ours": prepare("bandit", "ppo", n, args.steps // 400, 1, **IDENTICAL),
        }
        if n > 1 and cores > 1:
            programs[f"ours, {cores} devices"] = prepare("bandit", "ppo", n, args.steps // 400, cores, **IDENTICAL)
        timed = side_by_side(programs)
        results[n] = timed
        for name in programs:
            if name != "rejax":
                rows.append(
                    [
                        n,
                        name,
                        fmt_rate(timed[name]),
                        f"{timed[name]['cores']:.2f}",
                        fmt_rate(timed["rejax"]),
                        f"{timed['rejax']['cores']:.2f}",
                        f"{timed[name]['rate'] / timed['rejax']['rate']:.2f}x",
                    ]
                )
                print(rows[-1], flush=True)
    header = ["runs", "ours", "ours steps/s", "cores", "rejax PPO steps/s", "cores", "ours / rejax"]
    print(table(header, rows))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        name = "rejax-one-core.json" if args.one_core else "rejax.json"
        (Path(args.out) / name).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
