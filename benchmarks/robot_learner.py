"""Where the learner's time goes on the Brax robots, and the layouts tried for it: one device's
block of runs (13 of a 25-run sweep on two devices) at the paper's settings, pinned to one core.

    cd benchmarks && ../.venv/bin/python robot_learner.py [--env hopper-brax] [--runs 13]

Each program is one piece of an iteration, compiled alone at the block's shapes on a real
segment (the block's first rollout), timed in turns (median of `--repeats`):
- `rollout`: the segment's collection (Brax, noise, the policy and critic calls);
- `update`: everything after it as training runs it (`Trainer.update` vmapped over the runs:
  weights, GAE, the objective's statistics, PPO's 10 epochs of minibatches, the metrics);
- each layout of the update below, the same work arranged otherwise.

Layouts (`--layouts`):
- `vmapped` (ours): `jax.vmap` of the whole update, each minibatch step a batched product over
  the block's runs;
- `mapped`: the runs' updates one after another (`lax.map`), each the lone run's program (Adam
  over one flat vector, bias gradients as products): plain products, the runs in turn;
- `vmapped-flat`: vmapped, Adam over one flat vector per run;
- `gathered`: vmapped, each epoch's shuffled batch gathered once, then a scan over its minibatches.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import statistics
import time
from pathlib import Path

from common import machine, pin_to_one_core, table

from rewardrisk.training import use_cpu_devices

LAYOUTS = ("vmapped", "mapped", "vmapped-flat", "gathered")
FAMILY = ("rmad-ppo", "rmad-trpo", "rcvar-trpo", "trvo")


def timed(fn, args, repeats: int):
    """(compile + first run seconds, [seconds of each later run]) of a jitted fn on args."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, times


@contextlib.contextmanager
def epochs_gathered():
    """`ppo.ppo_update` with each epoch's batch gathered once, then scanned minibatch by minibatch."""
    import jax
    import optax

    from rewardrisk.rl import ppo
    from rewardrisk.rl.minibatches import shuffled_indices

    original = ppo.ppo_update

    def gathered(params, opt_state, optimizer, policy, batch, key, cfg):
        grad_fn = jax.grad(ppo.ppo_loss, has_aux=True)
        n = batch.log_prob.shape[0]
        size = min(cfg.minibatch_size, n)
        n_mb = n // size

        def minibatch_step(carry, mb):
            params, opt_state = carry
            grads, info = grad_fn(params, policy, mb, cfg)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), info

        def epoch(carry, key):
            order = shuffled_indices(key, n)[: n_mb * size]
            shuffled = jax.tree.map(lambda x: x[order].reshape((n_mb, size) + x.shape[1:]), batch)
            return jax.lax.scan(minibatch_step, carry, shuffled)

        (params, opt_state), info = jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, cfg.n_epochs))
        return params, opt_state, jax.tree.map(lambda x: x.mean(), info)

    ppo.ppo_update = gathered
    try:
        yield
    finally:
        ppo.ppo_update = original


def flat_adam_ppo():
    """PPO vmapped as usual (bias gradients as reduces) but with Adam over one flat vector per run."""
    from rewardrisk.rl import ppo, updates

    class FlatAdamPPO(ppo.PPO):
        def _adam(self):
            return updates.flat_adam(ppo.make_optimizer(self.config, self.n_updates, self.batch_size), True)

    return FlatAdamPPO


def stepping_program(env, n_envs: int, n_steps: int):
    """A jitted program and its arguments: n_envs envs stepped n_steps times with uniform random actions
    (the env's step, noise and resets, no policy): the ceiling of a rollout of as many envs."""
    import jax

    from rewardrisk.rl.rollout import reset_envs, step_envs

    def run(key, carry):
        def one(carry, key):
            k_act, k_env = jax.random.split(key)
            action = jax.random.uniform(k_act, (n_envs,) + env.action_space.shape, minval=-1.0, maxval=1.0)
            carry, reward, *_ = step_envs(env, k_env, carry, action, env.gamma)
            return carry, reward.sum()

        return jax.lax.scan(one, carry, jax.random.split(key, n_steps))

    return jax.jit(run), (jax.random.PRNGKey(7), reset_envs(env, jax.random.PRNGKey(8), n_envs))


def in_turns(programs: dict, repeats: int) -> dict:
    """{name: {compile_s, times}} of jitted programs {name: (fn, args, context)}, timed in turns."""
    import jax

    results = {}
    for name, (fn, fn_args, context) in programs.items():
        with context():
            first, _ = timed(fn, fn_args, 0)
        results[name] = {"compile_s": first, "times": []}
    for _ in range(repeats):
        for name, (fn, fn_args, _) in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*fn_args))
            results[name]["times"].append(time.perf_counter() - t0)
    for r in results.values():
        r["median_s"] = statistics.median(r["times"])
    return results


