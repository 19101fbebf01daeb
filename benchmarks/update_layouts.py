"""Tried for PPO on one core against rejax (docs/benchmarks.md section 6), kept here so the
figures can be reproduced: other layouts of PPO's update, side by side with ours and rejax.

    cd benchmarks && ../.venv/bin/python update_layouts.py [--steps 100000]

- `gathers`: each epoch gathers the shuffled batch once and scans over its minibatches,
  instead of gathering each minibatch (the same numbers);
- `stacked`: policy and critic hidden layers stacked, one batched matmul per layer for
  both (a timing probe: its Adam state restarts every update, the work per step is the same);
- `block-diagonal`: one matmul per layer for both networks, the hidden weights placed in
  one block-diagonal matrix;
- `vmapped`: a single run vmapped over a leading axis of one, as `training.train` ran it before it
  trained a lone run unvmapped (`training.engines.chunk_function`);
- `bias-reduces`: a single run's update traced with its bias gradients as reduces over the
  minibatch, as before it took `rl.networks.bias_gradients_as_products`;
- `bias-products`: vmapped runs' update traced with bias gradients as products, which only a
  single run's update takes;
- `argsort-quantile`: each iteration's RCVaR metric with its quantile from `jnp.argsort` and running
  sums (`quantile_cost.argsort_rvar`), as before `risk.measures.rvar` sorted integer keys.
Identical settings to `rejax_peer.py`; every program on one device, timed in turns, median of 3;
`--one-core` pins the process to one core first, as `rejax_peer.py --one-core` does.
"""

import argparse

import jax
import jax.numpy as jnp
import optax
from common import pin_to_one_core, prepare, side_by_side, table
from quantile_cost import argsort_rvar
from rejax_peer import IDENTICAL, prepare_rejax

from rewardrisk.risk import measures
from rewardrisk.rl import networks, ppo
from rewardrisk.rl.minibatches import minibatch_epochs, shuffled_indices
from rewardrisk.training import use_cpu_devices


def _loss_from_outputs(mean, value, params, policy, batch, cfg):
    """`ppo.ppo_loss` from the networks' outputs (a Gaussian policy, as the bandit's)."""
    log_std = params["log_std"] if policy.trainable_std else jax.lax.stop_gradient(params["log_std"])
    dist = (mean, jnp.broadcast_to(log_std, mean.shape))
    log_prob = policy.log_prob(dist, batch.action)
    ratio = jnp.exp(log_prob - batch.log_prob)
    adv = (batch.advantage - batch.advantage.mean()) / (batch.advantage.std() + 1e-8)
    policy_loss = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv))
    value_loss = jnp.mean(jnp.sum((value - batch.targets) ** 2, axis=-1))
    entropy = jnp.mean(policy.entropy(dist))
    kl = jnp.mean((ratio - 1) - (log_prob - batch.log_prob))
    info = {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy, "kl": kl}
    return policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy, info


def _epochs(loss, params, opt_state, optimizer, policy, batch, key, cfg, gather_per_epoch):
    grad_fn = jax.grad(loss, has_aux=True)

    def step(carry, minibatch):
        p, o = carry
        grads, info = grad_fn(p, policy, minibatch, cfg)
        updates, o = optimizer.update(grads, o, p)
        return (optax.apply_updates(p, updates), o), info

    n = batch.log_prob.shape[0]
    if not gather_per_epoch:
        by_index = lambda carry, idx: step(carry, jax.tree.map(lambda x: x[idx], batch))  # noqa: E731
        return minibatch_epochs(by_index, (params, opt_state), key, n, cfg.minibatch_size, cfg.n_epochs)
    size = min(cfg.minibatch_size, n)
    count = n // size

    def epoch(carry, key):
        order = shuffled_indices(key, n)[: count * size]
        return jax.lax.scan(step, carry, jax.tree.map(lambda x: x[order].reshape((count, size) + x.shape[1:]), batch))

    return jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, cfg.n_epochs))


def gathers(params, opt_state, optimizer, policy, batch, key, cfg):
    (params, opt_state), info = _epochs(ppo.ppo_loss, params, opt_state, optimizer, policy, batch, key, cfg, True)
    return params, opt_state, jax.tree.map(jnp.mean, info)


def _stacked_loss(sp, policy, batch, cfg):
    first, *rest = sp["hidden"]
    h = jnp.tanh(jnp.einsum("ni,kij->knj", batch.obs, first["w"]) + first["b"][:, None, :])
    for layer in rest:
        h = jnp.tanh(jnp.einsum("kni,kij->knj", h, layer["w"]) + layer["b"][:, None, :])
    head_pi, head_vf = sp["heads"]
    mean, value = h[0] @ head_pi["w"] + head_pi["b"], h[1] @ head_vf["w"] + head_vf["b"]
    return _loss_from_outputs(mean, value, sp, policy, batch, cfg)


