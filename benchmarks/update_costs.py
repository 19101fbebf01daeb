"""Where a lone run's minibatch step goes, on one core, at rejax_peer.py's identical settings.

    cd benchmarks && ../.venv/bin/python update_costs.py [--iterations 50]

The step (forward and backward pass of the 2x64 tanh policy and critic on 80 samples, then Adam
over their 8,835 parameters) is timed inside each whole program, ours and rejax's: an iteration's
time over its 50 minibatch steps, so the rollout's few per cent are included. Each kernel is
timed alone, at the step's shapes, in a loop of its own whose every turn depends on the last (so
that XLA cannot hoist it), less the same loop without that kernel: matrix products, the
activations' tanh, Adam's square root and divide. Both programs compute these same kernels, the
same number of times per step; the table says how much of a step they are.
"""

import argparse
import json
import time
from pathlib import Path

from common import machine, pin_to_one_core, prepare, side_by_side, table
from rejax_peer import IDENTICAL, prepare_rejax

BATCH = 400  # env steps an iteration (rejax_peer.py's settings)
MINIBATCH_STEPS = 10 * 5  # an iteration's epochs x minibatches
TURNS = 20_000


def loop_time(update, carry) -> float:
    """Microseconds a turn of `carry = update(carry)` takes, best of 5 (the program compiled first)."""
    import jax

    program = jax.jit(lambda c: jax.lax.fori_loop(0, TURNS, lambda i, c: update(c), c)).lower(carry).compile()
    jax.block_until_ready(program(carry))
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(program(carry))
        best = min(best, time.perf_counter() - t0)
    return best / TURNS * 1e6


def kernel_costs() -> list[tuple[str, str, int, float]]:
    """(kernel, shape, calls per minibatch step, microseconds a call): each kernel's turn less a turn
    without it, the rest of the turn (reading and writing the carry) the same."""
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(keys[0], (80, 64))
    w = jax.random.normal(keys[1], (64, 64)) / 8
    dy = jax.random.normal(keys[2], (80, 64))
    params = jax.random.normal(keys[0], (8835,))

    def nudge(c, r):
        return c + 1e-9 * r

    def through_sum(product):  # a product's every element feeds the next turn, through one sum
        return lambda c: nudge(c, product(c).sum())

    base_rows = loop_time(lambda c: nudge(c, c), x)
    base_sum = loop_time(through_sum(lambda c: c), x)
    base_flat = loop_time(lambda c: nudge(c, c * 0.9 * (c * c * 0.99 + 1e-5)), params)

    def cost(update, base, carry):
        return loop_time(update, carry) - base  # a few hundredths either way are the loops' noise

    return [
        ("forward product x @ w", "[80, 64] @ [64, 64]", 2, cost(through_sum(lambda c: c @ w), base_sum, x)),
        ("input gradient dy @ w^T", "[80, 64] @ [64, 64]^T", 2, cost(through_sum(lambda c: c @ w.T), base_sum, x)),
        ("weight gradient x^T @ dy", "[80, 64]^T @ [80, 64]", 2, cost(through_sum(lambda c: c.T @ dy), base_sum, x)),
        ("tanh of a hidden layer", "[80, 64]", 4, cost(lambda c: nudge(c, jnp.tanh(c)), base_rows, x)),
        (
            "Adam's square root and divide",
            "[8835]",
            1,
            cost(lambda c: nudge(c, c * 0.9 / (jnp.sqrt(c * c * 0.99) + 1e-5)), base_flat, params),
        ),
    ]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--iterations", type=int, default=50, help="iterations of 400 env steps per timed run")
    parser.add_argument("--out", default=None, help="also write the results as JSON here")
    args = parser.parse_args()
    if args.iterations < 1:
        parser.error(f"--iterations must be at least 1, got {args.iterations}")
    core = pin_to_one_core()
    print(machine() + f", pinned to core {core}", flush=True)
    programs = {
        "rejax": prepare_rejax(args.iterations * BATCH, 1),
        "ours": prepare("bandit", "ppo", 1, args.iterations, 1, **IDENTICAL),
    }
    timed = side_by_side(programs)  # in turns, median of 3
    step = {name: 1e6 * BATCH / (timed[name]["rate"] * MINIBATCH_STEPS) for name in programs}
    kernels = kernel_costs()
    rows = [
        [
            name,
            shape,
            calls,
            f"{us:.2f}",
            f"{calls * us:.1f}",
            f"{calls * us / step['ours']:.0%}",
            f"{calls * us / step['rejax']:.0%}",
        ]
        for name, shape, calls, us in kernels
    ]
    total = sum(calls * us for _, _, calls, us in kernels)
    rows.append(
        ["all of the above", "", "", "", f"{total:.1f}", f"{total / step['ours']:.0%}", f"{total / step['rejax']:.0%}"]
    )
    print(f"a minibatch step, all of an iteration over its {MINIBATCH_STEPS} steps (median of 3, in turns):")
    print(
        f"  ours {step['ours']:.1f} us, rejax {step['rejax']:.1f} us (ours / rejax {step['rejax'] / step['ours']:.2f}x)"
    )
    header = ["kernel", "shape", "calls per step", "us per call", "us per step", "of ours", "of rejax's"]
    print(table(header, rows))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        result = {
            "step_us": step,
            "programs": timed,
            "kernels": [dict(zip(("kernel", "shape", "calls", "us"), k)) for k in kernels],
        }
        (Path(args.out) / "update-costs.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
