"""Ours against rejax (a pure-JAX PPO) on the bandit, side by side.

    cd benchmarks && ../.venv/bin/python rejax_peer.py [--steps 100000]

rejax trains gymnax environments, so `GymnaxBandit` wraps our functional env in
gymnax's API (same dynamics, same JAX code). Settings as docs/math.md §6 where rejax
allows: batch 400 (400 envs x 1 step), 10 epochs, Adam 3e-4, clip 0.2, GAE 0.95,
grad-norm 0.5, no entropy bonus, 2x64 tanh; its minibatches must divide the
batch, so 5 minibatches of 80 (ours: 6 of 64, the remainder dropped). rejax
learns its log-std (ours is fixed at -2 for the bandit, as docs/math.md §6 says).
Both timed after compiling, median of 3: one run, and 25 seeds vmapped.
"""

import argparse
import statistics
import time

import gymnax
import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces

from common import machine, ours, table
from rewardrisk import envs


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
        obs, state, reward, terminated, truncated, _ = self.env.step(key, state, jnp.atleast_1d(action))  # rejax squeezes it
        return obs, state, reward, terminated | truncated, {}

    def reset_env(self, key, params):
        return self.env.reset(key)

    def action_space(self, params=None):
        return spaces.Box(-1.0, 1.0, (1,))

    def observation_space(self, params=None):
        return spaces.Box(0.0, 1.0, (self.env.observation_size,))


def rejax_rate(steps: int, n_seeds: int, repeats: int = 3) -> dict:
    from rejax import PPO

    algo = PPO.create(env=GymnaxBandit(), num_envs=400, num_steps=1, num_epochs=10, num_minibatches=5,
                      learning_rate=3e-4, max_grad_norm=0.5, clip_eps=0.2, gae_lambda=0.95, gamma=0.99, ent_coef=0.0,
                      total_timesteps=steps, eval_freq=steps, agent_kwargs={"activation": "tanh"})  # fmt: skip
    keys = jax.random.split(jax.random.PRNGKey(0), n_seeds)
    train = jax.jit(jax.vmap(algo.train)) if n_seeds > 1 else jax.jit(algo.train)
    arg = keys if n_seeds > 1 else keys[0]
    t0 = time.perf_counter()
    jax.block_until_ready(train(arg))
    first = time.perf_counter() - t0
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(train(arg))
        rates.append(steps * n_seeds / (time.perf_counter() - t0))
    return {"rate": statistics.median(rates), "min": min(rates), "max": max(rates), "compile_s": first - steps * n_seeds / statistics.median(rates)}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=100_000)
    args = parser.parse_args()
    print(machine(), f"gymnax {gymnax.__version__ if hasattr(gymnax, '__version__') else ''}", flush=True)
    rows = []
    for n in (1, 25):
        theirs = rejax_rate(args.steps, n)
        mine = ours("bandit", "ppo", n, args.steps // 400)
        rows.append([n, f"{mine['rate']:,.0f} ({mine['min']:,.0f}-{mine['max']:,.0f})",
                     f"{theirs['rate']:,.0f} ({theirs['min']:,.0f}-{theirs['max']:,.0f})",
                     f"{mine['rate'] / theirs['rate']:.2f}x"])  # fmt: skip
        print(rows[-1], flush=True)
    print(table(["runs", "ours ppo steps/s", "rejax PPO steps/s", "ours / rejax"], rows))


if __name__ == "__main__":
    main()