def stacked(params, opt_state, optimizer, policy, batch, key, cfg):
    pi, vf = params["policy"]["mlp"], params["critic"]
    both = lambda a, b: {k: jnp.stack([a[k], b[k]]) for k in ("w", "b")}  # noqa: E731
    sp = {"hidden": [both(a, b) for a, b in zip(pi[:-1], vf[:-1])], "heads": [pi[-1], vf[-1]]}
    sp["log_std"] = params["policy"]["log_std"]
    (sp, _), info = _epochs(_stacked_loss, sp, optimizer.init(sp), optimizer, policy, batch, key, cfg, True)
    unstack = lambda i: [{k: v[i] for k, v in layer.items()} for layer in sp["hidden"]]  # noqa: E731
    params = {"policy": {"mlp": unstack(0) + [sp["heads"][0]], "log_std": sp["log_std"]}}
    params["critic"] = unstack(1) + [sp["heads"][1]]
    return params, opt_state, jax.tree.map(jnp.mean, info)


def _block_diagonal_loss(params, policy, batch, cfg):
    pi, vf = params["policy"]["mlp"], params["critic"]
    h = jnp.tanh(batch.obs @ jnp.concatenate([pi[0]["w"], vf[0]["w"]], 1) + jnp.concatenate([pi[0]["b"], vf[0]["b"]]))
    for a, b in zip(pi[1:-1], vf[1:-1]):
        zeros = jnp.zeros((a["w"].shape[0], b["w"].shape[1]), a["w"].dtype)
        w = jnp.block([[a["w"], zeros], [zeros.T, b["w"]]])
        h = jnp.tanh(h @ w + jnp.concatenate([a["b"], b["b"]]))
    n = pi[-1]["w"].shape[0]
    mean, value = h[:, :n] @ pi[-1]["w"] + pi[-1]["b"], h[:, n:] @ vf[-1]["w"] + vf[-1]["b"]
    return _loss_from_outputs(mean, value, params["policy"], policy, batch, cfg)


def block_diagonal(params, opt_state, optimizer, policy, batch, key, cfg):
    (params, opt_state), info = _epochs(
        _block_diagonal_loss, params, opt_state, optimizer, policy, batch, key, cfg, False
    )
    return params, opt_state, jax.tree.map(jnp.mean, info)


def _patched(module, name, value, runs=lambda n: True):
    """A layout that traces ours with `module.name` set to `value` (then put back), for the numbers
    of runs `runs` admits: prepare(n, steps) -> a prepared program, or None."""

    def prepare_layout(n: int, steps: int):
        if not runs(n):
            return None
        saved = getattr(module, name)
        setattr(module, name, value)
        try:
            return prepare("bandit", "ppo", n, steps // 400, 1, **IDENTICAL)
        finally:
            setattr(module, name, saved)

    return prepare_layout


def _vmapped(n: int, steps: int):
    return prepare("bandit", "ppo", n, steps // 400, 1, single=False, **IDENTICAL) if n == 1 else None


def _bias_gradients(enabled: bool):
    return lambda flat: networks.bias_gradients_as_products(enabled)  # whatever PPO's `flat`


LAYOUTS = {
    "gathers": _patched(ppo, "ppo_update", gathers),
    "stacked": _patched(ppo, "ppo_update", stacked),
    "block-diagonal": _patched(ppo, "ppo_update", block_diagonal),
    "vmapped": _vmapped,
    "bias-reduces": _patched(ppo, "bias_gradients_as_products", _bias_gradients(False), lambda n: n == 1),
    "bias-products": _patched(ppo, "bias_gradients_as_products", _bias_gradients(True), lambda n: n > 1),
    "argsort-quantile": _patched(measures, "_rvar", argsort_rvar),
}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--runs", type=int, nargs="*", default=[1, 25])
    parser.add_argument("--layouts", nargs="*", choices=list(LAYOUTS), default=list(LAYOUTS))
    parser.add_argument("--one-core", action="store_true", help="pin the process to one core before JAX starts")
    args = parser.parse_args()
    if args.one_core:
        print(f"pinned to core {pin_to_one_core()}", flush=True)
    use_cpu_devices()
    rows = []
    for n in args.runs:
        programs = {
            "rejax": prepare_rejax(args.steps, n),
            "ours": prepare("bandit", "ppo", n, args.steps // 400, 1, **IDENTICAL),
        }
        for name in args.layouts:
            program = LAYOUTS[name](n, args.steps)
            if program is not None:
                programs[name] = program
        timed = side_by_side(programs)
        for name, t in timed.items():
            rows.append(
                [
                    n,
                    name,
                    f"{t['rate']:,.0f} ({t['min']:,.0f}-{t['max']:,.0f})",
                    f"{t['rate'] / timed['rejax']['rate']:.2f}x",
                ]
            )
            print(rows[-1], flush=True)
    print(table(["runs", "program", "steps/s", "/ rejax"], rows))


if __name__ == "__main__":
    main()
