"""A flat batch of steps, and epochs of shuffled, fixed-size minibatches of it
(jit needs fixed shapes).

A batch that `size` does not divide leaves a different remainder out of each
epoch, since every epoch reshuffles.
"""

from typing import NamedTuple

import jax


class Batch(NamedTuple):
    """A flat batch of N steps for an update."""

    obs: jax.Array  # [N, obs]
    action: jax.Array  # [N, ...]
    log_prob: jax.Array  # [N]
    advantage: jax.Array  # [N] the (combined) advantage driving the policy
    advantages: jax.Array  # [N, C] every channel, raw
    targets: jax.Array  # [N, C] critic targets


def minibatch_epochs(step, carry, key, n: int, size: int, n_epochs: int):
    """Scan `step(carry, indices) -> (carry, out)` over n_epochs x (n // size) minibatches."""
    size = min(size, n)
    n_minibatches = n // size

    def epoch(carry, key):
        order = jax.random.permutation(key, n)[: n_minibatches * size].reshape(n_minibatches, size)
        return jax.lax.scan(step, carry, order)

    return jax.lax.scan(epoch, carry, jax.random.split(key, n_epochs))