def pieces(args, config, levels, keys) -> tuple[list, dict]:
    """Part 1: stepping, the rollout and each layout of the update, an iteration's pieces."""
    import jax
    import jax.numpy as jnp

    from rewardrisk.training.trainer import Trainer

    trainers = {"vmapped": Trainer(config), "one": Trainer(config, one_run=True)}
    trainer = trainers["vmapped"]
    FlatAdamPPO = flat_adam_ppo()

    def collect(state):
        return trainer.rollout.collect(state.env, state.policy_params, state.critic_params, state.key, trainer.n_steps)

    states = {name: jax.jit(jax.vmap(t.init))(keys) for name, t in trainers.items()}
    collect_fn = jax.jit(jax.vmap(collect))
    segment, _ = collect_fn(states["vmapped"])
    update_keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.runs) + 1000)
    plain = contextlib.nullcontext
    stepping = stepping_program(trainer.env, args.runs * trainer.n_envs, trainer.n_steps)
    programs = {"stepping": (*stepping, plain), "rollout": (collect_fn, (states["vmapped"],), plain)}
    for layout in args.layouts:
        if layout == "mapped":
            one = trainers["one"]
            fn = jax.jit(lambda st, seg, lv, k: jax.lax.map(lambda a: one.update(*a), (st, seg, lv, k)))
            programs[layout] = (fn, (states["one"], segment, levels, update_keys), plain)
        elif layout == "vmapped-flat":
            flat = Trainer(config)
            fields = dataclasses.fields(flat.policy_update)
            flat.policy_update = FlatAdamPPO(**{f.name: getattr(flat.policy_update, f.name) for f in fields})
            state = jax.jit(jax.vmap(flat.init))(keys)
            programs[layout] = (jax.jit(jax.vmap(flat.update)), (state, segment, levels, update_keys), plain)
        else:
            context = epochs_gathered if layout == "gathered" else plain
            programs[layout] = (
                jax.jit(jax.vmap(trainer.update)),
                (states["vmapped"], segment, levels, update_keys),
                context,
            )
    results = in_turns(programs, args.repeats)
    base = results["stepping"]["median_s"]
    rows = [
        [
            name,
            f"{r['median_s']:.3f} ({min(r['times']):.3f}-{max(r['times']):.3f})",
            f"{r['median_s'] / base:.2f}",
            f"{r['compile_s']:.1f}",
        ]
        for name, r in results.items()
    ]
    return rows, results


def family(args) -> tuple[list, dict]:
    """Part 2: whole iterations (rollout and update, as training runs them) of each algorithm."""
    from common import prepare, side_by_side

    programs = {algo: prepare(args.env, algo, args.runs, 1) for algo in args.family}
    timed_rates = side_by_side(programs, args.repeats)
    base = timed_rates[args.family[0]]["rate"]
    rows = [
        [
            name,
            f"{r['rate']:,.0f} ({r['min']:,.0f}-{r['max']:,.0f})",
            f"{r['rate'] / base:.2f}",
            f"{r['compile_s']:.1f}",
        ]
        for name, r in timed_rates.items()
    ]
    return rows, timed_rates


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="hopper-brax")
    parser.add_argument("--algo", default="rmad-ppo", help="the algorithm whose iteration is cut into pieces")
    parser.add_argument("--runs", type=int, default=13)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--layouts", nargs="*", default=list(LAYOUTS), choices=LAYOUTS)
    parser.add_argument("--family", nargs="*", default=list(FAMILY), help="algorithms timed whole, the first the base")
    parser.add_argument("--out", type=Path, default=Path("../results/bench"))
    args = parser.parse_args()
    core = pin_to_one_core()
    use_cpu_devices(1)
    import jax
    import jax.numpy as jnp
    from common import levels_for

    from rewardrisk.training import paper_config

    config = paper_config(args.env, args.algo, total_steps=10**9)
    levels = jnp.asarray(levels_for(args.env, args.algo, args.runs), jnp.float32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.runs))
    print(f"{args.env}, {args.runs} runs on one core ({core}), batch {config.batch_size}; {machine()}", flush=True)
    out: dict = {}
    if args.layouts:
        rows, out["pieces"] = pieces(args, config, levels, keys)
        print(f"an iteration's pieces ({args.algo}):")
        print(table(["program", "s an iteration", "/ stepping", "compile + first s"], rows), flush=True)
    if args.family:
        rows, out["family"] = family(args)
        print(f"whole iterations, against {args.family[0]}:")
        print(table(["algorithm", "env steps/s", f"/ {args.family[0]}", "compile s"], rows), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"robot_learner_{args.env}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
