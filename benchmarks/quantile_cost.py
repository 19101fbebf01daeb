"""RVaR and RCVaR of a weighted sample: ours against the argsort form, side by side.

    cd benchmarks && ../.venv/bin/python quantile_cost.py [--out DIR]

`rewardrisk.risk.measures.rvar` sorts integer keys of the rewards and bisects for the quantile
(docs/math.md §2). The peer is the direct form of the same definition, which rewardrisk used
before: `jnp.argsort` of the rewards, the weights gathered in that order, their running sum, the
first index that reaches alpha. Both give the same value on every sample. Each is timed at the
shapes training meets (one run's batch of 400 steps, 25 vmapped runs' batches, larger batches),
in a loop whose every turn depends on the last, compiled first, in turns, median of 3, pinned to
one core. RCVaR calls RVaR once and adds one weighted sum; its peer is the same RCVaR traced
with the argsort form in place of RVaR.
"""

import argparse
import json
import statistics
import time
from pathlib import Path

from common import machine, pin_to_one_core, table

SHAPES = [(400,), (25, 400), (2048,), (16384,)]
ALPHA = 0.3


def argsort_rvar(r, w, alpha):
    """The lower alpha-quantile by a stable argsort and running sums of the weights."""
    import jax.numpy as jnp

    order = jnp.argsort(r, axis=-1)
    cum = jnp.cumsum(jnp.take_along_axis(w, order, axis=-1), axis=-1)
    reached = cum / cum[..., -1:] >= jnp.asarray(alpha, r.dtype)[..., None] - 16 * jnp.finfo(r.dtype).eps
    return jnp.take_along_axis(jnp.take_along_axis(r, order, axis=-1), jnp.argmax(reached, -1)[..., None], -1)[..., 0]


def looped(measure, shape, turns: int):
    """A compiled loop of `turns` calls of `measure` on a fixed sample, each turn fed by the last."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(0)
    r = jnp.asarray(rng.normal(size=shape), jnp.float32)
    w = jnp.asarray(0.99 ** rng.integers(0, 200, size=shape), jnp.float32)

    def loop(r, w):
        return jax.lax.fori_loop(0, turns, lambda i, acc: acc + jnp.sum(measure(r + acc * 1e-30, w, ALPHA)), 0.0)

    program = jax.jit(loop).lower(r, w).compile()
    jax.block_until_ready(program(r, w))
    return lambda: jax.block_until_ready(program(r, w)), float(measure(r, w, ALPHA).sum())


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=None, help="also write the rows as JSON here")
    args = parser.parse_args()
    core = pin_to_one_core()
    from rewardrisk.risk import measures as m

    ours_rvar = m._rvar
    print(machine() + f", pinned to core {core}", flush=True)
    rows, results = [], []
    for shape in SHAPES:
        turns = max(50, 400_000 // (shape[-1] * (shape[0] if len(shape) > 1 else 1)))
        for name, ours, peer in [("rvar", m.rvar.raw, argsort_rvar), ("rcvar", m.rcvar.raw, m.rcvar.raw)]:
            run_ours, value_ours = looped(ours, shape, turns)
            m._rvar = argsort_rvar  # RCVaR's peer: the same RCVaR traced with the argsort's quantile
            try:
                run_peer, value_peer = looped(peer, shape, turns)
            finally:
                m._rvar = ours_rvar
            assert value_ours == value_peer, (name, shape, value_ours, value_peer)  # the same quantile
            times = {"ours": [], "argsort": []}
            for _ in range(3):
                for key, run in (("ours", run_ours), ("argsort", run_peer)):
                    t0 = time.perf_counter()
                    run()
                    times[key].append((time.perf_counter() - t0) / turns * 1e6)
            us = {key: statistics.median(t) for key, t in times.items()}
            results.append({"measure": name, "shape": list(shape), "us": us})
            rows.append(
                [
                    name,
                    "x".join(map(str, shape)),
                    f"{us['ours']:.1f}",
                    f"{us['argsort']:.1f}",
                    f"{us['argsort'] / us['ours']:.1f}x",
                ]
            )
            print(rows[-1], flush=True)
    print(table(["measure", "sample", "ours us", "argsort form us", "speed-up"], rows))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "quantile.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
