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
- `gathered`: vmapped, each epoch's shuffled batch gathered once, then a scan over its minibatches;
- `permutation`: vmapped, the epochs' shuffle drawn by `jax.random.permutation` (as it was before
  the batch's index rode in 64-bit keys);
- `plain-order`: vmapped, every layer's weight gradient in `networks.dense`'s plain order (the
  first layer's layout for all).

Further parts, each off unless asked:
- `--options NAME...`: the `vmapped` update compiled with each of `OPTIONS`' XLA options;
- `--rollout-pieces`: stepping, then the same scan with the policy's sampling, with the critic's
  values too, and the rollout as collected;
- `--sorts`: the block's shuffle of each epoch and its alternatives (13 x 8,000 items);
- `--products`: the second layers' products at the block's shapes, alone;
- `--profile`: one `vmapped` update (or `--profile-layout`'s) under `jax.profiler`, its XLA
  operations ranked by their time.

`--neighbour stepping|update` times all of it while another core runs the block's stepping or its
update in a loop (a second process of this script, `--load`), as the other device of a sweep would:
two devices whose updates coincide, as a sweep's do, share what the two cores share.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common import machine, pin_to_one_core, shuffle_key_bits, table

from rewardrisk.training import use_cpu_devices

LAYOUTS = ("vmapped", "mapped", "vmapped-flat", "gathered", "permutation", "plain-order")
YNN = "xla_cpu_experimental_ynn_fusion_type"
OPTIONS = {  # XLA:CPU's options for the update's compile, by name
    "default": {},
    "xnnpack": {"xla_cpu_use_xnnpack": True},
    "onednn": {"xla_cpu_use_onednn": True},
    "ynn-off": {YNN: ""},
    "ynn-dots": {YNN: "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"},
    "ynn-dots-eltwise": {YNN: "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_ELTWISE"},
}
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


@contextlib.contextmanager
def plain_order_gradients():
    """While tracing inside it, every layer counts as narrow: its weight gradient is taken in the
    plain order `networks.dense` gives a first layer."""
    from rewardrisk.rl import networks

    kept = networks.NARROW
    networks.NARROW = 10**9
    try:
        yield
    finally:
        networks.NARROW = kept


LAYOUT_CONTEXTS = {
    "gathered": epochs_gathered,
    "permutation": lambda: shuffle_key_bits((32,)),
    "plain-order": plain_order_gradients,
}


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


@dataclasses.dataclass
class Block:
    """One device's block of runs at the paper's settings: its trainers, states and first segment."""

    config: Any
    trainer: Any
    one: Any  # the lone run's trainer (for `mapped`)
    states: dict
    collect: Any
    segment: Any
    levels: Any
    keys: Any  # the runs' init keys
    update_keys: Any


def make_block(args, config, levels, keys) -> Block:
    import jax
    import jax.numpy as jnp

    from rewardrisk.training.trainer import Trainer

    trainer, one = Trainer(config), Trainer(config, one_run=True)

    def collect(state):
        return trainer.rollout.collect(state.env, state.policy_params, state.critic_params, state.key, trainer.n_steps)

    states = {"vmapped": jax.jit(jax.vmap(trainer.init))(keys), "one": jax.jit(jax.vmap(one.init))(keys)}
    collect_fn = jax.jit(jax.vmap(collect))
    segment, _ = collect_fn(states["vmapped"])
    update_keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.runs) + 1000)
    return Block(config, trainer, one, states, collect_fn, segment, levels, keys, update_keys)


def update_args_of(block: Block) -> tuple:
    """The `vmapped` update's arguments: the block's states, its first segment, levels and keys."""
    return (block.states["vmapped"], block.segment, block.levels, block.update_keys)


def rows_against(results: dict, base: str, digits: int = 3) -> list:
    """Table rows: each program's median (range), its ratio to `base`'s, its compile + first run."""
    base_s = results[base]["median_s"]
    return [
        [
            name,
            f"{r['median_s']:.{digits}f} ({min(r['times']):.{digits}f}-{max(r['times']):.{digits}f})",
            f"{r['median_s'] / base_s:.2f}",
            f"{r['compile_s']:.1f}",
        ]
        for name, r in results.items()
    ]


