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


KEY_BITS = (32, 64)  # the packed keys' widths, the narrower tried first


def packed_rounds(n: int, key_bits: int = 32) -> int:
    """Rounds of packed sorting that `shuffled_indices` uses for n items in keys of `key_bits` bits;
    0: too many items to pack."""
    tie = n * (n - 1) / 2 / 2.0 ** (key_bits - _index_bits(n))  # union bound on two equal random keys in a round
    if tie == 0:  # one item
        return 1
    rounds = math.ceil(math.log(TIE_CHANCE) / math.log(tie)) if tie < 1 else 0
    return rounds if rounds <= 2 else 0


def _picked(keys, n: int):
    """Each round's order of the items (rows of `keys`): the keys, random above the index's bits and
    the index below, sorted, and their indices kept."""
    mask = jnp.asarray((1 << _index_bits(n)) - 1, keys.dtype)
    index = jnp.arange(n, dtype=keys.dtype)
    return (jnp.sort((keys & ~mask) | index, axis=-1) & mask).astype(jnp.int32)


def _packed_shuffle(key, n: int, rounds: int, key_bits: int):
    words = jax.random.bits(key, (rounds, key_bits // 32, n), jnp.uint32)  # one draw, one sort for all rounds
    if key_bits == 32:
        picked = _picked(words[:, 0], n)
    else:
        with jax.enable_x64(True):  # 64-bit keys, whatever JAX's global setting
            picked = _picked((words[:, 0].astype(jnp.uint64) << 32) | words[:, 1].astype(jnp.uint64), n)
    order = jnp.arange(n, dtype=jnp.int32)
    for round_picked in picked:
        order = order[round_picked]
    return order


def shuffled_indices(key, n: int):
    """A uniformly random permutation of range(n), as `jax.random.permutation` draws it, faster.

    XLA:CPU sorts one array of unsigned integers with a plain comparison several times faster than
    the key-value sort a permutation needs (a tenth of the time for 13 x 8,000 items), so each
    item's index rides in the low bits of its random key. A round is exactly uniform unless two
    keys tie in their random bits (their order then follows the index); composed with an exactly
    uniform round the result is uniform, so rounds are added until all of them tying is rarer than
    TIE_CHANCE. Keys are 32 bits wide where that is enough, else 64 (a batch of 8,000 leaves 51
    random bits: one round), traced with 64-bit types whatever JAX's global setting. More items
    than 64-bit keys can pack: `jax.random.permutation`.
    """
    for key_bits in KEY_BITS:
        rounds = packed_rounds(n, key_bits)
        if rounds:
            return _packed_shuffle(key, n, rounds, key_bits)
    return jax.random.permutation(key, n)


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
