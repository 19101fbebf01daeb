"""A flat batch of steps, and epochs of shuffled, fixed-size minibatches of it
(jit needs fixed shapes).

A batch that `size` does not divide leaves a different remainder out of each
epoch, since every epoch reshuffles.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Batch(NamedTuple):
    """A flat batch of N steps for an update."""

    obs: jax.Array  # [N, obs]
    action: jax.Array  # [N, ...]
    log_prob: jax.Array  # [N]
    advantage: jax.Array  # [N] the (combined) advantage driving the policy
    advantages: jax.Array  # [N, C] every channel, raw
    targets: jax.Array  # [N, C] critic targets
    weight: jax.Array | None = None  # [N] the surrogates' per-step weights (mean 1); None: a plain mean


TIE_CHANCE = 1e-4  # bound on the chance that `shuffled_indices` is not exactly uniform


def _index_bits(n: int) -> int:
    return max((n - 1).bit_length(), 1)


def packed_rounds(n: int) -> int:
    """Rounds of packed sorting that `shuffled_indices` uses for n items; 0: too many items to pack."""
    tie = n * (n - 1) / 2 / 2.0 ** (32 - _index_bits(n))  # union bound on two equal random keys in a round
    if tie == 0:  # one item
        return 1
    rounds = math.ceil(math.log(TIE_CHANCE) / math.log(tie)) if tie < 1 else 0
    return rounds if rounds <= 2 else 0


def _packed_orders(bits, n: int):
    """The permutations that rounds of packed sorting give: `bits` [..., rounds, n] uint32, one
    permutation of range(n) per leading index."""
    mask = jnp.uint32((1 << _index_bits(n)) - 1)
    index = jnp.arange(n, dtype=jnp.uint32)
    order = jnp.broadcast_to(index, bits.shape[:-2] + (n,))
    for r in range(bits.shape[-2]):
        picked = (jnp.sort((bits[..., r, :] & ~mask) | index, axis=-1) & mask).astype(jnp.int32)
        order = jnp.take_along_axis(order, picked, axis=-1)
    return order.astype(jnp.int32)


def shuffled_indices(key, n: int):
    """A uniformly random permutation of range(n), as `jax.random.permutation` draws it, faster.

    XLA:CPU sorts one array of uint32 with a plain comparison several times faster than the
    key-value sort a permutation needs, so each item's index rides in the low bits of its random
    key. A round is exactly uniform unless two keys tie in their random bits (their order then
    follows the index); composed with an exactly uniform round the result is uniform, so rounds
    are added until all of them tying is rarer than TIE_CHANCE. Large n leaves too few random
    bits: `jax.random.permutation` then.
    """
    rounds = packed_rounds(n)
    if rounds == 0:
        return jax.random.permutation(key, n)
    return _packed_orders(jax.random.bits(key, (rounds, n), jnp.uint32), n)


def epoch_orders(key, n: int, n_epochs: int):
    """[n_epochs, n]: an independent `shuffled_indices` permutation for each epoch, from one draw of
    random bits (on XLA:CPU each draw is a loop of its own, so one for all epochs costs far less
    than one per epoch)."""
    rounds = packed_rounds(n)
    if rounds == 0:
        return jax.vmap(lambda k: jax.random.permutation(k, n))(jax.random.split(key, n_epochs))
    return _packed_orders(jax.random.bits(key, (n_epochs, rounds, n), jnp.uint32), n)


def minibatch_epochs(step, carry, key, n: int, size: int, n_epochs: int):
    """Scan `step(carry, indices) -> (carry, out)` over n_epochs x (n // size) minibatches; the outputs
    come back as [n_epochs, n // size, ...]. The epochs' shuffles are drawn up front and all
    minibatches run in one scan: a scan of scans pays its inner loop's set-up once per epoch."""
    size = min(size, n)
    n_minibatches = n // size
    orders = epoch_orders(key, n, n_epochs)[:, : n_minibatches * size]
    carry, out = jax.lax.scan(step, carry, orders.reshape(n_epochs * n_minibatches, size))
    return carry, jax.tree.map(lambda x: x.reshape((n_epochs, n_minibatches) + x.shape[1:]), out)