def pieces(args, block: Block) -> tuple[list, dict]:
    """Part 1: stepping, the rollout and each layout of the update, an iteration's pieces."""
    import jax

    from rewardrisk.training.trainer import Trainer

    trainer = block.trainer
    FlatAdamPPO = flat_adam_ppo()
    update_args = update_args_of(block)
    plain = contextlib.nullcontext
    stepping = stepping_program(trainer.env, args.runs * trainer.n_envs, trainer.n_steps)
    programs = {"stepping": (*stepping, plain), "rollout": (block.collect, (block.states["vmapped"],), plain)}
    for layout in args.layouts:
        if layout == "mapped":
            one = block.one
            fn = jax.jit(lambda st, seg, lv, k: jax.lax.map(lambda a: one.update(*a), (st, seg, lv, k)))
            programs[layout] = (fn, (block.states["one"], *update_args[1:]), plain)
        elif layout == "vmapped-flat":
            flat = Trainer(block.config)
            fields = dataclasses.fields(flat.policy_update)
            flat.policy_update = FlatAdamPPO(**{f.name: getattr(flat.policy_update, f.name) for f in fields})
            state = jax.jit(jax.vmap(flat.init))(block.keys)
            programs[layout] = (jax.jit(jax.vmap(flat.update)), (state, *update_args[1:]), plain)
        else:
            programs[layout] = (jax.jit(jax.vmap(trainer.update)), update_args, LAYOUT_CONTEXTS.get(layout, plain))
    results = in_turns(programs, args.repeats)
    return rows_against(results, "stepping"), results


def compiler_options(args, block: Block) -> tuple[list, dict]:
    """Part: the `vmapped` update compiled with each named set of XLA options, timed in turns."""
    import jax

    update_args = update_args_of(block)
    lowered = jax.jit(jax.vmap(block.trainer.update)).lower(*update_args)
    programs = {}
    for name in args.options:
        t0 = time.perf_counter()
        compiled = lowered.compile(compiler_options=OPTIONS[name] or None)
        print(f"  compiled with {name} in {time.perf_counter() - t0:.1f} s", flush=True)
        programs[name] = (compiled, update_args, contextlib.nullcontext)
    results = in_turns(programs, args.repeats)
    return rows_against(results, args.options[0]), results


def rollout_pieces(args, block: Block) -> tuple[list, dict]:
    """Part: the rollout built up from stepping: the policy's sampling, then the critic's values, then
    the rollout as training collects it (its transitions kept)."""
    import jax

    from rewardrisk.rl.networks import critic
    from rewardrisk.rl.rollout import step_envs

    trainer = block.trainer
    env, policy, gamma = trainer.rollout.env, trainer.rollout.policy, trainer.rollout.gamma

    def scan_of(with_policy: bool, with_critic: bool):
        def run(state):
            def one(carry, key):
                k_act, k_env = jax.random.split(key)
                out = 0.0
                if with_policy:
                    dist = policy.distribution(state.policy_params, carry.obs)
                    action = policy.sample(k_act, dist)
                    out = policy.log_prob(dist, action).sum()
                else:
                    shape = (carry.obs.shape[0], *env.action_space.shape)
                    action = jax.random.uniform(k_act, shape, minval=-1.0, maxval=1.0)
                if with_critic:
                    out = out + critic(state.critic_params, carry.obs).sum()
                carry, reward, *_ = step_envs(env, k_env, carry, action, gamma)
                return carry, reward.sum() + out

            return jax.lax.scan(one, state.env, jax.random.split(state.key, trainer.n_steps))

        return jax.jit(jax.vmap(run))

    state = (block.states["vmapped"],)
    plain = contextlib.nullcontext
    programs = {
        "stepping, uniform actions": (scan_of(False, False), state, plain),
        "with the policy's sampling": (scan_of(True, False), state, plain),
        "with the critic's values too": (scan_of(True, True), state, plain),
        "the rollout as collected": (block.collect, state, plain),
    }
    results = in_turns(programs, args.repeats)
    return rows_against(results, "stepping, uniform actions"), results


