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
    mask = jnp.uint32((1 << _index_bits(n)) - 1)
    index = jnp.arange(n, dtype=jnp.uint32)
    bits = jax.random.bits(key, (rounds, n), jnp.uint32)  # one draw, one sort for all rounds
    picked = (jnp.sort((bits & ~mask) | index, axis=-1) & mask).astype(jnp.int32)
    order = index
    for round_picked in picked:
        order = order[round_picked]
    return order.astype(jnp.int32)


def minibatch_epochs(step, carry, key, n: int, size: int, n_epochs: int):
    """Scan `step(carry, indices) -> (carry, out)` over n_epochs x (n // size) minibatches; the outputs
    come back as [n_epochs, n // size, ...].

    Each epoch draws its shuffle inside the scan. Drawn before it (all epochs at once, or in a loop
    of their own, then one scan over every minibatch), XLA:CPU ran a lone run's program on more than
    one core unpinned, and slower than on one (docs/benchmarks.md §6)."""
    size = min(size, n)
    n_minibatches = n // size

    def epoch(carry, key):
        order = shuffled_indices(key, n)[: n_minibatches * size].reshape(n_minibatches, size)
        return jax.lax.scan(step, carry, order)

    return jax.lax.scan(epoch, carry, jax.random.split(key, n_epochs))