def sorts(args, n_items: int) -> tuple[list, dict]:
    """Part: each epoch's shuffle of the block (n_items per run) and the sorts it could be built on,
    `--calls` of them in one program, timed in turns: ms a shuffle of the whole block."""
    import jax
    import jax.numpy as jnp

    from rewardrisk.rl.minibatches import shuffled_indices

    n = n_items

    def bits(k):
        return jax.random.bits(k, (n,), jnp.uint32)

    variants = {
        "jax.random.permutation": lambda k: jax.random.permutation(k, n),
        "shuffled_indices (ours: 64-bit packed keys)": lambda k: shuffled_indices(k, n),
        "a plain sort of uint32": lambda k: jnp.sort(bits(k)),
        "an argsort of uint32": lambda k: jnp.argsort(bits(k)),
        "a sort of float32": lambda k: jnp.sort(jax.random.uniform(k, (n,))),
    }
    calls = args.calls
    keys = jax.random.split(jax.random.PRNGKey(0), calls * args.runs).reshape(calls, args.runs, -1)
    looped = {name: jax.jit(lambda ks, fn=fn: jax.lax.map(jax.vmap(fn), ks)) for name, fn in variants.items()}
    programs = {name: (fn, (keys,), contextlib.nullcontext) for name, fn in looped.items()}
    results = in_turns(programs, args.repeats)
    for r in results.values():  # per call, in ms
        r["times"] = [t / calls * 1e3 for t in r["times"]]
        r["median_s"] = statistics.median(r["times"])
    return rows_against(results, "jax.random.permutation", 2), results


def products(args) -> tuple[list, dict]:
    """Part: the products of a minibatch step's second layers (64 x 64) at the block's shapes, each
    chained `--calls` times in one program (orthogonal factors keep the values bounded): us a
    product, and its rate."""
    import jax
    import jax.numpy as jnp

    runs, rows, width = args.runs, 64, 64  # the paper's minibatch, and the hidden layers' width

    def orthogonal(key, batch):
        q, _ = jnp.linalg.qr(jax.random.normal(key, (*batch, width, width)))
        return q

    def chained(x, w):
        return jax.jit(lambda x, w: jax.lax.fori_loop(0, args.calls, lambda _, x: x @ w, x)), (x, w)

    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    shapes = {  # name: (x, w)
        f"{runs} x [{rows},{width}] @ [{width},{width}] (batched, the runs' own weights)": (
            orthogonal(k1, (runs,))[:, :rows],
            orthogonal(k2, (runs,)),
        ),
        f"[{runs * rows},{width}] @ [{width},{width}] (the weights shared)": (
            orthogonal(k1, (runs * rows // width,)).reshape(runs * rows, width),
            orthogonal(k2, ()),
        ),
        f"{2 * runs} x [{rows},{width}] @ [{width},{width}] (the policy's and critic's stacked)": (
            orthogonal(k1, (2 * runs,))[:, :rows],
            orthogonal(k2, (2 * runs,)),
        ),
    }
    programs = {name: (*chained(x, w), contextlib.nullcontext) for name, (x, w) in shapes.items()}
    results = in_turns(programs, args.repeats)
    rows_out = []
    for name, r in results.items():
        x = shapes[name][0]
        flop = 2 * x.size * width
        r["times"] = [t / args.calls * 1e6 for t in r["times"]]
        r["median_s"] = statistics.median(r["times"])
        spread = f"{min(r['times']):.0f}-{max(r['times']):.0f}"
        rows_out.append([name, f"{r['median_s']:.0f} ({spread})", f"{flop / r['median_s'] / 1e3:.0f}"])
    return rows_out, results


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


def profile(args, block: Block, top: int = 14) -> tuple[list, dict]:
    """Part: the update (`vmapped`, or the layout `--profile-layout`) compiled with XLA:CPU's
    per-operation trace events, run once under `jax.profiler` (the trace kept under `--out`), its
    operations ranked by their total time, each a share of all operations' time."""
    import collections
    import gzip
    import re
    import shutil

    import jax

    update_args = update_args_of(block)
    with LAYOUT_CONTEXTS.get(args.profile_layout, contextlib.nullcontext)():  # traced by `lower`
        lowered = jax.jit(jax.vmap(block.trainer.update)).lower(*update_args)
    compiled = lowered.compile(compiler_options={"xla_cpu_enable_xprof_traceme": True})
    jax.block_until_ready(compiled(*update_args))
    shapes = {}  # each instruction's result type and what it is, from the optimized program
    for line in compiled.as_text().splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (.*?) ([a-z][\w-]*)\(", line)  # a type may be a tuple
        if m and m.group(3) not in ("while", "conditional", "call"):  # their spans hold their bodies' ops
            kind = "YNNPACK fusion" if "__ynn_fusion" in line else m.group(3)
            result = re.sub(r"\{[^}]*\}", "", m.group(2))[:48]  # without layouts
            shapes[m.group(1)] = f"{kind} {result}"
    trace_dir = args.out / "robot_learner_trace"
    shutil.rmtree(trace_dir, ignore_errors=True)
    with jax.profiler.trace(str(trace_dir)):
        jax.block_until_ready(compiled(*update_args))
    events = json.loads(gzip.open(next(trace_dir.rglob("*.trace.json.gz"))).read())["traceEvents"]
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e["name"] in shapes:  # XLA's operations, not the runtime's spans
            total[e["name"]] += e.get("dur", 0.0)
            calls[e["name"]] += 1
    ops_us = sum(total.values())
    rows = [
        [name, shapes[name], f"{calls[name]:,}", f"{us / calls[name]:.1f}", f"{us / 1e3:.1f}", f"{us / ops_us:.1%}"]
        for name, us in total.most_common(top)
    ]
    rest = ops_us - sum(us for _, us in total.most_common(top))
    rows.append(
        [
            f"the other {len(total) - top} operations",
            "",
            f"{sum(calls.values()):,} in all",
            "",
            f"{rest / 1e3:.1f}",
            f"{rest / ops_us:.1%}",
        ]
    )
    result = {"ops_us": ops_us, "ops": {n: [calls[n], us] for n, us in total.items()}}
    return rows, result


def load(args, block: Block) -> None:
    """`--load`: the block's stepping or update, run again and again until the measuring process
    (this one's parent) ends."""
    import jax

    if args.load == "update":
        fn, fn_args = jax.jit(jax.vmap(block.trainer.update)), update_args_of(block)
    else:
        fn, fn_args = stepping_program(block.trainer.env, args.runs * block.trainer.n_envs, block.trainer.n_steps)
    jax.block_until_ready(fn(*fn_args))
    print("ready", flush=True)
    parent = os.getppid()
    while os.getppid() == parent:  # until the measuring process ends, however it ends
        jax.block_until_ready(fn(*fn_args))


@contextlib.contextmanager
def neighbour(args, cores: list[int]):
    """While inside it, a second process on cores[1] runs `--load args.neighbour` (none: nothing)."""
    if not args.neighbour:
        yield None
        return
    if len(cores) < 2:
        raise SystemExit("--neighbour needs two cores")
    command = [sys.executable, __file__, "--load", args.neighbour, "--load-core", str(cores[1])]
    command += ["--env", args.env, "--algo", args.algo, "--runs", str(args.runs)]
    child = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        for line in child.stdout:  # its programs compile first
            if line.strip() == "ready":
                break
        else:
            raise SystemExit(f"the --load process ended with code {child.wait()}")
        yield cores[1]
    finally:
        child.kill()
        child.wait()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="hopper-brax")
    parser.add_argument("--algo", default="rmad-ppo", help="the algorithm whose iteration is cut into pieces")
    parser.add_argument("--runs", type=int, default=13)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--layouts", nargs="*", default=list(LAYOUTS), choices=LAYOUTS)
    parser.add_argument("--family", nargs="*", default=list(FAMILY), help="algorithms timed whole, the first the base")
    parser.add_argument("--options", nargs="*", default=[], choices=list(OPTIONS), help="the first is the base")
    parser.add_argument("--rollout-pieces", action="store_true")
    parser.add_argument("--sorts", action="store_true")
    parser.add_argument("--products", action="store_true")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--profile-layout", default="vmapped", choices=["vmapped", *LAYOUT_CONTEXTS])
    parser.add_argument("--neighbour", choices=("stepping", "update"), help="another core runs this meanwhile")
    parser.add_argument("--load", choices=("stepping", "update"), help=argparse.SUPPRESS)
    parser.add_argument("--load-core", type=int, help=argparse.SUPPRESS)  # the neighbour's process
    parser.add_argument("--calls", type=int, default=200, help="sorts or products in one timed program")
    parser.add_argument("--out", type=Path, default=Path("../results/bench"))
    args = parser.parse_args()
    if args.load_core is not None:  # the neighbour's process, on its own core
        os.sched_setaffinity(0, {args.load_core})
    cores = sorted(os.sched_getaffinity(0))
    core = pin_to_one_core()
    use_cpu_devices(1)
    import jax
    import jax.numpy as jnp
    from common import levels_for

    from rewardrisk.training import paper_config

    config = paper_config(args.env, args.algo, total_steps=10**9)
    levels = jnp.asarray(levels_for(args.env, args.algo, args.runs), jnp.float32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.runs))
    if args.load:
        load(args, make_block(args, config, levels, keys))
        return
    with neighbour(args, cores) as other:
        beside = f", core {other} running the block's {args.neighbour}" if other is not None else ""
        print(
            f"{args.env}, {args.runs} runs on one core ({core}{beside}), batch {config.batch_size}; {machine()}",
            flush=True,
        )
        out = measure(args, config, levels, keys)
    out["neighbour"] = args.neighbour
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"robot_learner_{args.env}.json").write_text(json.dumps(out, indent=1))


def measure(args, config, levels, keys) -> dict:
    """Every part asked for, printed as it ends: {part: its results}."""
    out: dict = {}
    timed_header = ["program", "s an iteration", "/ stepping", "compile + first s"]
    needs_block = args.layouts or args.options or args.rollout_pieces or args.profile
    block = make_block(args, config, levels, keys) if needs_block else None
    if args.layouts:
        rows, out["pieces"] = pieces(args, block)
        print(f"an iteration's pieces ({args.algo}):")
        print(table(timed_header, rows), flush=True)
    if args.options:
        rows, out["options"] = compiler_options(args, block)
        print(f"the vmapped update compiled with XLA's options, against {args.options[0]}:")
        print(table(["options", "s an update", f"/ {args.options[0]}", "first run s"], rows), flush=True)
    if args.rollout_pieces:
        rows, out["rollout_pieces"] = rollout_pieces(args, block)
        print("the rollout built up from stepping:")
        print(table(timed_header, rows), flush=True)
    if args.sorts:
        rows, out["sorts"] = sorts(args, config.batch_size)
        print(f"each epoch's shuffle of {args.runs} x {config.batch_size} items, {args.calls} in a program:")
        print(table(["shuffle or sort", "ms the block", "/ permutation", "compile + first s"], rows), flush=True)
    if args.products:
        rows, out["products"] = products(args)
        print(f"the second layers' products, {args.calls} chained in a program:")
        print(table(["product", "us", "GFLOP/s"], rows), flush=True)
    if args.profile:
        rows, out["profile"] = profile(args, block)
        r = out["profile"]
        print(f"the {args.profile_layout} update's XLA operations, {r['ops_us'] / 1e6:.2f} s in all (one, profiled):")
        print(table(["operation", "what", "calls", "us a call", "ms", "share of the operations"], rows), flush=True)
    if args.family:
        rows, out["family"] = family(args)
        print(f"whole iterations, against {args.family[0]}:")
        print(table(["algorithm", "env steps/s", f"/ {args.family[0]}", "compile s"], rows), flush=True)
    return out


if __name__ == "__main__":
    main()
